"""keydance studio end to end in real Chromium (Debian's chromium and chromium-driver, driven by
Selenium): load a clip, place three keys, move the right arm's speed slider and see the drawn
dance change, export BVH and read it back, save a screenshot to docs/studio.png, then reload the
page and find the whole edit again. Skips where the ``studio`` extra, Selenium, Chromium or
chromedriver is missing."""

from __future__ import annotations

import os
import shutil
import socket
import threading
import time

import numpy as np
import pytest
from conftest import MELODY, REPO, needs_data

pytest.importorskip("fastapi")
uvicorn = pytest.importorskip("uvicorn")
webdriver = pytest.importorskip("selenium.webdriver")

CHROMIUM = next((p for p in (shutil.which("chromium"), "/usr/bin/chromium", shutil.which("chromium-browser"))
                 if p and os.path.exists(p)), None)
DRIVER = next((p for p in (shutil.which("chromedriver"), "/usr/bin/chromedriver") if p and os.path.exists(p)), None)
CK = REPO / "checkpoints" / "melody.pt"
CLIP = MELODY / "DANCE_C_8"
pytestmark = [needs_data,
              pytest.mark.skipif(CHROMIUM is None or DRIVER is None, reason="chromium or chromedriver is not installed"),
              pytest.mark.skipif(not CK.is_file(), reason="checkpoints/melody.pt not found")]
SHOT = REPO / "docs" / "studio.png"


@pytest.fixture(scope="module")
def server():
    """The studio on a free loopback port, in a thread of this process."""
    from keydance.studio.server import create_app

    app = create_app([CLIP], [CK], allowed_hosts=["127.0.0.1", "localhost"])
    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(64)
    srv = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False))
    thread = threading.Thread(target=srv.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{sock.getsockname()[1]}/"
    srv.should_exit = True
    thread.join(timeout=20)
    sock.close()


@pytest.fixture
def browser(tmp_path):
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--window-size=1400,900",
              "--no-first-run", "--disable-background-networking", "--disable-component-update", "--disable-sync",
              f"--user-data-dir={tmp_path / 'profile'}"):
        opts.add_argument(a)
    downloads = tmp_path / "downloads"
    downloads.mkdir()
    opts.add_experimental_option("prefs", {"download.default_directory": str(downloads),
                                           "download.prompt_for_download": False})
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    d = webdriver.Chrome(service=Service(DRIVER), options=opts)
    d.execute_cdp_cmd("Browser.setDownloadBehavior", {"behavior": "allow", "downloadPath": str(downloads)})
    d.downloads = downloads
    try:
        yield d
    finally:
        d.quit()


def _wait(fn, timeout=120.0, what="condition"):
    end = time.time() + timeout
    while time.time() < end:
        v = fn()
        if v:
            return v
        time.sleep(0.1)
    raise AssertionError(f"timed out waiting for {what}")


def _ready(d):
    body = d.find_element("tag name", "body")
    state = body.get_attribute("data-state")
    assert state != "error", d.find_element("id", "status-text").text
    return state == "ready"


def _canvas(d) -> np.ndarray:
    from io import BytesIO

    from PIL import Image

    png = d.find_element("id", "view").screenshot_as_png
    return np.asarray(Image.open(BytesIO(png)).convert("RGB"), float)


def test_studio_end_to_end(server, browser):
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.keys import Keys

    from keydance.io import load_motion

    d = browser
    d.get(server)
    _wait(lambda: _ready(d) and d.find_element("id", "clip-select").get_attribute("value") == "DANCE_C_8",
          what="the page and its clip")
    body = d.find_element("tag name", "body")
    # three keys from frames 100, 150 and 200 of the clip (typed into the frame box)
    frame_box = d.find_element("id", "clip-frame-num")
    for f in ("100", "150", "200"):
        frame_box.clear()
        frame_box.send_keys(f, Keys.ENTER)
        d.find_element("id", "add-key").click()
    _wait(lambda: body.get_attribute("data-keys") == "3", what="three keys")
    _wait(lambda: _ready(d) and (body.get_attribute("data-dance") or "").endswith("-101"), what="the dance")
    first = body.get_attribute("data-dance")
    # the second segment's frame 75, drawn
    d.find_element("id", "view").click()
    ActionChains(d).send_keys(Keys.ARROW_RIGHT * 75).perform()
    _wait(lambda: body.get_attribute("data-frame") == "75", timeout=20, what="frame 75")
    before = _canvas(d)
    # the right arm's speed slider of the selected (second) segment, moved with the keyboard
    assert "frames 50" in d.find_element("id", "segment-title").text
    slider = d.find_element("id", "speed-right_arm")
    for _ in range(16):
        slider.send_keys(Keys.ARROW_RIGHT)
    assert d.find_element("id", "speed-right_arm-v").text == "1.80"
    _wait(lambda: _ready(d) and body.get_attribute("data-dance") not in (None, first), what="the new dance")
    assert body.get_attribute("data-frame") == "75"
    time.sleep(0.2)
    after = _canvas(d)
    changed = np.abs(after - before).max(axis=-1) > 30
    assert changed.sum() > 200, "the drawn dance did not change"
    assert "1 reused" in d.find_element("id", "status-text").text  # the first segment came from the cache
    # export BVH and read it back
    d.find_element("id", "export-bvh").click()
    bvh = d.downloads / "dance.bvh"
    _wait(lambda: bvh.is_file() and not list(d.downloads.glob("*.crdownload")), timeout=60, what="the download")
    m = load_motion(bvh)
    assert m.num_frames == 101 and m.num_joints >= 21
    SHOT.parent.mkdir(exist_ok=True)
    d.save_screenshot(str(SHOT))
    # a reload loses nothing: the keys, the slider and the dance come back from the browser's storage
    edited = body.get_attribute("data-dance")
    d.refresh()

    def back():
        now = d.find_element("tag name", "body")
        return _ready(d) and now.get_attribute("data-keys") == "3" and now.get_attribute("data-dance") == edited

    _wait(back, what="the edit after a reload")
    stored = d.execute_script("return window.keydanceStudio.state.project")
    assert [k["frame"] for k in stored["keys"]] == [100, 150, 200]
    assert stored["keys"][1]["segment"]["speeds"] == {"right_arm": 1.8}
    errors = [e for e in d.get_log("browser") if e["level"] == "SEVERE"]
    assert not errors, errors
