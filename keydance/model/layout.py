"""Named slices of the networks' flat output vectors, shared by the torch forward passes
(``keydance.model.network``, ``keydance.baselines.rmi``) and the numpy loop
(``keydance.model.rollout``).

A layout lists its fields in order with their per-sample shapes; ``split`` takes a
(..., width) array (torch or numpy) and returns each field reshaped to (..., *shape).
"""

from __future__ import annotations

import math

from keydance.skeleton import Skeleton


class Layout:
    """Consecutive named fields of a flat vector: ``Layout(root=(3,), facing=())``."""

    def __init__(self, **fields: tuple[int, ...]):
        self.shapes = dict(fields)
        self.slices: dict[str, slice] = {}
        start = 0
        for name, shape in self.shapes.items():
            size = math.prod(shape)
            self.slices[name] = slice(start, start + size)
            start += size
        self.width = start

    def take(self, y, name: str):
        """(..., width) -> (..., *shape) of one field."""
        return y[..., self.slices[name]].reshape(tuple(y.shape[:-1]) + self.shapes[name])

    def split(self, y) -> dict:
        """(..., width) -> {name: (..., *shape)} for every field."""
        return {name: self.take(y, name) for name in self.shapes}


#: KeydanceNet's root decoder: root position offset (cm, in units of ``droot_std``), facing
#: offset (rad, in units of ``dfacing_std``), root velocity (predicted, not read).
ROOT_OUT = Layout(root=(3,), facing=(), root_vel=(3,))


def state_out(skeleton: Skeleton) -> Layout:
    """KeydanceNet's state decoder: local offset (J-1, 3) (units of ``dlocal_std``), joint
    velocities (J, 3) (units of ``vel_std``), contact logits (4,)."""
    J = skeleton.num_joints
    return Layout(local=(J - 1, 3), vel=(J, 3), contact_logits=(len(skeleton.contacts),))


def rmi_out(skeleton: Skeleton) -> Layout:
    """RMINet's decoder: local offset (J-1, 3) (units of ``dlocal_std``), root velocity (3,)
    (units of ``droot_std``), facing offset () (units of ``dfacing_std``), contact logits (4,)."""
    J = skeleton.num_joints
    return Layout(local=(J - 1, 3), root_vel=(3,), facing=(), contact_logits=(len(skeleton.contacts),))
