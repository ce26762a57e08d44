"""The project's own ``.npz`` motion layout (what ``keydance convert`` writes):
``positions`` (T, J, 3) global cm, ``joints`` (J,), ``parents`` (J,), ``fps``; rotation data
also carries ``rotations`` (T, J, 4) xyzw, ``translations`` (T, J, 3), ``offsets`` (J, 3) and
``channel_orders`` (J,) so that it converts back to BVH."""

from __future__ import annotations

import os
import zipfile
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
    try:
        data = np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise KeydanceError("file not found", path) from None
    except (ValueError, OSError, zipfile.BadZipFile) as err:
        raise KeydanceError(f"not a readable .npz file ({err})", path) from None
    with data:
        for key in ("positions", "joints", "parents", "fps"):
            if key not in data:
                raise KeydanceError(f"missing array {key!r} (not a keydance motion file?)", path)
        try:
            positions = np.asarray(data["positions"], np.float64)
            joints = [str(j) for j in data["joints"]]
            parents = np.asarray(data["parents"], int)
            fps = float(data["fps"])
        except (ValueError, TypeError) as err:
            raise KeydanceError(f"bad array contents ({err})", path) from None
        if positions.ndim != 3 or positions.shape[1:] != (len(joints), 3) or parents.shape != (len(joints),):
            raise KeydanceError(f"positions {positions.shape}, joints {len(joints)} and parents "
                                f"{parents.shape} do not agree", path)
        if not np.isfinite(positions).all() or not fps > 0:
            raise KeydanceError("positions must be finite and fps positive", path)
        if "rotations" in data:
            return Motion(
                joints=joints, parents=parents, fps=fps,
                rotations=np.asarray(data["rotations"], np.float64),
                translations=np.asarray(data["translations"], np.float64),
                offsets=np.asarray(data["offsets"], np.float64),
                channel_orders=[str(c) for c in data["channel_orders"]],
                has_position_channels=np.asarray(data["has_position_channels"]) if "has_position_channels" in data else None,
                source=str(path), _positions=positions,
            )
        return Motion.from_positions(positions, joints, parents, fps, source=str(path))
