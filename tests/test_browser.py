"""The Rerun web viewer, in a real headless Chromium, showing a finished run.

Debian's chromium is installed by scripts/test; playwright drives it with
that executable and --use-angle=swiftshader. The screenshot is kept in
test-artifacts/viewer.png.
"""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import numpy as np

from swarmloc.viz.web import serve, stop

CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parent.parent / "test-artifacts"
ANCHOR_RGB = np.array([230, 60, 60])
LINK_RGB = np.array([60, 160, 60])


def _count_near(img: np.ndarray, rgb: np.ndarray, tol: int = 40) -> int:
    return int((np.abs(img[..., :3].astype(int) - rgb).max(axis=-1) <= tol).sum())


def test_web_viewer_renders_the_robots(runs, tmp_path):
    assert shutil.which("chromium") or Path(CHROMIUM).exists(), "chromium is missing: run scripts/test, which installs it"
    from matplotlib.image import imread
    from playwright.sync_api import sync_playwright

    out = tmp_path / "run"
    r = runs.run(out, "--robots", "5", "--steps", "300", "--seed", "3", "--p", "0.5", "--rerun", "save")
    assert r.returncode == 0, r.stderr
    proc, url = serve(out)
    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "viewer.png"
    try:
        assert url.startswith("http://127.0.0.1:")
        with sync_playwright() as p:
            browser = p.chromium.launch(
                executable_path=CHROMIUM, headless=True,
                args=["--use-angle=swiftshader", "--no-sandbox", "--no-first-run",
                      "--disable-background-networking", "--disable-component-update", "--disable-sync",
                      "--host-resolver-rules=MAP * ~NOTFOUND , EXCLUDE 127.0.0.1"],
            )
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 800})
                page.goto(url)
                # The wasm viewer needs a real wait to load, render and play to the end.
                time.sleep(15)
                deadline = time.monotonic() + 120
                while True:
                    page.screenshot(path=str(shot))
                    img = (imread(str(shot)) * 255).astype(np.uint8)
                    world = img[60:760, :800]  # the world view: left part of the default layout
                    if _count_near(world, ANCHOR_RGB) > 200 and _count_near(world, LINK_RGB) > 200:
                        break
                    assert time.monotonic() < deadline, "the world view never showed the robots"
                    time.sleep(3)
            finally:
                browser.close()
    finally:
        stop(proc)
    # Not a blank or loading page: many colours, and the robots' markers in the world view.
    assert len(np.unique(world.reshape(-1, world.shape[-1])[:, :3], axis=0)) > 100
    assert _count_near(world, ANCHOR_RGB) > 200  # the stationary robot's highlight
    assert _count_near(world, LINK_RGB) > 200  # fused-detection links between robots
