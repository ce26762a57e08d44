"""Self-describing checkpoints: weights, resolved config, skeleton definition, normalisation
statistics (model buffers), feature-layout version, training state. Loaded with
``weights_only=True`` so a file can never run code. Save, load, summarise, slim; ``build_model``
hands a loaded one to the model registry."""

from __future__ import annotations

import io
import math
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
    """A checkpoint file's dict, read as weights and plain data only, its contents checked."""
    path = _checkpoint_file(path)
    ck = _read_weights_only(path, map_location)
    _check_contents(ck, path)
    return ck


def load_checkpoint_and_digest(path: str | os.PathLike, map_location="cpu") -> tuple[dict, str]:
    """``load_checkpoint`` and the SHA-256 of the very bytes it loaded: one read, so the digest
    cannot describe a file that changed between reading it and hashing it."""
    import hashlib

    path = _checkpoint_file(path)
    raw = path.read_bytes()
    ck = _read_weights_only(path, map_location, io.BytesIO(raw))
    _check_contents(ck, path)
    return ck, hashlib.sha256(raw).hexdigest()


def _checkpoint_file(path: str | os.PathLike) -> Path:
    path = Path(path)
    if path.is_dir():
        raise KeydanceError("is a folder, expected a checkpoint .pt file", path)
    if not path.is_file():
        raise KeydanceError("checkpoint not found", path)
    return path


def _read_weights_only(path: Path, map_location, source=None) -> object:
    """``torch.load(weights_only=True)`` of ``source`` (default: the file at ``path``), every
    failure told as one KeydanceError line naming ``path``."""
    import torch

    try:
        with warnings.catch_warnings():
            # e.g. "Detected pickle protocol 4": not the user's concern, and a second stderr line
            warnings.simplefilter("ignore", UserWarning)
            return torch.load(path if source is None else source, map_location=map_location, weights_only=True)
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


def _check_contents(ck, path: Path) -> None:
    """Weights (a dict of tensors), a config dict, a skeleton dict, this keydance's feature version."""
    import torch

    if not isinstance(ck, dict) or "model" not in ck or "config" not in ck:
        raise KeydanceError("not a keydance checkpoint (no model weights or config)", path)
    weights = ck["model"]
    if (not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values())
            or not isinstance(ck["config"], dict) or not isinstance(ck.get("skeleton", {}), dict)):
        raise KeydanceError("not a keydance checkpoint (model, config or skeleton of the wrong kind)", path)
    if ck.get("feature_version") != FEATURE_VERSION:
        raise KeydanceError(f"checkpoint has feature version {ck.get('feature_version')}, this keydance "
                            f"reads {FEATURE_VERSION}", path)


def _check_checkpoint_output(dst, srcs, force: bool, mark: str) -> None:
    """``keydance.outputs.check_outputs`` for a derived checkpoint: an existing ``dst`` may be
    replaced if it is a keydance checkpoint carrying ``mark`` (an earlier output of the same tool)."""
    from keydance.outputs import check_outputs

    def earlier(path: Path) -> bool:
        try:
            return mark in _read_weights_only(path, "cpu")
        except (KeydanceError, TypeError):
            return False

    check_outputs([dst], srcs, force=force, recognise=earlier,
                  kind=f"an earlier {'average' if mark == 'averaged_of' else 'slim copy'}")


def build_model(ck: dict):
    """The network of a loaded checkpoint, weights loaded, in eval mode: (net, config, skeleton).
    The model family is the registry's for the config's kind (``keydance.model.registry``), which
    imports that family's module only (no training code)."""
    from keydance.model.registry import build_from_checkpoint

    return build_from_checkpoint(ck)


# Buffers that are measured, not learned (not counted as parameters; a weight average must find
# them equal in every input).
_MEASURED = ("_mean", "_std", "part_weights", "bone_index", "contact_index")


def checkpoint_info(path: str | os.PathLike) -> dict:
    from keydance.model.registry import kind_of

    ck = load_checkpoint(path)
    params = sum(v.numel() for k, v in ck["model"].items() if not k.endswith(_MEASURED))
    info = {"file": str(path), **({"version": ck["version"]} if ck.get("version") else {}), "step": ck.get("step"), "epoch": ck.get("epoch"),
            "family": kind_of(ck["config"]), "preset": ck["config"].get("preset"),
            "ablation": ck["config"].get("ablation"),
            "skeleton": ck.get("skeleton", {}).get("name"), "joint_names": _joint_names(ck), "parameters": int(params),
            "feature_version": ck.get("feature_version"), "curriculum": ck.get("curriculum"),
            "best_val": ck.get("best_val"), "wall_time_s": ck.get("wall_time_s"), "machine": ck.get("machine")}
    if ck.get("split"):
        info["split"] = ", ".join(f"{sum(v == s for v in ck['split'].values())} {s}" for s in ("train", "val", "test"))
    if ck.get("averaged_of"):  # a weight average: its step and run facts are its first input's
        info["averaged_of"] = averaged_of_text(ck)
    if ck.get("slim_of"):
        info["slim_of"] = f"{ck['slim_of']['source']} (step {ck['slim_of']['step']})"
    return info


def _joint_names(ck: dict) -> list[str] | None:
    """The skeleton's joint names (what a bone map may name, blender/keydance_blender), or None."""
    try:
        return [str(e[0]) for e in ck["skeleton"]["joints"]]
    except (KeyError, TypeError, IndexError):
        return None


def averaged_of_text(ck: dict) -> str:
    """A weight average's inputs in one line: "SOURCE (step S) x W, ..."."""
    return ", ".join(f"{d['source']} (step {d['step']}) x {d['weight']:g}" for d in ck["averaged_of"])


def _source_name(path: Path) -> str:
    """How a derived checkpoint names its source: the file's name, with its run folder for a
    run's ``checkpoint-*.pt`` (every run has one of each)."""
    return f"{path.parent.name}/{path.name}" if path.stem.startswith("checkpoint") else path.name


def slim_checkpoint(src: str | os.PathLike, dst: str | os.PathLike, example: str | os.PathLike | None = None,
                    example_start: int = 0, force: bool = False, version: str | None = None) -> dict:
    """A copy of a checkpoint for shipping: everything but the optimiser state (which only
    ``--resume`` needs), so the file is a third of the size. ``example``: a clip whose stretch from
    ``example_start`` becomes the demo's example (``example_from``) in place of the training clip's.
    An existing ``dst`` that is not an earlier slim copy is refused unless ``force``."""
    if Path(dst).resolve() == Path(src).resolve():
        raise KeydanceError("the slim copy would overwrite its input; write it to a new file", dst)
    _check_checkpoint_output(dst, [src], force, "slim_of")
    ck = load_checkpoint(src)
    ck = {k: v for k, v in ck.items() if k != "optimizer"}
    ck["slim_of"] = {"step": ck.get("step"), "source": _source_name(Path(src))}
    if example is not None:
        ck["examples"] = example_from(ck, example, example_start)
    if version is not None:
        version = str(version)
        if not version.strip() or not version.isprintable() or len(version) > 100:
            raise KeydanceError("--version must be a name of 1 to 100 printable characters on one line, got "
                                f"{version!r}")
        ck["version"] = version  # the name a shipped model goes by (its card's title)
    save_checkpoint(ck, dst)
    return ck


def example_from(ck: dict, clip: str | os.PathLike, start: int = 0, frames: int = 300) -> dict:
    """The demo's example: ``frames`` frames of ``clip`` from ``start`` (global cm positions),
    with the clip's name and the split the checkpoint put it in ("test" for an honest demo)."""
    import torch

    from keydance.data.cache import clip_stem
    from keydance.io import load_motion
    from keydance.skeleton import Skeleton

    skel = Skeleton.from_dict(ck["skeleton"])
    motion = load_motion(clip, skeleton=skel.name)
    name = clip_stem(clip)
    split = (ck.get("split") or {}).get(name)
    if split is None:
        raise KeydanceError("the clip is not in the checkpoint's split (its clips are named by file or folder)", clip)
    if not 0 <= start <= motion.num_frames - 11:
        raise KeydanceError(f"--example-start must be in [0, {motion.num_frames - 11}] for this clip, got {start}", clip)
    pos = motion.select(skel.joints)[start:start + frames]
    return {"name": name, "split": split, "start": int(start),
            "positions": torch.tensor(pos, dtype=torch.float32), "fps": float(motion.fps)}


def average_checkpoints(srcs, dst: str | os.PathLike, weights=None, force: bool = False) -> dict:
    """A weight average ("model soup", Wortsman et al. 2022) of checkpoints of one network
    fine-tuned from the same start: each learned tensor the weighted mean of the inputs', the
    normalisation statistics and index buffers (which must be equal) kept. Written slim (no
    optimiser state: it is a model to evaluate or ship, not to resume); the rest of the first
    checkpoint's contents (config, split, skeleton, examples) kept, the inputs named in
    ``averaged_of``. Weights: finite, non-negative, summing to 1. An existing ``dst`` that is not
    an earlier average is refused unless ``force``; an average with a NaN or infinite weight
    (from an input's) is never written."""
    import torch

    srcs = [Path(s) for s in srcs]
    if len(srcs) < 2:
        raise KeydanceError("averaging needs at least two checkpoints", dst)
    if Path(dst).resolve() in {s.resolve() for s in srcs}:
        raise KeydanceError("the average would overwrite one of its inputs; write it to a new file", dst)
    weights = [1.0 / len(srcs)] * len(srcs) if weights is None else [float(w) for w in weights]
    if (len(weights) != len(srcs) or not all(math.isfinite(w) for w in weights) or min(weights) < 0
            or abs(sum(weights) - 1.0) > 1e-6):
        raise KeydanceError(f"averaging weights must be {len(srcs)} non-negative numbers that sum to 1, "
                            f"got {weights}", dst)
    _check_checkpoint_output(dst, srcs, force, "averaged_of")
    cks = [load_checkpoint(s) for s in srcs]
    first = cks[0]
    kept = [k for k, v in first["model"].items() if k.endswith(_MEASURED) or not v.is_floating_point()]
    for ck, src in zip(cks[1:], srcs[1:]):
        for key in ("skeleton", "split", "excluded", "feature_version"):
            if ck.get(key) != first.get(key):
                raise KeydanceError(f"cannot average: its {key} is not {srcs[0].name}'s", src)
        if any(ck["config"].get(k) != first["config"].get(k) for k in ("kind", "model", "ablation")):
            raise KeydanceError(f"cannot average: a different network from {srcs[0].name}'s", src)
        if ck["model"].keys() != first["model"].keys() or any(
                ck["model"][k].shape != v.shape for k, v in first["model"].items()):
            raise KeydanceError(f"cannot average: its weights are not shaped as {srcs[0].name}'s", src)
        for k in kept:
            if not torch.equal(ck["model"][k], first["model"][k]):
                raise KeydanceError(f"cannot average: its {k} (measured, not learned) differs from "
                                    f"{srcs[0].name}'s", src)
    model = {k: v.clone() if k in kept else
             sum(w * ck["model"][k].double() for w, ck in zip(weights, cks)).to(v.dtype)
             for k, v in first["model"].items()}
    out = {k: v for k, v in first.items() if k not in ("optimizer", "slim_of")}
    bad = [k for k, v in model.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise KeydanceError(f"the average has NaN or infinite weights ({len(bad)} tensors, e.g. {bad[0]}): an input's "
                            "are not finite; nothing was written", dst)
    out["model"] = model
    out["best_val"] = None
    out["averaged_of"] = [{"source": _source_name(s), "step": ck.get("step"), "weight": w}
                          for s, ck, w in zip(srcs, cks, weights)]
    save_checkpoint(out, dst)
    return out
