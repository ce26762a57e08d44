"""Follow the velocity-factor controls: a short optimisation after the network (inference only).

``follow_factors`` moves the non-root joints of frames k1+1..k2-1 of (B, N+1, J, 3) transitions
(the keyframes and the root stay where they are) to minimise

    mean (f_t^i(X) - f*_t^i)^2                           factors of the motion vs the controls
  + bones  * mean (|bone_b(X)| - |bone_b(X_net)|)^2      keep the network's bone lengths
  + feet   * mean over planted feet |horizontal v|^2     feet the network planted stay planted
  + smooth * mean |second difference of (X - X_net)|^2   a smooth correction, no added jitter
  + stay   * mean |X - X_net|^2                          stay near the network's motion

with Adam in numpy for a fixed number of steps, the gradient written out by hand
(``FollowObjective``). "Planted" is ``kinematics.foot_contacts`` on the network's motion. Why the
step exists, how the weights were chosen and why the gradient is hand-written: docs/follow.md.
"""

from __future__ import annotations

import numpy as np

from keydance.kinematics import bone_lengths, foot_contacts
from keydance.skeleton import Skeleton

#: Defaults, chosen by the measurements in docs/follow.md.
ITERATIONS = 60
SMOOTH = 0.25  # the only weight with AVF 1.00 at N = 10, 50 and 150 on the paper network's validation clips (docs/follow.md)
BONES = 1.0
FEET = 4.0
STAY = 0.01
LEARNING_RATE = 1.0  # cm per Adam step at most


def follow_factors(positions: np.ndarray, factors: np.ndarray, skeleton: Skeleton, *,
                   iterations: int = ITERATIONS, smooth: float = SMOOTH, bones: float = BONES,
                   feet: float = FEET, stay: float = STAY, lr: float = LEARNING_RATE) -> np.ndarray:
    """positions: (B, N+1, J, 3) global cm, frames k1..k2 (frames 0 and N are the keyframes);
    factors: (B, N, 5) target velocity factors of frames k1+1..k2 (cm/frame).
    Returns the adjusted positions, same shape; frames 0 and N and the root joint unchanged."""
    positions = np.asarray(positions, np.float64)
    if positions.shape[1] < 3 or iterations <= 0:
        return positions.copy()
    x0 = positions.astype(np.float32)
    target = np.asarray(factors, np.float32)
    objective = FollowObjective(x0, target, skeleton, smooth, bones, stay, feet)
    delta = np.zeros_like(x0[:, 1:-1])
    m = np.zeros_like(delta)
    v = np.zeros_like(delta)
    b1, b2, eps = 0.9, 0.999, 1e-8
    for step in range(1, iterations + 1):
        _, grad = objective(delta, with_loss=False)
        m *= b1
        m += (1 - b1) * grad
        v *= b2
        v += (1 - b2) * grad * grad
        delta -= (lr / (1 - b1 ** step)) * m / (np.sqrt(v / (1 - b2 ** step)) + eps)
    out = positions.copy()
    out[:, 1:-1] += delta * objective.movable
    out[:, :, skeleton.root_index] = positions[:, :, skeleton.root_index]
    return out


class FollowObjective:
    """The objective of the module docstring and its gradient with respect to the offsets
    (B, N-1, J, 3) of frames 1..N-1 (root entries masked to zero).

    x0: (B, N+1, J, 3) float32 network positions, cm; target: (B, N, 5) float32 factors of frames
    1..N, cm/frame."""

    def __init__(self, x0, target, skeleton: Skeleton, smooth: float, bones: float, stay: float,
                 feet: float = 0.0):
        J = x0.shape[2]
        self.x0, self.target = x0, target
        self.smooth, self.bones, self.stay, self.feet = smooth, bones, stay, feet
        # Feet the network planted (the features' contact rule on its motion) stay planted:
        # their horizontal speed at those frames is penalised.
        self.feet_idx = np.asarray(skeleton.contact_indices)
        planted = foot_contacts(x0.astype(np.float64), skeleton)[:, 1:].astype(np.float32)  # (B, N, 4)
        self.planted = planted / max(planted.size, 1)
        self.weights = skeleton.part_weights().T.astype(np.float32)  # (J, 5)
        b = skeleton.bones  # (child, parent) pairs; each joint is the child of one bone at most
        self.child, self.parent = b[:, 0], b[:, 1]
        self.parent_onehot = np.zeros((len(b), J), np.float32)
        self.parent_onehot[np.arange(len(b)), self.parent] = 1.0
        self.bone0 = bone_lengths(x0, skeleton)  # (B, N+1, n_bones)
        self.movable = np.ones((J, 1), np.float32)
        self.movable[skeleton.root_index] = 0.0

    def __call__(self, delta: np.ndarray, with_loss: bool = True) -> tuple[float, np.ndarray]:
        d = np.zeros_like(self.x0)
        d[:, 1:-1] = delta * self.movable
        x = self.x0 + d
        # Velocity factors against the controls: ``kinematics.speed_factors`` with eps = 1e-6,
        # written out because the gradient needs the speeds themselves.
        vel = x[:, 1:] - x[:, :-1]  # (B, N, J, 3)
        speed = np.sqrt((vel * vel).sum(-1) + 1e-6)
        err = speed @ self.weights - self.target  # (B, N, 5)
        loss = float((err * err).mean()) if with_loss else 0.0
        g_speed = (2.0 / err.size) * err @ self.weights.T  # (B, N, J)
        g_vel = (g_speed / speed)[..., None] * vel
        if self.feet:
            fv = vel[:, :, self.feet_idx] * np.array([1.0, 0.0, 1.0], np.float32)  # horizontal
            if with_loss:
                loss += self.feet * float((self.planted * (fv * fv).sum(-1)).sum())
            g_vel[:, :, self.feet_idx] += (2.0 * self.feet) * self.planted[..., None] * fv
        grad = g_vel[:, :-1] - g_vel[:, 1:]  # d/dx of frames 1..N-1
        # Bone lengths.
        e = x[:, 1:-1, self.child] - x[:, 1:-1, self.parent]  # the keyframes' bones are fixed
        length = np.sqrt((e * e).sum(-1) + 1e-12)
        db = length - self.bone0[:, 1:-1]
        if with_loss:
            loss += self.bones * float((db * db).sum()) / self.bone0.size
        g_e = ((2.0 * self.bones / self.bone0.size) * db / length)[..., None] * e  # (B, N-1, K, 3)
        grad[:, :, self.child] += g_e
        grad -= np.tensordot(g_e, self.parent_onehot, axes=([2], [0])).transpose(0, 1, 3, 2)
        # Smoothness of the correction (second differences, keyframe offsets are zero).
        acc = d[:, 2:] - 2.0 * d[:, 1:-1] + d[:, :-2]  # (B, N-1, J, 3)
        if with_loss:
            loss += self.smooth * float((acc * acc).sum(-1).mean())
        g_acc = (2.0 * self.smooth / (acc.size / 3)) * acc
        g_d = np.zeros_like(d)
        g_d[:, :-2] += g_acc
        g_d[:, 1:-1] -= 2.0 * g_acc
        g_d[:, 2:] += g_acc
        grad += g_d[:, 1:-1]
        # Stay near the network's motion.
        dm = d[:, 1:-1]
        if with_loss:
            loss += self.stay * float((dm * dm).sum(-1).mean())
        grad += (2.0 * self.stay / (dm.size / 3)) * dm
        return loss, grad * self.movable


def objective_and_gradient(positions, factors, skeleton: Skeleton, delta, *, smooth: float = SMOOTH,
                           bones: float = BONES, stay: float = STAY, feet: float = FEET) -> tuple[float, np.ndarray]:
    """The objective at offsets ``delta`` (B, N-1, J, 3) and its gradient (for tests)."""
    objective = FollowObjective(np.asarray(positions, np.float32), np.asarray(factors, np.float32), skeleton,
                                smooth, bones, stay, feet)
    return objective(np.asarray(delta, np.float32))


def following(predict_fn, skeleton: Skeleton):
    """Wrap a ``keydance.evaluate.PredictFn`` (e.g. interpolation) so that its output then
    follows each clip's own velocity factors, the controls the evaluation protocol gives."""
    from keydance.features import motion_features

    cache: dict[int, np.ndarray] = {}

    def predict(motion, requests) -> np.ndarray:
        if id(motion) not in cache:
            cache.clear()
            cache[id(motion)] = motion_features(motion, motion.skeleton or skeleton).velocity_factors
        fac = cache[id(motion)]
        pred = np.asarray(predict_fn(motion, requests), np.float64)
        target = np.stack([fac[k1 + 1:k1 + N + 1] for k1, N in requests]).astype(np.float64)
        return follow_factors(pred, target, motion.skeleton or skeleton)

    return predict
