"""Baselines that evaluation compares the model with. Each exposes ``predict(motion, requests)``
(see ``keydance.evaluate.PredictFn``)."""

from keydance.baselines import interpolation

#: Name -> predict function, for ``keydance.evaluate.protocol``.
BASELINES = {"interpolation": interpolation.predict}

__all__ = ["BASELINES", "interpolation"]
