"""Variants: the perturbed controls of each extra candidate ``synthesize`` is asked for."""

from __future__ import annotations

import numpy as np

from keydance.synthesis import paths


#: How far ``perturb`` moves the controls of each extra candidate.
VARIANT_LATERAL_CM = 20.0
VARIANT_FACTOR_FRACTION = 0.25


def perturb(trajectory: np.ndarray, factors: np.ndarray, key_frames: np.ndarray, key_facing: np.ndarray,
            rng: np.random.Generator, lateral_cm: float = VARIANT_LATERAL_CM,
            factor_fraction: float = VARIANT_FACTOR_FRACTION) -> tuple[np.ndarray, np.ndarray]:
    """One candidate's controls: per segment, the path bent sideways by a smooth sin-shaped
    offset of up to ``lateral_cm`` (zero at the keyframes), and each part's factors times
    1 + U(-factor_fraction, factor_fraction)."""
    traj = np.array(trajectory, dtype=float, copy=True)
    fac = np.array(factors, dtype=float, copy=True)
    for i in range(len(key_frames) - 1):
        f0, f1 = int(key_frames[i]), int(key_frames[i + 1])
        a = np.arange(f1 - f0 + 1) / (f1 - f0)
        chord = traj[f1, [0, 2]] - traj[f0, [0, 2]]
        if np.linalg.norm(chord) < 1.0:
            chord = np.array([np.sin(key_facing[i]), np.cos(key_facing[i])])
        side = paths.left_of(chord)
        off = rng.uniform(-lateral_cm, lateral_cm) * np.sin(np.pi * a)
        traj[f0:f1 + 1, 0] += off * side[0]
        traj[f0:f1 + 1, 2] += off * side[1]
        fac[f0 + 1:f1 + 1] *= 1 + rng.uniform(-factor_fraction, factor_fraction, size=5)
    return traj, fac
