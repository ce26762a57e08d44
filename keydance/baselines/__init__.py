"""Baselines that evaluation compares the model with. Each exposes ``predict(motion, requests)``
(see ``keydance.evaluate.PredictFn``). Importing this package registers the RMI model family
(``keydance.model.registry``), so that its checkpoints load through ``keydance.checkpoint``."""

from keydance.baselines import interpolation, rmi

#: Name -> predict function, for ``keydance.evaluate.protocol``.
BASELINES = {"interpolation": interpolation.predict}

__all__ = ["BASELINES", "interpolation", "rmi"]
