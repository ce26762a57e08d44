"""``keydance models``: where the shipped models are, and what each one can do.

The shipped models are the ``checkpoints/`` folder beside the installed ``keydance`` package
(the repository's, for an editable install: the folder ``keydance demo`` takes its model from),
wherever the executable itself lives. Programs that drive keydance from outside (the Blender
add-on) ask this command instead of guessing a path. Each model is described by its file, its
version, its skeleton, its family, the control levels it serves
(``keydance.synthesis.levels``) and whether it serves ``keys``, i.e. predicts the root path
itself when no path is given.
"""

from __future__ import annotations

import json
from pathlib import Path


def shipped_folder() -> Path:
    """The shipped models' folder: ``checkpoints/`` beside the ``keydance`` package."""
    from keydance.demo import DEFAULT_CHECKPOINT

    return DEFAULT_CHECKPOINT.parent


def describe(path: Path) -> dict:
    """One model's facts (loads and builds its network: the levels are the network's own answer)."""
    from keydance.model.registry import kind_of
    from keydance.synthesis.levels import LEVELS, serves
    from keydance.synthesis.pipeline import load_model

    net, skel, ck = load_model(path)
    levels = [level for level in LEVELS if serves(net, level)]
    return {"path": str(path.resolve()), "name": path.name, "version": ck.get("version"),
            "skeleton": skel.name, "family": kind_of(ck["config"]), "levels": levels,
            "predicts_path": "keys" in levels}


def listing(paths: list[str]) -> dict:
    """{"folder": the folder listed (null for files named), "models": [facts, ...]}. No paths: the
    shipped folder; a folder: its ``.pt`` files, in name order, an unreadable one with an
    ``error`` in place of its facts; a file: that checkpoint (unreadable: KeydanceError)."""
    from keydance.errors import KeydanceError

    if not paths:
        folder = shipped_folder()
        if not folder.is_dir():
            raise KeydanceError(f"no shipped models folder at {folder}: this keydance was installed without the "
                                "repository's checkpoints/ (install the checkout with pip install -e, or name a "
                                "folder: keydance models DIR)")
        paths = [str(folder)]
    folder, models = None, []
    for p in map(Path, paths):
        if p.is_dir():
            folder = str(p.resolve()) if len(paths) == 1 else None
            for f in sorted(p.glob("*.pt")):
                try:
                    models.append(describe(f))
                except KeydanceError as e:
                    models.append({"path": str(f.resolve()), "name": f.name, "error": str(e)})
        elif p.is_file():
            models.append(describe(p))
        else:
            raise KeydanceError("no such checkpoint or folder", p)
    return {"folder": folder, "models": models}


def _line(m: dict) -> str:
    if "error" in m:
        return f"{m['name']}: unreadable ({m['error']})"
    path = "predicts the root path" if m["predicts_path"] else "needs a root path"
    version = f" ({m['version']})" if m.get("version") else ""
    return f"{m['name']}{version}: skeleton {m['skeleton']}, {m['family']}, {path}; levels {', '.join(m['levels'])}"


def _models(args) -> None:
    out = listing(args.paths)
    if args.json:
        print(json.dumps(out, indent=1))
        return
    if out["folder"] is not None:
        print(f"models folder: {out['folder']}")
    if not out["models"]:
        print("no models (.pt files)")
    for m in out["models"]:
        print(_line(m))


def register(sub) -> None:
    m = sub.add_parser("models", help="the shipped models' folder and the models in it",
                       description="Print where the shipped models are (checkpoints/ beside the installed keydance "
                                   "package) and describe each: version, skeleton, family, the control levels it "
                                   "serves, and whether it predicts the root path (serves the keys level). With "
                                   "paths, describe those checkpoints, or the .pt files of those folders.")
    m.add_argument("paths", nargs="*", metavar="PATH", help="checkpoints (.pt) or folders of them (default: the "
                                                             "shipped folder)")
    m.add_argument("--json", action="store_true",
                   help='machine-readable: {"folder": ..., "models": [{"path", "name", "version", "skeleton", '
                        '"family", "levels", "predicts_path"}, ...]}')
    m.set_defaults(func=_models)
