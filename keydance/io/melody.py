"""The "Dance with Melody" point format: ``skeletons.json`` with ``length``, ``center``
(T, 3) global root and ``skeletons`` (T, 23, 3) points relative to ``center``, 25 fps."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, read_json_object
from keydance.motion import Motion
from keydance.skeleton import Skeleton, get_skeleton

FPS = 25.0


def resolve(path: str | os.PathLike) -> Path:
    """The skeletons.json of a melody sequence, given the file or its folder."""
    path = Path(path)
    if path.is_dir():
        path = path / "skeletons.json"
    return path


def load(path: str | os.PathLike, skeleton: Skeleton | None = None) -> Motion:
    path = resolve(path)
    skeleton = skeleton or get_skeleton("melody")
    data = read_json_object(path, "melody JSON", "'length', 'center' and 'skeletons'")
    for key in ("center", "skeletons"):
        if key not in data:
            raise KeydanceError(f"missing key {key!r}", path)
    try:
        center = np.array(data["center"], dtype=np.float64)
        points = np.array(data["skeletons"], dtype=np.float64)
    except (ValueError, TypeError, RecursionError):
        raise KeydanceError("'center' and 'skeletons' must be arrays of numbers with regular shapes "
                            "(ragged or non-numeric entries found)", path) from None
    except OverflowError:  # an integer literal beyond the float range
        raise KeydanceError("'center' or 'skeletons' holds a number too large for a float", path) from None
    if center.ndim != 2 or center.shape[1] != 3:
        raise KeydanceError(f"'center' must be (frames, 3), found shape {center.shape}", path)
    if points.ndim != 3 or points.shape[2] != 3:
        raise KeydanceError(f"'skeletons' must be (frames, points, 3), found shape {points.shape}", path)
    if len(center) != len(points):
        raise KeydanceError(f"'center' has {len(center)} frames but 'skeletons' has {len(points)}", path)
    if "length" in data and data["length"] != len(center):
        raise KeydanceError(f"'length' says {data['length']} but the arrays have {len(center)} frames", path)
    if len(center) < 2:
        raise KeydanceError("needs at least 2 frames", path)
    src = skeleton.source_index or tuple(range(skeleton.num_joints))
    if points.shape[1] <= max(src):
        raise KeydanceError(f"expected at least {max(src) + 1} points per frame, found {points.shape[1]}", path)
    if not (np.isfinite(center).all() and np.isfinite(points).all()):
        raise KeydanceError("contains NaN or infinite values", path)
    with np.errstate(over="ignore", invalid="ignore"):  # no RuntimeWarning on stderr; checked below
        positions = center[:, None, :] + points[:, list(src), :]
    if not np.isfinite(positions).all():
        raise KeydanceError("positions overflow (values too large)", path)
    return Motion.from_positions(positions, skeleton.joints, skeleton.parents, FPS,
                                 skeleton=skeleton, source=str(path))
