"""The project's own ``.npz`` motion layout (what ``keydance convert`` writes):
``positions`` (T, J, 3) global cm, ``joints`` (J,), ``parents`` (J,), ``fps``; rotation data
also carries ``rotations`` (T, J, 4) xyzw, ``translations`` (T, J, 3), ``offsets`` (J, 3) and
``channel_orders`` (J,) so that it converts back to BVH."""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write
from keydance.motion import Motion


def save(motion: Motion, path: str | os.PathLike, **extra) -> None:
    arrays = dict(
        positions=motion.positions.astype(np.float64),
        joints=np.array(motion.joints),
        parents=motion.parents.astype(np.int64),
        fps=np.float64(motion.fps),
    )
    if motion.skeleton is not None:
        arrays["skeleton"] = np.array(motion.skeleton.name)
    if motion.has_rotations:
        arrays.update(rotations=motion.rotations, translations=motion.translations,
                      offsets=motion.offsets if motion.offsets is not None else motion.translations[0],
                      channel_orders=np.array(motion.channel_orders or ["ZXY"] * motion.num_joints))
        if motion.has_position_channels is not None:
            arrays["has_position_channels"] = motion.has_position_channels
    arrays.update(extra)
    with atomic_write(path) as fh:
        np.savez_compressed(fh, **arrays)


def load(path: str | os.PathLike) -> Motion:
    path = Path(path)
    if path.is_dir():
        raise KeydanceError("is a folder, expected an .npz file", path)
    if not path.exists():
        raise KeydanceError("file not found", path)
    try:
        with np.load(path, allow_pickle=False) as data:
            return _read(data, path)
    except KeydanceError:
        raise
    except (OSError, EOFError, ValueError, TypeError, KeyError, IndexError, OverflowError, UnicodeDecodeError,
            NotImplementedError, zipfile.BadZipFile, zlib.error) as err:
        # A damaged zip or member fails lazily, on the first read of the array, with any of these.
        msg = str(err).strip().splitlines()[0][:120] if str(err).strip() else type(err).__name__
        raise KeydanceError(f"not a readable .npz file ({msg})", path) from None


def _is_tree(parents: np.ndarray) -> bool:
    """One root (-1), every other parent a joint, and no cycle."""
    J = len(parents)
    if not ((parents >= -1) & (parents < J) & (parents != np.arange(J))).all() or (parents == -1).sum() != 1:
        return False
    for j in range(J):
        seen, k = 0, j
        while k != -1 and seen <= J:
            k, seen = int(parents[k]), seen + 1
        if k != -1:
            return False
    return True


def _read(data, path: Path) -> Motion:
    for key in ("positions", "joints", "parents", "fps"):
        if key not in data:
            raise KeydanceError(f"missing array {key!r} (not a keydance motion file?)", path)
    positions = np.asarray(data["positions"], np.float64)
    joints = [str(j) for j in data["joints"]]
    parents = np.asarray(data["parents"], int)
    fps = float(data["fps"])
    J = len(joints)
    if positions.ndim != 3 or positions.shape[1:] != (J, 3) or parents.shape != (J,):
        raise KeydanceError(f"positions {positions.shape}, joints {J} and parents "
                            f"{parents.shape} do not agree", path)
    if len(positions) < 1:
        raise KeydanceError("has no frames", path)
    if not np.isfinite(positions).all() or not (np.isfinite(fps) and fps > 0):
        raise KeydanceError("positions must be finite and fps positive and finite", path)
    if "rotations" not in data:
        # positions only (a points skeleton's, as melody's): a joint's parent may come after it
        if J == 0 or not _is_tree(parents):
            raise KeydanceError("'parents' must make one tree of the joints (-1 for the root)", path)
        return Motion.from_positions(positions, joints, parents, fps, source=str(path))
    if J == 0 or not ((parents >= -1) & (parents < np.arange(J))).all():
        raise KeydanceError("'parents' must name each joint's parent before the joint (-1 for the root)",
                            path)
    T = len(positions)
    rotations = np.asarray(data["rotations"], np.float64)
    translations = np.asarray(data["translations"], np.float64)
    offsets = np.asarray(data["offsets"], np.float64)
    orders = [str(c) for c in data["channel_orders"]]
    has_pos = np.asarray(data["has_position_channels"], bool) if "has_position_channels" in data else None
    if (rotations.shape != (T, J, 4) or translations.shape != (T, J, 3) or offsets.shape != (J, 3)
            or len(orders) != J or (has_pos is not None and has_pos.shape != (J,))):
        raise KeydanceError("rotation arrays do not agree with positions and joints in shape", path)
    if not (np.isfinite(rotations).all() and np.isfinite(translations).all() and np.isfinite(offsets).all()):
        raise KeydanceError("rotation arrays must be finite", path)
    if any(sorted(o) != ["X", "Y", "Z"] for o in orders):
        raise KeydanceError("'channel_orders' must be orders of the axes X, Y, Z", path)
    return Motion(
        joints=joints, parents=parents, fps=fps, rotations=rotations, translations=translations,
        offsets=offsets, channel_orders=orders, has_position_channels=has_pos, source=str(path),
        _positions=positions,
    )
