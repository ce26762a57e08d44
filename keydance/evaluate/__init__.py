"""The paper's evaluation protocol (SPEC 7): methods scored on transitions of held-out clips.

The protocol's fixed choices are here, so that the CLI offers them as defaults without importing
the evaluation code (or torch) at start-up; ``keydance.evaluate.protocol`` uses them.
"""

from keydance.model.controls import LEVELS as CONTROL_LEVELS

#: Transition lengths N (frames) of the paper's tables.
LENGTHS = (10, 50, 100, 150)
#: Frames between the k1 of consecutive test windows.
STRIDE = 25
#: Methods by name (``protocol.predict_fn_for``); ``model`` and ``rmi`` read a checkpoint.
METHODS = ("model", "interpolation", "interpolation+follow", "rmi", "matching")
#: The methods ``protocol.evaluate_checkpoints`` scores unless told otherwise.
DEFAULT_METHODS = ("interpolation", "model")
#: A checkpoint's keydance rows: with the velocity-factor following step, without it, or both.
FOLLOW_CHOICES = ("on", "off", "both")
#: Which of --data's clips evaluate keeps (the checkpoint's split).
SPLITS = ("test", "val", "all")
#: The control levels a method is given (``keydance.model.controls.LEVELS``, which imports no torch).
LEVELS = tuple(CONTROL_LEVELS)
