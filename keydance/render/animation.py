"""GIF and MP4 stick figures of (T, J, 3) global cm positions, Y up (keyframes red, generated
poses yellow)."""

from __future__ import annotations

import io
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write, check_output_path, finish_write, temporary_beside
from keydance.render.style import BACKGROUND, GEN_COLOUR, KEY_COLOUR, TARGET_COLOUR
from keydance.render.style import bones as _bones
from keydance.render.style import pyplot as _pyplot

# ----------------------------------------------------------------------------- animations

def animation_frames(positions: np.ndarray, parents: Sequence[int], key_frames: Sequence[int] = (),
                     target_trajectory: np.ndarray | None = None, root_index: int = 0, size: int = 480,
                     stride: int = 1, title: str = ""):
    """Yield (size, size, 3) uint8 RGB images of a 3D stick figure, every ``stride``-th frame
    (keyframes always included): the current pose yellow (red on a keyframe), every keyframe
    pose as a faint red ghost, the target root path dashed blue on the floor, the generated
    root path yellow."""
    plt = _pyplot()
    pos = np.asarray(positions, float)
    T = len(pos)
    keys = sorted(int(k) for k in key_frames if 0 <= k < T)
    frames = sorted(set(range(0, T, max(1, int(stride)))) | set(keys))
    bones = _bones(parents)
    floor = float(pos[..., 1].min())
    fig, ax = _stage(plt, pos, floor, size)
    if target_trajectory is not None:
        tr = np.asarray(target_trajectory, float)
        ax.plot(tr[:, 0], -tr[:, 2], np.full(len(tr), floor), "--", color=TARGET_COLOUR, lw=1.2)
    root = pos[:, root_index]
    ax.plot(root[:, 0], -root[:, 2], np.full(T, floor), color=GEN_COLOUR, lw=0.8, alpha=0.5)
    for k in keys:
        for c, p in bones:
            seg = pos[k, [p, c]]
            ax.plot(seg[:, 0], -seg[:, 2], seg[:, 1], color=KEY_COLOUR, lw=1.2, alpha=0.28)
    lines = [ax.plot([], [], [], color=GEN_COLOUR, lw=2.6, solid_capstyle="round")[0] for _ in bones]
    shadow = [ax.plot([], [], [], color="#000000", lw=2.0, alpha=0.35)[0] for _ in bones]
    label = fig.text(0.03, 0.96, "", color="#d8dde3", fontsize=10, va="top", family="monospace")
    if title:
        fig.text(0.97, 0.96, title, color="#8a939d", fontsize=9, va="top", ha="right")
    try:
        for t in frames:
            is_key = t in keys
            colour = KEY_COLOUR if is_key else GEN_COLOUR
            for line, sh, (c, p) in zip(lines, shadow, bones):
                seg = pos[t, [p, c]]
                line.set_data_3d(seg[:, 0], -seg[:, 2], seg[:, 1])
                line.set_color(colour)
                sh.set_data_3d(seg[:, 0], -seg[:, 2], [floor, floor])
            label.set_text(f"frame {t:4d}/{T - 1}" + ("  keyframe" if is_key else ""))
            fig.canvas.draw()
            img = np.asarray(fig.canvas.buffer_rgba())[..., :3]
            yield img.copy()
    finally:
        plt.close(fig)


def _stage(plt, pos: np.ndarray, floor: float, size: int):
    """(figure, 3D axes) framing the whole motion ``pos`` (T, J, 3) cm above its floor grid."""
    lo, hi = pos.reshape(-1, 3).min(0), pos.reshape(-1, 3).max(0)
    centre = (lo + hi) / 2
    half = max(float((hi - lo)[[0, 2]].max()) / 2, float(hi[1] - floor) / 2, 50.0) * 1.05
    dpi = 80
    fig = plt.figure(figsize=(size / dpi, size / dpi), dpi=dpi, facecolor=BACKGROUND)
    ax = fig.add_axes([0, 0, 1, 1], projection="3d", facecolor=BACKGROUND)
    # World (x, y up, z) is drawn as matplotlib's (x, -z, y): a rotation, so nothing is mirrored.
    ax.set_xlim(centre[0] - half, centre[0] + half)
    ax.set_ylim(-centre[2] - half, -centre[2] + half)
    ax.set_zlim(floor, floor + 2 * half)
    ax.set_box_aspect((1, 1, 1), zoom=1.25)
    ax.view_init(elev=15, azim=-60)
    ax.set_axis_off()
    # Floor grid
    g = np.linspace(-half, half, 9)
    for v in g:
        ax.plot([centre[0] + v] * 2, [-centre[2] - half, -centre[2] + half], [floor] * 2, color="#3a4048", lw=0.6)
        ax.plot([centre[0] - half, centre[0] + half], [-centre[2] + v] * 2, [floor] * 2, color="#3a4048", lw=0.6)
    return fig, ax


def _stride_for(T: int, max_frames: int) -> int:
    return max(1, int(np.ceil(T / max_frames)))


def write_gif(path: str | os.PathLike, positions: np.ndarray, parents: Sequence[int], fps: float,
              key_frames: Sequence[int] = (), target_trajectory: np.ndarray | None = None, root_index: int = 0,
              size: int = 400, max_frames: int = 240, title: str = "") -> Path:
    """An animated GIF (looping) of the stick figure; at most ``max_frames`` frames (longer
    dances skip frames evenly, keyframes kept)."""
    from PIL import Image

    path = check_output_path(path, [])
    stride = _stride_for(len(positions), max_frames)
    images = [Image.fromarray(f) for f in animation_frames(positions, parents, key_frames, target_trajectory,
                                                           root_index, size, stride, title)]
    # GIF timing is in 10 ms units; the keyframes kept off-stride make a few frames uneven.
    ms = max(20, int(round(1000.0 * stride / fps / 10)) * 10)
    pal = [im.convert("P", palette=Image.Palette.ADAPTIVE, colors=64) for im in images]
    buf = io.BytesIO()
    pal[0].save(buf, format="GIF", save_all=True, append_images=pal[1:], duration=ms, loop=0, disposal=2,
                comment=b"keydance")  # the mark keydance.outputs knows its own GIFs by
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())
    return path


def mp4_writer_available() -> str | None:
    """'imageio-ffmpeg', 'ffmpeg' (a program on PATH) or None."""
    try:
        import imageio_ffmpeg  # noqa: F401

        return "imageio-ffmpeg"
    except ImportError:
        return "ffmpeg" if shutil.which("ffmpeg") else None


def write_mp4(path: str | os.PathLike, positions: np.ndarray, parents: Sequence[int], fps: float,
              key_frames: Sequence[int] = (), target_trajectory: np.ndarray | None = None, root_index: int = 0,
              size: int = 480, title: str = "") -> Path:
    """An H.264 MP4 of the stick figure, every frame at the motion's rate. Needs imageio-ffmpeg
    (a pip package with its own ffmpeg) or an ``ffmpeg`` program on PATH."""
    import subprocess

    path = check_output_path(path, [])
    how = mp4_writer_available()
    if how is None:
        raise KeydanceError("MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg) or an ffmpeg "
                            "program on PATH; write a GIF (--gif) instead", path)
    size = int(size) // 16 * 16
    frames = animation_frames(positions, parents, key_frames, target_trajectory, root_index, size, 1, title)
    fd, tmp = temporary_beside(path, suffix=".mp4")
    os.close(fd)
    mark = ["-metadata", "comment=keydance"]  # the mark keydance.outputs knows its own MP4s by
    try:
        if how == "imageio-ffmpeg":
            import imageio_ffmpeg

            writer = imageio_ffmpeg.write_frames(tmp, (size, size), fps=float(fps), codec="libx264",
                                                 pix_fmt_out="yuv420p", quality=7, macro_block_size=16,
                                                 ffmpeg_log_level="error", output_params=mark)
            writer.send(None)
            for f in frames:
                writer.send(np.ascontiguousarray(f))
            writer.close()
        else:
            cmd = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
                   f"{size}x{size}", "-r", f"{fps}", "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p", *mark, tmp]
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
            for f in frames:
                proc.stdin.write(np.ascontiguousarray(f).tobytes())
            proc.stdin.close()
            if proc.wait() != 0:
                raise KeydanceError("ffmpeg failed to write the MP4", path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    finish_write(tmp, path)  # now, or with the command's other outputs (keydance.errors.staged_writes)
    return path
