"""Self-describing checkpoints: weights, resolved config, skeleton definition, normalisation
statistics (model buffers), feature-layout version, training state. Loaded with
``weights_only=True`` so a file can never run code."""

from __future__ import annotations

import io
import os
import pickle
import re
import warnings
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
        with warnings.catch_warnings():
            # e.g. "Detected pickle protocol 4": not the user's concern, and a second stderr line
            warnings.simplefilter("ignore", UserWarning)
            ck = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's own text advises weights_only=False; say instead what was refused.
        found = re.search(r"GLOBAL\s+([\w.]+)", str(err))
        if found:
            raise KeydanceError(f"refused: the checkpoint asks to import {found.group(1)}, not only weights "
                                "and plain data (it may carry code; nothing was run)", path) from None
        raise KeydanceError("not a readable checkpoint (damaged, or not a PyTorch file; nothing was run)",
                            path) from None
    except Exception as err:  # noqa: BLE001  (untrusted bytes: torch.load fails in many ways)
        msg = str(err).strip().splitlines()[0] if str(err).strip() else ""
        msg = re.sub(r"\x1b\[[0-9;]*m", "", msg).split(". ")[0][:160]
        raise KeydanceError(f"not a readable checkpoint ({type(err).__name__}{': ' + msg if msg else ''})",
                            path) from None
    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise KeydanceError("not a keydance checkpoint (no model weights or config)", path)
    weights = ck["model"]
    if (not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values())
            or not isinstance(ck["config"], dict) or not isinstance(ck.get("skeleton", {}), dict)):
        raise KeydanceError("not a keydance checkpoint (model, config or skeleton of the wrong kind)", path)
    if ck.get("feature_version") != FEATURE_VERSION:
        raise KeydanceError(f"checkpoint has feature version {ck.get('feature_version')}, this keydance "
                            f"reads {FEATURE_VERSION}", path)
    return ck


def build_model(ck: dict):
    """The network of a checkpoint (keydance's or the RMI baseline's), weights loaded, in eval
    mode: (net, config, skeleton)."""
    from keydance.model import KeydanceNet, RunConfig
    from keydance.skeleton import Skeleton

    if ck["config"].get("kind") == "rmi":
        from keydance.baselines.rmi import build_rmi

        return build_rmi(ck)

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
                ablation=ck["config"].get("ablation"), skeleton=ck.get("skeleton", {}).get("name"),
                parameters=int(params), feature_version=ck.get("feature_version"),
                curriculum=ck.get("curriculum"), best_val=ck.get("best_val"),
                wall_time_s=ck.get("wall_time_s"), machine=ck.get("machine"))


def slim_checkpoint(src: str | os.PathLike, dst: str | os.PathLike) -> dict:
    """A copy of a checkpoint for shipping: everything but the optimiser state (which only
    ``--resume`` needs), so the file is a third of the size."""
    ck = load_checkpoint(src)
    ck = {k: v for k, v in ck.items() if k != "optimizer"}
    ck["slim_of"] = dict(step=ck.get("step"), source=Path(src).name)
    save_checkpoint(ck, dst)
    return ck
