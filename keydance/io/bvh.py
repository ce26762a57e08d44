"""BVH as found in the wild: any rotation order per joint, position channels on any joint,
End Sites, CRLF, tabs, large files.

The header is parsed line by line (so errors name the line); the motion block is converted in
one numpy call. Position channels replace the joint's OFFSET, as BVH players do.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write
from keydance.motion import Motion
from keydance.rotations import euler_to_quat_xyzw, quat_xyzw_to_euler

_CHANNELS = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}


def _read_text(path: Path) -> str:
    if path.is_dir():
        raise KeydanceError("is a folder, expected a BVH file", path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise KeydanceError("file not found", path) from None
    except OSError as err:
        raise KeydanceError(f"cannot read ({err.strerror})", path) from None
    if not data.strip():
        raise KeydanceError("file is empty", path)
    if b"\x00" in data[:4096]:
        raise KeydanceError("binary data, expected a text BVH file", path)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        # Latin-1 decodes anything; but a BVH header is ASCII, so say what is wrong.
        line = data[: err.start].count(b"\n") + 1
        raise KeydanceError("not UTF-8 text, expected a BVH file", path, line) from None


def _float(tok: str, path, line: int, what: str) -> float:
    try:
        v = float(tok)
    except ValueError:
        raise KeydanceError(f"expected a number for {what}, found {tok!r}", path, line) from None
    if not np.isfinite(v):
        raise KeydanceError(f"{what} is not finite ({tok})", path, line)
    return v


def load(path: str | os.PathLike) -> Motion:
    path = Path(path)
    text = _read_text(path)
    lines = text.splitlines()
    joints: list[str] = []
    parents: list[int] = []
    offsets: list[list[float]] = []
    channels: list[list[str]] = []
    end_sites: dict[int, np.ndarray] = {}
    stack: list[int] = []  # joint index per open brace; -2 marks an End Site
    pending: int | None = None  # joint whose "{" is expected next
    i = 0
    n = len(lines)
    while i < n and not lines[i].strip():
        i += 1
    if i >= n or lines[i].split()[0].upper() != "HIERARCHY":
        raise KeydanceError("expected 'HIERARCHY' at the start of a BVH file", path, i + 1)
    i += 1
    seen_root = False
    while i < n:
        toks = lines[i].split()
        lineno = i + 1
        i += 1
        if not toks:
            continue
        key = toks[0].upper()
        if key in ("ROOT", "JOINT"):
            if key == "ROOT":
                if seen_root or stack:
                    raise KeydanceError("only one ROOT is supported, at the top level", path, lineno)
                seen_root = True
            elif not stack or stack[-1] < 0:
                raise KeydanceError("JOINT outside a joint's braces", path, lineno)
            if len(toks) < 2:
                raise KeydanceError(f"{toks[0]} needs a name", path, lineno)
            name = " ".join(toks[1:])
            if name in joints:
                raise KeydanceError(f"joint name {name!r} appears twice", path, lineno)
            joints.append(name)
            parents.append(stack[-1] if stack else -1)
            offsets.append([0.0, 0.0, 0.0])
            channels.append([])
            pending = len(joints) - 1
        elif key == "END":
            if not stack or stack[-1] < 0:
                raise KeydanceError("End Site outside a joint", path, lineno)
            pending = -(stack[-1] + 2)
        elif key == "{":
            if pending is None:
                raise KeydanceError("unexpected '{'", path, lineno)
            stack.append(pending)  # an End Site of joint j is pushed as -(j + 2)
            pending = None
        elif key == "}":
            if not stack:
                raise KeydanceError("unbalanced '}'", path, lineno)
            stack.pop()
        elif key == "OFFSET":
            if not stack:
                raise KeydanceError("OFFSET outside a joint", path, lineno)
            if len(toks) != 4:
                raise KeydanceError("OFFSET needs three numbers", path, lineno)
            vals = [_float(t, path, lineno, "OFFSET") for t in toks[1:]]
            if stack[-1] >= 0:
                offsets[stack[-1]] = vals
            else:
                end_sites[-2 - stack[-1]] = np.array(vals)
        elif key == "CHANNELS":
            if not stack or stack[-1] < 0:
                raise KeydanceError("CHANNELS outside a joint", path, lineno)
            if len(toks) < 2 or not toks[1].isdecimal():  # isdigit() admits '²', which int() refuses
                raise KeydanceError("CHANNELS needs a count", path, lineno)
            count = int(toks[1])
            names = toks[2:]
            if len(names) != count:
                raise KeydanceError(f"CHANNELS says {count} but lists {len(names)}", path, lineno)
            for c in names:
                if c.lower() not in _CHANNELS:
                    raise KeydanceError(f"unknown channel {c!r}", path, lineno)
            if len({c.lower() for c in names}) != len(names):
                raise KeydanceError("a channel is listed twice", path, lineno)
            channels[stack[-1]] = [c.lower() for c in names]
        elif key == "MOTION":
            break
        else:
            raise KeydanceError(f"unexpected {toks[0]!r} in the HIERARCHY", path, lineno)
    else:
        raise KeydanceError("no MOTION section (truncated header?)", path, n)
    if not joints:
        raise KeydanceError("no ROOT joint in the HIERARCHY", path)
    if stack or pending is not None:
        raise KeydanceError("unbalanced braces in the HIERARCHY", path, i)

    # Frames: N / Frame Time: dt
    def header_value(label: str) -> tuple[str, int]:
        nonlocal i
        while i < n and not lines[i].strip():
            i += 1
        if i >= n:
            raise KeydanceError(f"missing '{label}' line after MOTION (truncated file?)", path, n)
        line = lines[i]
        i += 1
        if not line.strip().lower().startswith(label.lower()):
            raise KeydanceError(f"expected '{label}', found {line.strip()[:40]!r}", path, i)
        return line.split(":", 1)[1].strip(), i

    value, lineno = header_value("Frames:")
    try:
        frames = int(value)
    except ValueError:
        raise KeydanceError(f"frame count {value!r} is not a whole number", path, lineno) from None
    if frames <= 0:
        raise KeydanceError(f"frame count must be positive, found {frames}", path, lineno)
    value, lineno = header_value("Frame Time:")
    dt = _float(value, path, lineno, "the frame time")
    if dt <= 0:
        raise KeydanceError(f"frame time must be positive, found {value}", path, lineno)
    if not np.isfinite(1.0 / dt):
        raise KeydanceError(f"frame time {value} is too small (the frame rate would be infinite)",
                            path, lineno)

    num_channels = sum(len(c) for c in channels)
    first_row = i
    rows = [r for r in lines[i:]]
    while rows and not rows[-1].strip():
        rows.pop()
    if len(rows) != frames:
        kind = "fewer" if len(rows) < frames else "more"
        raise KeydanceError(f"header says {frames} frames but the file has {len(rows)} rows ({kind})",
                            path, first_row + min(len(rows), frames) + 1)
    flat = " ".join(rows).split()
    if len(flat) != frames * num_channels:
        for k, r in enumerate(rows):
            if len(r.split()) != num_channels:
                raise KeydanceError(f"expected {num_channels} values per frame, found {len(r.split())}",
                                    path, first_row + k + 1)
    try:
        data = np.array(flat, dtype=np.float64).reshape(frames, num_channels)
    except ValueError:
        for k, r in enumerate(rows):
            for tok in r.split():
                try:
                    float(tok)
                except ValueError:
                    raise KeydanceError(f"expected a number, found {tok!r}", path, first_row + k + 1) from None
        raise KeydanceError("the MOTION section holds a value that is not a number", path,
                            first_row + 1) from None
    if not np.isfinite(data).all():
        k = int(np.where(~np.isfinite(data).all(axis=1))[0][0])
        raise KeydanceError("a value is NaN or infinite", path, first_row + k + 1)

    J = len(joints)
    offsets_a = np.array(offsets)
    translations = np.broadcast_to(offsets_a, (frames, J, 3)).copy()
    rotations = np.empty((frames, J, 4))
    orders: list[str] = []
    has_pos = np.zeros(J, bool)
    col = 0
    for j, chans in enumerate(channels):
        order = ""
        rot_cols = []
        for c in chans:
            if c.endswith("position"):
                translations[:, j, "xyz".index(c[0])] = data[:, col]
                has_pos[j] = True
            else:
                order += c[0].upper()
                rot_cols.append(col)
            col += 1
        rotations[:, j] = euler_to_quat_xyzw(data[:, rot_cols], order)
        orders.append(order if len(order) == 3 else "ZXY")
    motion = Motion(
        joints=joints, parents=np.array(parents), fps=1.0 / dt, rotations=rotations,
        translations=translations, offsets=offsets_a, channel_orders=orders,
        has_position_channels=has_pos, end_sites=end_sites, source=str(path),
    )
    # Finite values can still overflow when offsets and positions add up along the chain.
    with np.errstate(over="ignore", invalid="ignore"):  # no RuntimeWarning on stderr
        positions = motion.positions
    if not np.isfinite(positions).all():
        k = int(np.where(~np.isfinite(positions).all(axis=(1, 2)))[0][0])
        raise KeydanceError("joint positions overflow (offsets or position values too large)", path,
                            first_row + k + 1)
    return motion


def save(motion: Motion, path: str | os.PathLike, precision: int = 6) -> None:
    """Write a rotation Motion as BVH (atomically). Position channels where the joint is the
    root or has them; rotations in each joint's own Euler order (ZXY where unknown)."""
    if not motion.has_rotations:
        raise KeydanceError("BVH needs joint rotations; this motion has positions only "
                            "(write .npz or .json instead)", path)
    J = motion.num_joints
    orders = motion.channel_orders or ["ZXY"] * J
    has_pos = motion.has_position_channels if motion.has_position_channels is not None else np.zeros(J, bool)
    has_pos = has_pos.copy()
    has_pos[motion.parents < 0] = True
    offsets = motion.offsets if motion.offsets is not None else motion.translations[0]
    children = {j: [] for j in range(J)}
    for j, p in enumerate(motion.parents):
        if p >= 0:
            children[int(p)].append(j)
    out: list[str] = ["HIERARCHY"]
    columns = []

    def emit(j: int, depth: int):
        pad = "  " * depth
        out.append(f"{pad}{'ROOT' if motion.parents[j] < 0 else 'JOINT'} {motion.joints[j]}")
        out.append(pad + "{")
        off = offsets[j]
        out.append(f"{pad}  OFFSET {off[0]:.{precision}f} {off[1]:.{precision}f} {off[2]:.{precision}f}")
        names = []
        if has_pos[j]:
            names += ["Xposition", "Yposition", "Zposition"]
            columns.append(motion.translations[:, j])
        names += [f"{a}rotation" for a in orders[j]]
        columns.append(quat_xyzw_to_euler(motion.rotations[:, j], orders[j]))
        out.append(f"{pad}  CHANNELS {len(names)} {' '.join(names)}")
        for c in children[j]:
            emit(c, depth + 1)
        if not children[j]:
            end = motion.end_sites.get(j, np.zeros(3))
            out.append(f"{pad}  End Site")
            out.append(pad + "  {")
            out.append(f"{pad}    OFFSET {end[0]:.{precision}f} {end[1]:.{precision}f} {end[2]:.{precision}f}")
            out.append(pad + "  }")
        out.append(pad + "}")

    roots = [j for j in range(J) if motion.parents[j] < 0]
    if len(roots) != 1:
        raise KeydanceError("BVH needs exactly one root joint", path)
    order_check = []

    def walk(j):
        order_check.append(j)
        for c in children[j]:
            walk(c)

    walk(roots[0])
    if order_check != list(range(J)):
        raise KeydanceError("joint order is not depth-first; cannot write BVH", path)
    emit(roots[0], 0)
    data = np.concatenate(columns, axis=1)
    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {1.0 / motion.fps:.7f}")
    header = "\n".join(out) + "\n"
    with atomic_write(path, "w") as fh:
        fh.write(header)
        np.savetxt(fh, data, fmt=f"%.{precision}f")
