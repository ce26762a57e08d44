"""Self-describing checkpoints: weights, resolved config, skeleton definition, normalisation
statistics (model buffers), feature-layout version, training state. Loaded with
``weights_only=True`` so a file can never run code."""

from __future__ import annotations

import io
import os
import pickle
from pathlib import Path

from keydance.errors import KeydanceError, atomic_write
from keydance.features import FEATURE_VERSION


def save_checkpoint(state: dict, path: str | os.PathLike) -> None:
    import torch

    buf = io.BytesIO()
    torch.save(state, buf)
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())


def load_checkpoint(path: str | os.PathLike, map_location="cpu") -> dict:
    import torch

    path = Path(path)
    if path.is_dir():
        raise KeydanceError("is a folder, expected a checkpoint .pt file", path)
    if not path.is_file():
        raise KeydanceError("checkpoint not found", path)
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else "unsafe content"
        raise KeydanceError(f"refused: the checkpoint holds something other than weights and plain data "
                            f"(it may carry code; it was not run): {first[:160]}", path) from None
    except (RuntimeError, EOFError, ValueError, OSError) as err:
        msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise KeydanceError(f"not a readable checkpoint ({msg[:160]})", path) from None
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise KeydanceError("not a keydance checkpoint (no model weights or config)", path)
    if ck.get("feature_version") != FEATURE_VERSION:
        raise KeydanceError(f"checkpoint has feature version {ck.get('feature_version')}, this keydance "
                            f"reads {FEATURE_VERSION}", path)
    return ck


def build_model(ck: dict):
    """The network of a checkpoint, weights loaded, in eval mode."""
    from keydance.model import KeydanceNet, RunConfig
    from keydance.skeleton import Skeleton

    cfg = RunConfig.from_dict(ck["config"])
    skeleton = Skeleton.from_dict(ck["skeleton"])
    net = KeydanceNet(cfg.model, skeleton)
    net.load_state_dict(ck["model"])
    net.eval()
    return net, cfg, skeleton


def checkpoint_info(path: str | os.PathLike) -> dict:
    ck = load_checkpoint(path)
    params = sum(v.numel() for k, v in ck["model"].items()
                 if not any(k.endswith(s) for s in ("_mean", "_std", "part_weights", "bone_index", "contact_index")))
    return dict(file=str(path), step=ck.get("step"), epoch=ck.get("epoch"), preset=ck["config"].get("preset"),
                ablation=ck["config"].get("ablation"), skeleton=ck["skeleton"].get("name"),
                parameters=int(params), feature_version=ck.get("feature_version"),
                curriculum=ck.get("curriculum"), best_val=ck.get("best_val"),
                wall_time_s=ck.get("wall_time_s"), machine=ck.get("machine"))
