"""End to end in a real browser: headless Chromium (Debian's `chromium`) driven by Playwright opens the
landing page and the 3D viewer; the viewer's canvas must show a rendered scene, not a blank one. Screenshots
go to test-artifacts/. Without Chromium the test skips, except under CI=true, where it fails."""

import os
import pathlib
import shutil
import time

import numpy as np
import pytest
from PIL import Image

import models
from app.bench import CHROMIUM_ARGS
from app.play import Playground, PlaygroundConfig
from app.record import record_episode
from app.world_runner import WorldRunner

ARTIFACTS = pathlib.Path(__file__).resolve().parent.parent / "test-artifacts"
# A screenshot of the 3D viewer waits for a new frame of software WebGL, which a busy machine renders slowly.
SCREENSHOT_MS = 120_000


def untrained(name: str) -> models.RecurrentConvController:
    spheres = 2 if name == "two_objects" else 1
    return models.RecurrentConvController(models.ControllerConfig(num_spheres=spheres)).eval()


def chromium_or_skip() -> str:
    path = shutil.which("chromium") or ("/usr/bin/chromium" if os.path.exists("/usr/bin/chromium") else None)
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        path = None
    if path is None:
        message = "no Chromium (Debian's `chromium`, `apt-get install -y chromium`) or no playwright package"
        if os.environ.get("CI") == "true":
            pytest.fail(f"{message}: the browser test is mandatory under CI=true")
        pytest.skip(message)
    return path


@pytest.fixture
def playground(tmp_path):
    config = PlaygroundConfig(
        viser_port=0,
        api_port=0,
        resolution=8,
        steps_per_second=20.0,
        recordings_dir=str(tmp_path / "recordings"),
    )
    playground = Playground(config, load_policy=untrained)
    playground.start()
    # One short recording, so the landing page has a video to list.
    store = playground.store
    runner = WorldRunner(playground.runner.cfg, task="move", load_policy=untrained)
    record_episode(runner, steps=6, out=store.folder / f"{store.new_name()}.mp4", replay=False)
    yield playground
    playground.stop()


def test_landing_page_and_viewer_render(playground):
    executable = chromium_or_skip()
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(exist_ok=True)
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=executable, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(playground.api_url + "/")
            page.wait_for_selector("video", timeout=15_000)
            assert "fluid-streams" in page.title()
            viewer_link = page.get_attribute("#viewer-link", "href")
            assert viewer_link.rstrip("/").endswith(str(playground.server.get_port()))
            page.wait_for_function("document.getElementById('state').textContent.includes('steps/s')", timeout=15_000)
            page.screenshot(path=str(ARTIFACTS / "browser-landing.png"), full_page=True)

            page.goto(viewer_link)
            # The 3D view is the page's largest canvas (the plots in the panel are canvases too).
            largest = (
                "[...document.querySelectorAll('canvas')].sort((a, b) => b.width * b.height - a.width * a.height)[0]"
            )
            page.wait_for_function(f"(() => {{ const c = {largest}; return c && c.width > 200; }})()", timeout=30_000)
            canvas = page.evaluate_handle(largest).as_element()
            deadline = time.monotonic() + 45.0
            while True:  # software WebGL on 2 shared cores: give the first frames time
                # A clip of the page, not canvas.screenshot(): that one waits for the element to be "stable"
                # over two animation frames, which software WebGL on a loaded machine may not deliver in 30 s.
                page.screenshot(
                    path=str(ARTIFACTS / "browser-canvas.png"), clip=canvas.bounding_box(), timeout=SCREENSHOT_MS
                )
                pixels = np.asarray(Image.open(ARTIFACTS / "browser-canvas.png").convert("RGB")).reshape(-1, 3)
                colours = len(np.unique(pixels // 8, axis=0))
                if colours > 40 or time.monotonic() > deadline:
                    break
                time.sleep(1.0)
            page.screenshot(path=str(ARTIFACTS / "browser-viewer.png"), timeout=SCREENSHOT_MS)
        finally:
            browser.close()
    assert colours > 40, f"the 3D canvas looks blank ({colours} distinct colours); see test-artifacts/"
    assert pixels.std(axis=0).max() > 10
    step = playground.runner.snapshot().step
    time.sleep(0.3)
    assert playground.runner.snapshot().step > step
