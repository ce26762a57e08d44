"""The self-contained HTML viewer: no network references, and in headless Chromium it draws
(sets data-drawn on <body>) with no console errors and gives a non-blank screenshot. The
browser tests skip where Chromium is not installed (CI installs it)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess

import numpy as np
import pytest
from conftest import CYPRUS_23, needs_data

CHROMIUM = next((p for p in (shutil.which("chromium"), "/usr/bin/chromium", shutil.which("chromium-browser"),
                             shutil.which("google-chrome")) if p and os.path.exists(p)), None)
needs_chromium = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed")


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    """A viewer page of 40 frames of a Cyprus clip, keyframes at 0, 20 and 39."""
    from keydance.io import load_motion
    from keydance.render.viewer import write_html

    clip = load_motion(CYPRUS_23 / "Sophie_Sad.bvh")
    skel = clip.skeleton
    pos = clip.select(skel.joints)[200:240]
    path = tmp_path_factory.mktemp("viewer") / "view.html"
    write_html(path, pos, skel.parents, 30.0, key_frames=[0, 20, 39], target_trajectory=pos[:, 0] + [5, 0, 0],
               joints=skel.joints, title="test <page>")
    return path


def _chromium(page, *extra, tmp) -> subprocess.CompletedProcess:
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--no-first-run", "--disable-sync", f"--user-data-dir={tmp / 'profile'}",
             "--enable-logging=stderr", "--v=0", "--window-size=800,600", "--virtual-time-budget=3000"]
    return subprocess.run([CHROMIUM, *flags, *extra, page.as_uri()], capture_output=True, text=True, timeout=90)


@needs_data
def test_page_is_self_contained(page):
    html = page.read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", html)
    assert "test &lt;page&gt;" in html  # the title is escaped
    assert html.count('"keys":[0,20,39]') == 1


@needs_data
@needs_chromium
def test_viewer_draws_without_console_errors(page, tmp_path):
    p = _chromium(page, "--dump-dom", tmp=tmp_path)
    assert 'data-drawn="1"' in p.stdout, p.stderr[-2000:]
    # The viewer logs nothing, so any console line (an uncaught exception, console.error) is a fault.
    errors = [ln for ln in p.stderr.splitlines() if "Uncaught" in ln or ":CONSOLE" in ln]
    assert not errors, "\n".join(errors)
    assert p.stdout.count('class="key"') == 3  # the keyframe markers on the timeline


@needs_data
@needs_chromium
def test_viewer_screenshot_is_not_blank(page, tmp_path):
    from PIL import Image

    shot = tmp_path / "shot.png"
    _chromium(page, f"--screenshot={shot}", tmp=tmp_path)
    assert shot.is_file()
    img = np.asarray(Image.open(shot).convert("RGB"), float)
    assert img.var() > 0
    # The figure is drawn: some pixels are the generated yellow or the keyframe red.
    yellow = (img[..., 0] > 200) & (img[..., 1] > 160) & (img[..., 2] < 90)
    red = (img[..., 0] > 180) & (img[..., 1] < 90) & (img[..., 2] < 90)
    assert (yellow | red).sum() > 50
