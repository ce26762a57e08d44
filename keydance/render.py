"""Pictures of motion: GIF/MP4 stick figures, trajectory and velocity-factor plots, and a
one-file HTML viewer.

Colours follow the paper's Figure 1: keyframe poses red, generated poses yellow. All positions
are (T, J, 3) global cm, Y up; plots look at the floor plane (x, z). matplotlib (Agg backend) is
imported inside the functions so that importing keydance stays fast.
"""

from __future__ import annotations

import io
import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from keydance.errors import KeydanceError, atomic_write, check_output_path
from keydance.skeleton import PART_NAMES

KEY_COLOUR = "#e0302a"
GEN_COLOUR = "#f5c518"
TARGET_COLOUR = "#5b8fd6"
BACKGROUND = "#1d2126"


def _pyplot():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _bones(parents: Sequence[int]) -> list[tuple[int, int]]:
    return [(j, int(p)) for j, p in enumerate(parents) if p >= 0]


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
    pal[0].save(buf, format="GIF", save_all=True, append_images=pal[1:], duration=ms, loop=0, disposal=2)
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
    import tempfile

    path = check_output_path(path, [])
    how = mp4_writer_available()
    if how is None:
        raise KeydanceError("MP4 needs the imageio-ffmpeg package (pip install imageio-ffmpeg) or an ffmpeg "
                            "program on PATH; write a GIF (--gif) instead", path)
    if not path.parent.exists():
        raise KeydanceError("output folder does not exist", path.parent)
    size = int(size) // 16 * 16
    frames = animation_frames(positions, parents, key_frames, target_trajectory, root_index, size, 1, title)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".mp4", dir=path.parent)
    os.close(fd)
    try:
        if how == "imageio-ffmpeg":
            import imageio_ffmpeg

            writer = imageio_ffmpeg.write_frames(tmp, (size, size), fps=float(fps), codec="libx264",
                                                 pix_fmt_out="yuv420p", quality=7, macro_block_size=16,
                                                 ffmpeg_log_level="error")
            writer.send(None)
            for f in frames:
                writer.send(np.ascontiguousarray(f))
            writer.close()
        else:
            cmd = ["ffmpeg", "-y", "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24", "-s",
                   f"{size}x{size}", "-r", f"{fps}", "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p", tmp]
            proc = subprocess.Popen(cmd, stdin=subprocess.PIPE)
            for f in frames:
                proc.stdin.write(np.ascontiguousarray(f).tobytes())
            proc.stdin.close()
            if proc.wait() != 0:
                raise KeydanceError("ffmpeg failed to write the MP4", path)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


# ----------------------------------------------------------------------------- plots

def plot_trajectory(path: str | os.PathLike, target: np.ndarray, generated: np.ndarray | Sequence[np.ndarray],
                    key_frames: Sequence[int] = (), title: str = "Root trajectory (top view)") -> Path:
    """Top-down target vs generated root path (the paper's Figure 4). target: (T, 3) cm;
    generated: (T, 3) or a list of candidates' (T, 3) paths (the first drawn boldest)."""
    plt = _pyplot()
    path = check_output_path(path, [])
    gens = [np.asarray(generated, float)] if np.ndim(generated) == 2 else [np.asarray(g, float) for g in generated]
    target = np.asarray(target, float)
    fig, ax = plt.subplots(figsize=(6, 6), dpi=100)
    ax.plot(target[:, 0], target[:, 2], "--", color=TARGET_COLOUR, lw=2, label="target")
    for i, g in enumerate(gens):
        ax.plot(g[:, 0], g[:, 2], color="#d08c00" if i == 0 else "#c9a866", lw=2 if i == 0 else 1,
                alpha=1 if i == 0 else 0.7, label="generated" if i == 0 else ("other variants" if i == 1 else None))
    keys = [int(k) for k in key_frames]
    if keys:
        ax.scatter(target[keys, 0], target[keys, 2], color=KEY_COLOUR, zorder=5, s=40, label="keyframes")
        for n, k in enumerate(keys):
            ax.annotate(f"K{n + 1}", (target[k, 0], target[k, 2]), textcoords="offset points", xytext=(6, 6),
                        color=KEY_COLOUR, fontsize=9)
    ax.scatter([gens[0][0, 0]], [gens[0][0, 2]], marker="o", facecolors="none", edgecolors="k", s=80, zorder=6,
               label="start")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("z (cm)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    _save_fig(fig, path)
    return path


def plot_velocity_factors(path: str | os.PathLike, target: np.ndarray, generated: np.ndarray,
                          key_frames: Sequence[int] = (), fps: float | None = None) -> Path:
    """The five target vs generated velocity-factor curves (cm/frame), one panel per part;
    frame 0 (not a control) is left out. target, generated: (T, 5)."""
    plt = _pyplot()
    path = check_output_path(path, [])
    target = np.asarray(target, float)
    generated = np.asarray(generated, float)
    t = np.arange(len(target))
    fig, axes = plt.subplots(5, 1, figsize=(8, 9), dpi=100, sharex=True)
    for i, (ax, part) in enumerate(zip(axes, PART_NAMES)):
        ax.plot(t[1:], target[1:, i], "--", color=TARGET_COLOUR, lw=1.5, label="target")
        ax.plot(t[1:], generated[1:, i], color="#d08c00", lw=1.5, label="generated")
        for k in key_frames:
            ax.axvline(k, color=KEY_COLOUR, lw=0.8, alpha=0.6)
        ax.set_ylabel(part.replace("_", " "), fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Velocity factors (cm/frame); keyframes in red")
    axes[-1].set_xlabel("frame" + (f" ({fps:g} fps)" if fps else ""))
    fig.tight_layout()
    _save_fig(fig, path)
    return path


def _save_fig(fig, path: Path) -> None:
    plt = _pyplot()
    buf = io.BytesIO()
    fmt = path.suffix.lower().lstrip(".") or "png"
    try:
        fig.savefig(buf, format=fmt)
    except ValueError as err:
        plt.close(fig)
        raise KeydanceError(f"cannot write a plot in this format ({err})", path) from None
    plt.close(fig)
    with atomic_write(path) as fh:
        fh.write(buf.getvalue())


# ----------------------------------------------------------------------------- HTML viewer

def write_html(path: str | os.PathLike, positions: np.ndarray, parents: Sequence[int], fps: float,
               key_frames: Sequence[int] = (), target_trajectory: np.ndarray | None = None, root_index: int = 0,
               joints: Sequence[str] = (), title: str = "keydance") -> Path:
    """A self-contained HTML viewer (no network): the dance on a canvas with orbit (drag),
    zoom (wheel), play/pause (button or space), a scrub slider with the keyframes marked on the
    timeline (click a marker to jump), arrow keys to step. When it has drawn its first frame
    it sets ``data-drawn="1"`` on <body>."""
    path = check_output_path(path, [])
    pos = np.asarray(positions, float)
    data = dict(
        title=str(title), fps=float(fps), frames=len(pos), joints=list(joints),
        bones=[[c, p] for c, p in _bones(parents)], keys=sorted(int(k) for k in key_frames),
        root=int(root_index),
        # cm, one decimal: the file stays small and nothing visible is lost
        pos=np.round(pos.reshape(len(pos), -1), 1).tolist(),
        target=None if target_trajectory is None else np.round(np.asarray(target_trajectory, float), 1).tolist(),
    )
    blob = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    html = _HTML.replace("__TITLE__", _escape(title)).replace("__DATA__", blob)
    with atomic_write(path, "w") as fh:
        fh.write(html)
    return path


def _escape(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


_HTML = r"""<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>__TITLE__</title>
<style>
  html, body { margin: 0; background: #1d2126; color: #d8dde3; font: 13px system-ui, sans-serif; }
  #wrap { display: flex; flex-direction: column; height: 100vh; }
  canvas#view { flex: 1; width: 100%; display: block; cursor: grab; }
  #bar { padding: 6px 12px 10px; background: #262b31; }
  #row { display: flex; align-items: center; gap: 10px; }
  button { background: #3a4048; color: #eee; border: 0; border-radius: 4px; padding: 5px 12px; cursor: pointer; }
  #scrub { flex: 1; }
  #timeline { position: relative; height: 12px; margin: 2px 0 0 0; }
  .key { position: absolute; top: 0; width: 4px; height: 12px; margin-left: -2px; background: #e0302a;
         border-radius: 1px; cursor: pointer; }
  #label { font-family: monospace; min-width: 170px; text-align: right; }
  #help { color: #8a939d; font-size: 11px; margin-top: 4px; }
</style>
</head>
<body>
<div id="wrap">
  <canvas id="view"></canvas>
  <div id="bar">
    <div id="row">
      <button id="play">Play</button>
      <input id="scrub" type="range" min="0" max="0" value="0">
      <span id="label"></span>
    </div>
    <div id="timeline"></div>
    <div id="help">drag: orbit &middot; wheel: zoom &middot; space: play/pause &middot; arrows: step
      &middot; <span style="color:#e0302a">red</span> keyframes, <span style="color:#f5c518">yellow</span>
      generated, <span style="color:#5b8fd6">blue dashed</span> target root path</div>
  </div>
</div>
<script>
"use strict";
const D = __DATA__;
(function () {
  const canvas = document.getElementById("view");
  const ctx = canvas.getContext("2d");
  const scrub = document.getElementById("scrub");
  const label = document.getElementById("label");
  const playBtn = document.getElementById("play");
  const timeline = document.getElementById("timeline");
  const T = D.frames, J = D.pos[0].length / 3;
  const keySet = new Set(D.keys);
  scrub.max = String(T - 1);
  // Scene bounds: centre on the floor under the motion's middle.
  let minY = Infinity, cx = 0, cz = 0, span = 50, n = 0;
  let lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const f of D.pos) for (let j = 0; j < J; j++) for (let a = 0; a < 3; a++) {
    const v = f[3 * j + a]; if (v < lo[a]) lo[a] = v; if (v > hi[a]) hi[a] = v;
  }
  minY = lo[1]; cx = (lo[0] + hi[0]) / 2; cz = (lo[2] + hi[2]) / 2;
  span = Math.max(hi[0] - lo[0], hi[2] - lo[2], hi[1] - lo[1], 100);
  const cy = minY + (hi[1] - minY) / 2;
  let yaw = -0.6, pitch = 0.35, zoom = 1.0, frame = 0, playing = false, last = null, acc = 0;

  function project(x, y, z) {
    // orbit camera around (cx, cy, cz); returns [sx, sy, depth]
    // Rotations only (yaw about Y, then pitch about the screen's x axis), so the right-handed
    // world is not mirrored: screen right = x1, up = y2, out of the screen = z2.
    x -= cx; y -= cy; z -= cz;
    const c = Math.cos(yaw), s = Math.sin(yaw);
    const x1 = c * x + s * z, z1 = -s * x + c * z;
    const cp = Math.cos(pitch), sp = Math.sin(pitch);
    const y2 = cp * y - sp * z1, z2 = sp * y + cp * z1;
    const dist = span * 2.2;
    const f = Math.min(canvas.width, canvas.height) * 0.6 / span * (dist / Math.max(dist - z2, 1e-3)) * zoom;
    return [canvas.width / 2 + x1 * f, canvas.height / 2 - y2 * f, -z2];
  }
  function line(a, b, colour, width, dash) {
    ctx.strokeStyle = colour; ctx.lineWidth = width; ctx.setLineDash(dash || []);
    ctx.beginPath(); ctx.moveTo(a[0], a[1]); ctx.lineTo(b[0], b[1]); ctx.stroke();
  }
  function joint(f, j) { const p = D.pos[f]; return [p[3 * j], p[3 * j + 1], p[3 * j + 2]]; }
  function drawPose(f, colour, width, alpha) {
    ctx.globalAlpha = alpha;
    for (const [c, p] of D.bones) {
      const a = joint(f, p), b = joint(f, c);
      line(project(a[0], a[1], a[2]), project(b[0], b[1], b[2]), colour, width);
    }
    ctx.globalAlpha = 1;
  }
  function draw() {
    const w = canvas.clientWidth, h = canvas.clientHeight;
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    ctx.fillStyle = "#1d2126"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    ctx.lineCap = "round";
    // floor grid
    const g = span * 0.75, steps = 10;
    for (let i = 0; i <= steps; i++) {
      const v = -g + 2 * g * i / steps;
      line(project(cx + v, minY, cz - g), project(cx + v, minY, cz + g), "#363c44", 1);
      line(project(cx - g, minY, cz + v), project(cx + g, minY, cz + v), "#363c44", 1);
    }
    if (D.target) {  // one path, so the dashes run on along it
      ctx.strokeStyle = "#5b8fd6"; ctx.lineWidth = 1.5; ctx.setLineDash([6, 5]);
      ctx.beginPath();
      D.target.forEach((a, t) => {
        const q = project(a[0], minY, a[2]);
        if (t === 0) ctx.moveTo(q[0], q[1]); else ctx.lineTo(q[0], q[1]);
      });
      ctx.stroke(); ctx.setLineDash([]);
    }
    ctx.globalAlpha = 0.6;
    for (let t = 1; t <= frame; t++) {
      const a = joint(t - 1, D.root), b = joint(t, D.root);
      line(project(a[0], minY, a[2]), project(b[0], minY, b[2]), "#f5c518", 1);
    }
    ctx.globalAlpha = 1;
    for (const k of D.keys) if (k !== frame) drawPose(k, "#e0302a", 1.5, 0.3);
    // shadow, then the pose
    ctx.globalAlpha = 0.35;
    for (const [c, p] of D.bones) {
      const a = joint(frame, p), b = joint(frame, c);
      line(project(a[0], minY, a[2]), project(b[0], minY, b[2]), "#000", 3);
    }
    ctx.globalAlpha = 1;
    drawPose(frame, keySet.has(frame) ? "#e0302a" : "#f5c518", 3.5, 1);
    label.textContent = "frame " + frame + " / " + (T - 1) + (keySet.has(frame) ? "  keyframe" : "");
    scrub.value = String(frame);
    ctx.fillStyle = "#8a939d"; ctx.font = "12px system-ui, sans-serif";
    ctx.fillText(D.title, 12, 20);
    document.body.dataset.drawn = "1";
  }
  function setFrame(f) { frame = Math.max(0, Math.min(T - 1, f | 0)); draw(); }
  function tick(now) {
    if (!playing) return;
    if (last !== null) acc += (now - last) / 1000 * D.fps;
    last = now;
    if (acc >= 1) { const s = Math.floor(acc); acc -= s; frame = (frame + s) % T; draw(); }
    requestAnimationFrame(tick);
  }
  function toggle() {
    playing = !playing; playBtn.textContent = playing ? "Pause" : "Play";
    last = null; acc = 0; if (playing) requestAnimationFrame(tick);
  }
  playBtn.addEventListener("click", toggle);
  scrub.addEventListener("input", () => setFrame(parseInt(scrub.value, 10)));
  for (const k of D.keys) {
    const m = document.createElement("div");
    m.className = "key"; m.title = "keyframe at frame " + k;
    m.style.left = (T > 1 ? 100 * k / (T - 1) : 0) + "%";
    m.addEventListener("click", () => setFrame(k));
    timeline.appendChild(m);
  }
  let drag = null;
  canvas.addEventListener("mousedown", (e) => { drag = [e.clientX, e.clientY]; canvas.style.cursor = "grabbing"; });
  window.addEventListener("mouseup", () => { drag = null; canvas.style.cursor = "grab"; });
  window.addEventListener("mousemove", (e) => {
    if (!drag) return;
    yaw += (e.clientX - drag[0]) * 0.01;
    pitch = Math.max(-1.45, Math.min(1.45, pitch + (e.clientY - drag[1]) * 0.01));
    drag = [e.clientX, e.clientY]; draw();
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault(); zoom = Math.max(0.2, Math.min(8, zoom * Math.exp(-e.deltaY * 0.001))); draw();
  }, { passive: false });
  window.addEventListener("keydown", (e) => {
    if (e.code === "Space") { e.preventDefault(); toggle(); }
    else if (e.code === "ArrowRight") setFrame(frame + 1);
    else if (e.code === "ArrowLeft") setFrame(frame - 1);
  });
  window.addEventListener("resize", draw);
  draw();
})();
</script>
</body>
</html>
"""
