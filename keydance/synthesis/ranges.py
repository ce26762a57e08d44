"""Controls against the training data's range: the warnings ``synthesize`` gives (as
``ControlWarning``, and in ``Synthesis.warnings``) for a root path or velocity factors beyond
what the checkpoint's training data holds."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from keydance.skeleton import PART_NAMES
from keydance.synthesis.controls import CHECK_WINDOW, window_mean, warn


def check_ranges(trajectory: np.ndarray, factors: np.ndarray, stats: Mapping) -> list[str]:
    """Warnings (also issued as ``ControlWarning``) for controls outside the training data's range.

    trajectory: (T, 3) cm; factors: (T, 5) cm/frame (frame 0 is not a control); stats: the
    checkpoint's ``data_stats``. Root speed (horizontal) and factors are compared as
    ``CHECK_WINDOW``-frame means against the training data's 99th percentiles, the root height
    frame by frame against the training range.
    """
    msgs = []
    if trajectory is None:  # no path given (the model predicts it): nothing to check
        trajectory = np.zeros((0, 3))
    if factors is None:
        factors = np.zeros((0, 5))
    if len(trajectory) >= 2 and "root_speed_p99" in stats:
        speed = window_mean(np.linalg.norm(np.diff(trajectory[:, [0, 2]], axis=0), axis=-1)[:, None])[:, 0]
        lim = float(stats["root_speed_p99"])
        if speed.max() > lim:
            t = int(speed.argmax()) + 1 + min(CHECK_WINDOW, len(trajectory) - 1) // 2
            msgs.append(f"root speed reaches {speed.max():.2f} cm/frame around frame {t}, {speed.max() - lim:.2f} "
                        f"above the training data's 99th percentile {lim:.2f} cm/frame")
    if "root_height_range" in stats and len(trajectory):
        lo, hi = (float(v) for v in stats["root_height_range"])
        y = trajectory[:, 1]
        if y.max() > hi:
            msgs.append(f"root height reaches {y.max():.1f} cm at frame {int(y.argmax())}, {y.max() - hi:.1f} cm above "
                        f"the training range {lo:.1f}..{hi:.1f} cm")
        if y.min() < lo:
            msgs.append(f"root height drops to {y.min():.1f} cm at frame {int(y.argmin())}, {lo - y.min():.1f} cm "
                        f"below the training range {lo:.1f}..{hi:.1f} cm")
    if "velocity_factor_p99" in stats and len(factors) >= 2:
        p99 = np.asarray(stats["velocity_factor_p99"], float)
        top = window_mean(factors[1:]).max(axis=0)
        for i, part in enumerate(PART_NAMES):
            if top[i] > p99[i]:
                msgs.append(f"velocity factor of {part} reaches {top[i]:.2f} cm/frame, {top[i] - p99[i]:.2f} "
                            f"({100 * (top[i] / p99[i] - 1):.0f}%) above the training data's 99th percentile "
                            f"{p99[i]:.2f}")
    for m in msgs:
        warn(m)
    return msgs
