"""BVH as found in the wild: any rotation order per joint, position channels on any joint,
End Sites, CRLF, tabs, large files.

The header is parsed line by line (so errors name the line); the motion block is converted in
one numpy call. Position channels replace the joint's OFFSET, as BVH players do.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write, read_input
from keydance.motion import Motion
from keydance.rotations import euler_to_quat_xyzw, quat_xyzw_to_euler

_CHANNELS = {"xposition", "yposition", "zposition", "xrotation", "yrotation", "zrotation"}


def _read_text(path: Path) -> str:
    if path.is_dir():
        raise KeydanceError("is a folder, expected a BVH file", path)
    data = read_input(path)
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


class _Hierarchy:
    """The HIERARCHY block, read line by line: joints in file order, each with its parent,
    OFFSET, channels and End Site."""

    def __init__(self, path: Path):
        self.path = path
        self.joints: list[str] = []
        self.parents: list[int] = []
        self.offsets: list[list[float]] = []
        self.channels: list[list[str]] = []
        self.end_sites: dict[int, np.ndarray] = {}
        self.stack: list[int] = []  # joint index per open brace; an End Site of joint j is -(j + 2)
        self.pending: int | None = None  # joint whose "{" is expected next
        self.seen_root = False

    def error(self, message: str, lineno: int) -> KeydanceError:
        return KeydanceError(message, self.path, lineno)

    def read(self, lines: list[str]) -> int:
        """Parse from the HIERARCHY line; returns the index of the line after MOTION."""
        start, n = 0, len(lines)
        while start < n and not lines[start].strip():
            start += 1
        if start >= n or lines[start].split()[0].upper() != "HIERARCHY":
            raise self.error("expected 'HIERARCHY' at the start of a BVH file", start + 1)
        for i in range(start + 1, n):
            toks = lines[i].split()
            if toks and toks[0].upper() == "MOTION":
                break
            if toks:
                self.line(toks, i + 1)
        else:
            raise self.error("no MOTION section (truncated header?)", n)
        if not self.joints:
            raise KeydanceError("no ROOT joint in the HIERARCHY", self.path)
        if self.stack or self.pending is not None:
            raise self.error("unbalanced braces in the HIERARCHY", i + 1)
        return i + 1

    def line(self, toks: list[str], lineno: int) -> None:
        key = toks[0].upper()
        handler = {"ROOT": self.joint, "JOINT": self.joint, "END": self.end_site, "{": self.open,
                   "}": self.close, "OFFSET": self.offset, "CHANNELS": self.channel_list}.get(key)
        if handler is None:
            raise self.error(f"unexpected {toks[0]!r} in the HIERARCHY", lineno)
        handler(toks, lineno)

    def in_joint(self) -> bool:
        return bool(self.stack) and self.stack[-1] >= 0

    def joint(self, toks: list[str], lineno: int) -> None:
        if toks[0].upper() == "ROOT":
            if self.seen_root or self.stack:
                raise self.error("only one ROOT is supported, at the top level", lineno)
            self.seen_root = True
        elif not self.in_joint():
            raise self.error("JOINT outside a joint's braces", lineno)
        if len(toks) < 2:
            raise self.error(f"{toks[0]} needs a name", lineno)
        name = " ".join(toks[1:])
        if name in self.joints:
            raise self.error(f"joint name {name!r} appears twice", lineno)
        self.joints.append(name)
        self.parents.append(self.stack[-1] if self.stack else -1)
        self.offsets.append([0.0, 0.0, 0.0])
        self.channels.append([])
        self.pending = len(self.joints) - 1

    def end_site(self, toks: list[str], lineno: int) -> None:
        if not self.in_joint():
            raise self.error("End Site outside a joint", lineno)
        self.pending = -(self.stack[-1] + 2)

    def open(self, toks: list[str], lineno: int) -> None:
        if self.pending is None:
            raise self.error("unexpected '{'", lineno)
        self.stack.append(self.pending)
        self.pending = None

    def close(self, toks: list[str], lineno: int) -> None:
        if not self.stack:
            raise self.error("unbalanced '}'", lineno)
        self.stack.pop()

    def offset(self, toks: list[str], lineno: int) -> None:
        if not self.stack:
            raise self.error("OFFSET outside a joint", lineno)
        if len(toks) != 4:
            raise self.error("OFFSET needs three numbers", lineno)
        vals = [_float(t, self.path, lineno, "OFFSET") for t in toks[1:]]
        if self.stack[-1] >= 0:
            self.offsets[self.stack[-1]] = vals
        else:
            self.end_sites[-2 - self.stack[-1]] = np.array(vals)

    def channel_list(self, toks: list[str], lineno: int) -> None:
        if not self.in_joint():
            raise self.error("CHANNELS outside a joint", lineno)
        if len(toks) < 2 or not toks[1].isdecimal():  # isdigit() admits '²', which int() refuses
            raise self.error("CHANNELS needs a count", lineno)
        count, names = int(toks[1]), toks[2:]
        if len(names) != count:
            raise self.error(f"CHANNELS says {count} but lists {len(names)}", lineno)
        for c in names:
            if c.lower() not in _CHANNELS:
                raise self.error(f"unknown channel {c!r}", lineno)
        if len({c.lower() for c in names}) != len(names):
            raise self.error("a channel is listed twice", lineno)
        self.channels[self.stack[-1]] = [c.lower() for c in names]


def _frame_header(lines: list[str], i: int, path: Path) -> tuple[int, float, int]:
    """The 'Frames: N' and 'Frame Time: dt' lines from index i -> (N, dt, index after them)."""
    n = len(lines)

    def value_of(label: str) -> tuple[str, int]:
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

    value, lineno = value_of("Frames:")
    try:
        frames = int(value)
    except ValueError:
        raise KeydanceError(f"frame count {value!r} is not a whole number", path, lineno) from None
    if frames <= 0:
        raise KeydanceError(f"frame count must be positive, found {frames}", path, lineno)
    value, lineno = value_of("Frame Time:")
    dt = _float(value, path, lineno, "the frame time")
    if dt <= 0:
        raise KeydanceError(f"frame time must be positive, found {value}", path, lineno)
    if not np.isfinite(1.0 / dt):
        raise KeydanceError(f"frame time {value} is too small (the frame rate would be infinite)",
                            path, lineno)
    return frames, dt, i


def _frame_values(rows: list[str], frames: int, num_channels: int, first_row: int, path: Path) -> np.ndarray:
    """The MOTION rows -> (frames, num_channels) float64, converted in one numpy call; on a
    problem, the row that has it is found and named."""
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
    return data


def _motion(h: _Hierarchy, data: np.ndarray, dt: float) -> Motion:
    """Channel values -> Motion: position channels replace the joint's OFFSET, rotation
    channels become quaternions in each joint's own Euler order."""
    frames, J = len(data), len(h.joints)
    offsets = np.array(h.offsets)
    translations = np.broadcast_to(offsets, (frames, J, 3)).copy()
    rotations = np.empty((frames, J, 4))
    orders: list[str] = []
    has_pos = np.zeros(J, bool)
    col = 0
    for j, chans in enumerate(h.channels):
        order, rot_cols = "", []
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
    return Motion(joints=h.joints, parents=np.array(h.parents), fps=1.0 / dt, rotations=rotations,
                  translations=translations, offsets=offsets, channel_orders=orders,
                  has_position_channels=has_pos, end_sites=h.end_sites, source=str(h.path))


def load(path: str | os.PathLike) -> Motion:
    """Read a BVH file; every problem is a KeydanceError naming the file and line."""
    path = Path(path)
    lines = _read_text(path).splitlines()
    h = _Hierarchy(path)
    i = h.read(lines)
    frames, dt, first_row = _frame_header(lines, i, path)
    data = _frame_values(lines[first_row:], frames, sum(len(c) for c in h.channels), first_row, path)
    motion = _motion(h, data, dt)
    # Finite values can still overflow when offsets and positions add up along the chain.
    with np.errstate(over="ignore", invalid="ignore"):  # no RuntimeWarning on stderr
        positions = motion.positions
    if not np.isfinite(positions).all():
        k = int(np.where(~np.isfinite(positions).all(axis=(1, 2)))[0][0])
        raise KeydanceError("joint positions overflow (offsets or position values too large)", path,
                            first_row + k + 1)
    return motion


def _depth_first_root(parents, children: dict[int, list[int]], path) -> int:
    """The one root joint, the joints being in depth-first order from it (as BVH writes them)."""
    roots = [j for j in range(len(parents)) if parents[j] < 0]
    if len(roots) != 1:
        raise KeydanceError("BVH needs exactly one root joint", path)
    order = []

    def walk(j):
        order.append(j)
        for c in children[j]:
            walk(c)

    walk(roots[0])
    if order != list(range(len(parents))):
        raise KeydanceError("joint order is not depth-first; cannot write BVH", path)
    return roots[0]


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

    emit(_depth_first_root(motion.parents, children, path), 0)
    data = np.concatenate(columns, axis=1)
    out.append("MOTION")
    out.append(f"Frames: {motion.num_frames}")
    out.append(f"Frame Time: {1.0 / motion.fps:.7f}")
    header = "\n".join(out) + "\n"
    with atomic_write(path, "w") as fh:
        fh.write(header)
        np.savetxt(fh, data, fmt=f"%.{precision}f")
