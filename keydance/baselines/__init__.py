"""Baselines that evaluation compares the model with. Each exposes ``predict(motion, requests)``
(see ``keydance.evaluate.PredictFn``). The RMI model family's checkpoints load through
``keydance.checkpoint`` (``keydance.model.registry`` imports ``keydance.baselines.rmi``)."""

from keydance.baselines import interpolation, rmi

#: Name -> predict function, for ``keydance.evaluate.protocol``.
BASELINES = {"interpolation": interpolation.predict}

__all__ = ["BASELINES", "interpolation", "rmi"]
