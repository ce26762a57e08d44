"""Training: the loop (``keydance.training.loop.train``), its data, schedules, losses,
validation and run folders. A high layer: it may import the model, the data and checkpoints;
nothing below it imports it (the CLI's ``train`` command imports it when it runs), and it never
imports ``keydance.synthesis`` (a teacher, where one is used, is passed in).
"""
