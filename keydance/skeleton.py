"""Skeleton definitions as data.

A definition is a small TOML file (see ``skeletons/*.toml``): joint names and parents, the
features' root joint, the joints that define facing, the four foot-contact joints, the five
velocity-factor body parts with their joint weights, the contact thresholds and the left/right
name pairs for mirroring. The shipped ones live beside this module; a user adds their own by
dropping a file into a folder named by ``KEYDANCE_SKELETONS`` (``os.pathsep``-separated) or by
passing a ``.toml`` path wherever a skeleton name is accepted.
"""

from __future__ import annotations

import os
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PART_NAMES = ("trunk", "left_arm", "right_arm", "left_leg", "right_leg")
NUM_PARTS = len(PART_NAMES)
#: groups of the velocity-factor columns, by name (PART_NAMES order: the trunk is column 0)
PART_GROUPS = {"limbs": slice(1, None), "trunk": slice(0, 1)}
FACING_KEYS = ("left_hip", "right_hip", "left_shoulder", "right_shoulder")


@dataclass(frozen=True)
class Skeleton:
    """A dataset's skeleton. Index lists are derived from names, in ``joints`` order."""

    name: str
    representation: str  # "rotations" (BVH-like hierarchy) or "points" (positions only)
    joints: tuple[str, ...]
    parents: tuple[int, ...]  # -1 for the root of the tree
    root: str  # the features' root joint (p^r)
    facing: dict[str, str]
    contacts: tuple[str, ...]  # left heel, left toe, right heel, right toe
    parts: dict[str, dict[str, float]]  # part -> joint -> weight, PART_NAMES order
    contact_speed: float = 1.0  # cm/frame
    contact_height: float = 8.0  # cm above the clip's lowest point of that joint
    mirror: tuple[tuple[str, str], ...] = ()
    source_index: tuple[int, ...] | None = None  # points formats: column in the source file
    drop_by_default: str | None = None
    raw: dict = field(default_factory=dict, compare=False, repr=False)

    # ----- derived index helpers -----
    def index(self, name: str) -> int:
        try:
            return self.joints.index(name)
        except ValueError:
            raise KeydanceError(f"skeleton {self.name!r} has no joint {name!r}") from None

    @property
    def num_joints(self) -> int:
        return len(self.joints)

    @property
    def root_index(self) -> int:
        return self.index(self.root)

    @property
    def facing_indices(self) -> tuple[int, int, int, int]:
        return tuple(self.index(self.facing[k]) for k in FACING_KEYS)  # type: ignore[return-value]

    @property
    def contact_indices(self) -> np.ndarray:
        return np.array([self.index(n) for n in self.contacts])

    @property
    def bones(self) -> np.ndarray:
        """(B, 2) child, parent index pairs of the tree."""
        return np.array([(j, p) for j, p in enumerate(self.parents) if p >= 0], dtype=int).reshape(-1, 2)

    def part_weights(self) -> np.ndarray:
        """(5, J) weights, each row normalised to sum 1 (SPEC section 3)."""
        w = np.zeros((len(PART_NAMES), self.num_joints))
        for i, part in enumerate(PART_NAMES):
            for joint, weight in self.parts[part].items():
                w[i, self.index(joint)] = weight
        return w / w.sum(axis=1, keepdims=True)

    def mirror_indices(self) -> np.ndarray:
        """(J,) index of each joint's mirror partner (itself if unpaired)."""
        out = []
        for name in self.joints:
            partner = name
            for a, b in self.mirror:
                if a in name:
                    partner = name.replace(a, b)
                    break
                if b in name:
                    partner = name.replace(b, a)
                    break
            out.append(self.joints.index(partner) if partner in self.joints else self.joints.index(name))
        return np.array(out)

    def to_dict(self) -> dict:
        """Plain data (for checkpoints); ``from_dict`` rebuilds it."""
        return self.raw

    @classmethod
    def from_dict(cls, data: dict, where: str = "<skeleton>") -> "Skeleton":
        return _parse(data, where)


def _joint_tree(entries, where: str) -> tuple[list[str], list[int]]:
    """(names, parent indices, -1 for the root) of a skeleton's ``joints`` entries."""
    if not isinstance(entries, list) or not entries:
        raise KeydanceError("'joints' must be a non-empty list of [name, parent] pairs", where)
    names: list[str] = []
    for e in entries:
        if not isinstance(e, list) or len(e) < 2 or not all(isinstance(x, str) for x in e[:2]):
            raise KeydanceError(f"bad joint entry {e!r}; expected [name, parent]", where)
        names.append(e[0])
    if len(set(names)) != len(names):
        raise KeydanceError("joint names are not unique", where)
    parents = []
    for e in entries:
        if e[1] == "":
            parents.append(-1)
        elif e[1] in names:
            parents.append(names.index(e[1]))
        else:
            raise KeydanceError(f"joint {e[0]!r} has unknown parent {e[1]!r}", where)
    if parents.count(-1) != 1:
        raise KeydanceError("exactly one joint must have no parent", where)
    return names, parents


def _parse(data: dict, where: str) -> Skeleton:
    def need(key: str):
        if key not in data:
            raise KeydanceError(f"skeleton definition is missing {key!r}", where)
        return data[key]

    entries = need("joints")
    names, parents = _joint_tree(entries, where)
    source_index = None
    if all(len(e) >= 3 for e in entries):
        source_index = tuple(int(e[2]) for e in entries)
    facing = need("facing")
    for k in FACING_KEYS:
        if k not in facing or facing[k] not in names:
            raise KeydanceError(f"facing.{k} must name a joint", where)
    contacts = tuple(need("contacts"))
    if len(contacts) != 4 or any(c not in names for c in contacts):
        raise KeydanceError("contacts must name four joints (left heel, left toe, right heel, right toe)", where)
    parts = need("parts")
    for part in PART_NAMES:
        if part not in parts or not parts[part]:
            raise KeydanceError(f"parts.{part} is missing", where)
        for joint, weight in parts[part].items():
            if joint not in names:
                raise KeydanceError(f"parts.{part} names unknown joint {joint!r}", where)
            if not isinstance(weight, (int, float)) or weight <= 0:
                raise KeydanceError(f"parts.{part}.{joint} must be a positive number", where)
    root = data.get("root", names[parents.index(-1)])
    if root not in names:
        raise KeydanceError(f"root {root!r} is not a joint", where)
    # "kind" is what skeleton files and checkpoints before the representation key said.
    representation = data.get("representation", data.get("kind", "rotations"))
    if representation not in ("rotations", "points"):
        raise KeydanceError("representation must be 'rotations' or 'points'", where)
    return Skeleton(
        name=str(need("name")),
        representation=representation,
        joints=tuple(names),
        parents=tuple(parents),
        root=root,
        facing={k: facing[k] for k in FACING_KEYS},
        contacts=contacts,
        parts={p: {j: float(w) for j, w in parts[p].items()} for p in PART_NAMES},
        contact_speed=float(data.get("contact_speed", 1.0)),
        contact_height=float(data.get("contact_height", 8.0)),
        mirror=tuple(tuple(pair) for pair in data.get("mirror", [])),
        source_index=source_index,
        drop_by_default=data.get("drop_by_default"),
        raw=data,
    )


def _search_dirs() -> list[Path]:
    dirs = [Path(p) for p in os.environ.get("KEYDANCE_SKELETONS", "").split(os.pathsep) if p]
    return dirs + [Path(__file__).parent / "skeletons"]


def load_skeleton_file(path: str | os.PathLike) -> Skeleton:
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise KeydanceError("skeleton file not found", path) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise KeydanceError(f"not a valid TOML skeleton definition ({err})", path) from None
    return _parse(data, str(path))


def available_skeletons() -> dict[str, Path]:
    """Name -> definition file; earlier search folders win."""
    found: dict[str, Path] = {}
    for d in _search_dirs():
        if d.is_dir():
            for f in sorted(d.glob("*.toml")):
                found.setdefault(f.stem, f)
    return found


_CACHE: dict[str, Skeleton] = {}


def get_skeleton(name_or_path: str | os.PathLike) -> Skeleton:
    """A shipped or user skeleton by name, or a definition file by path."""
    key = str(name_or_path)
    if key in _CACHE:
        return _CACHE[key]
    if key.endswith(".toml") or os.sep in key:
        skel = load_skeleton_file(key)
    else:
        files = available_skeletons()
        if key not in files:
            raise KeydanceError(f"unknown skeleton {key!r}; known: {', '.join(sorted(files))}")
        skel = load_skeleton_file(files[key])
    _CACHE[key] = skel
    return skel


def recognise(joint_names: list[str] | tuple[str, ...], representation: str | None = None) -> Skeleton | None:
    """The skeleton whose joints all appear in ``joint_names`` (the closest such), or None."""
    names = set(joint_names)
    best, best_extra = None, None
    for skel_name in available_skeletons():
        skel = get_skeleton(skel_name)
        if representation is not None and skel.representation != representation:
            continue
        if set(skel.joints) <= names:
            extra = len(names) - len(skel.joints)
            if best_extra is None or extra < best_extra:
                best, best_extra = skel, extra
    return best


def drop_pattern_matches(pattern: str, names: list[str]) -> list[str]:
    try:
        rx = re.compile(pattern)
    except re.error as err:
        raise KeydanceError(f"--drop-joints {pattern!r} is not a valid regular expression ({err})") from None
    return [n for n in names if rx.search(n)]
