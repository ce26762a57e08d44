"""The bone map: a TOML file of ``joint = "bone"`` pairs (checkpoint joint = armature bone).

Plain Python (no bpy), so that it can be read and tested without Blender; ``fill.load_bone_map``
reads the file and hands its bytes here with the armature's bone names and the checkpoint's
joint names.
"""

from __future__ import annotations

import difflib
import re
import tomllib
from collections.abc import Collection


class FillError(Exception):
    """A problem to show the user in one line; nothing was changed."""


#: what a joint name written into a BVH line must not hold: whitespace (a name is the rest of
#: its JOINT line), braces (the hierarchy's blocks), quotes and control characters
BAD_NAME = re.compile(r'[\s{}"\x00-\x1f\x7f]')


def parse_bone_map(data: bytes, path: str, bones: Collection[str], armature: str = "the armature",
                   joints: Collection[str] | None = None) -> dict[str, str]:
    """{armature bone: checkpoint joint} from the bytes of a bone map.

    The pairs are all at the top level, or all under a ``[bones]`` table; a file with both is
    refused (a pair would otherwise be dropped without a word). UTF-8, with or without a
    byte-order mark. Refused, in one line naming ``path``: text that is not UTF-8 or not TOML, a
    value that is not a name, a joint name that would break a BVH line, a bone ``bones`` lacks or
    one mapped twice, two bones that would share a name, and (``joints`` given: the checkpoint
    skeleton's joint names) a joint the checkpoint's skeleton does not have."""
    where = f"bone map {path}"
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise FillError(f"{where}: not UTF-8 text (byte {e.start}); save it as UTF-8") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise FillError(f"{where}: not TOML ({e})") from None
    if isinstance(doc.get("bones"), dict):
        top = [k for k in doc if k != "bones"]
        if top:
            raise FillError(f"{where}: pairs at the top level ({', '.join(top[:3])}) and under [bones]; put them "
                            "all under [bones], or all at the top level")
        pairs = doc["bones"]
    else:
        pairs = doc
    for ours, theirs in pairs.items():
        if not isinstance(theirs, str):
            raise FillError(f'{where}: {ours} must be a bone name in quotes ({ours} = "BoneName")')
        if not ours or BAD_NAME.search(ours):
            raise FillError(f"{where}: joint name {ours!r} cannot be written into a BVH file (no whitespace, braces, "
                            "quotes or control characters)")
        if not theirs:
            raise FillError(f"{where}: {ours} names no bone (an empty name)")
    renamed = {theirs: ours for ours, theirs in pairs.items()}
    if len(renamed) < len(pairs):
        twice = sorted({t for t in pairs.values() if list(pairs.values()).count(t) > 1})
        raise FillError(f"{where}: bone {twice[0]!r} is mapped to more than one joint")
    missing = [b for b in renamed if b not in bones]
    if missing:
        raise FillError(f"{where}: armature '{armature}' has no bone named {', '.join(missing[:5])}")
    final = [renamed.get(b, b) for b in bones]
    clash = sorted({n for n in final if final.count(n) > 1})
    if clash:
        raise FillError(f"{where}: two bones would be named {clash[0]!r} (map or rename the other)")
    if joints is not None:
        unknown = [j for j in pairs if j not in joints]
        if unknown:
            close = difflib.get_close_matches(unknown[0], list(joints), n=1)
            hint = f" (did you mean {close[0]}?)" if close else ""
            raise FillError(f"{where}: the checkpoint's skeleton has no joint named {unknown[0]!r}{hint}")
    return renamed
