"""The operator's first screen at 1280x800, in a real browser: the e-stop and the held robot's
camera images are in view without scrolling, and the images change as the robot moves."""

from __future__ import annotations

import io
import os
import shutil
import time
from collections.abc import Iterator

import numpy as np
import pytest
from playwright.sync_api import FloatRect

from harness.browser import CHROMIUM, FLAGS, VIEWPORT, WebStack, console_with_web_ui
from harness.processes import free_port, sim_process, wait_until
from server.console.config import ConsoleConfig
from server.protocol.bus import BusConfig
from server.protocol.layout import LEFT_ARM, RIGHT_ARM

pytestmark = [
    pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian chromium is not installed"),
    pytest.mark.realtime,  # a browser on wall-clock time
]
OPERATOR_INPUT = "input.mantine-TextInput-input:visible:not([value^='ws://'])"
CAMERAS = ("env/top", "A/left_wrist", "A/right_wrist")


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[WebStack]:
    tmp = str(tmp_path_factory.mktemp("first-screen"))
    with sim_process("--cameras.top-hz", "5", "--cameras.wrist-hz", "5", tmp_path=tmp) as backend:
        config = ConsoleConfig(port=free_port(), record=False, bus=BusConfig(connect=[backend.endpoint]))
        with console_with_web_ui(config, backend) as web:
            yield web


def in_view(box: FloatRect | None) -> bool:
    return (
        box is not None
        and box["x"] >= 0
        and box["y"] >= 0
        and box["x"] + box["width"] <= VIEWPORT["width"]
        and (box["y"] + box["height"] <= VIEWPORT["height"])
    )


def pixels(locator) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB"), dtype=np.int16)


def test_the_estop_and_the_held_robots_cameras_are_on_the_first_screen_and_move_with_it(stack: WebStack) -> None:
    from playwright.sync_api import ViewportSize, sync_playwright

    app, robots, operator = stack.app, stack.robots, stack.operator
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            page = browser.new_page(viewport=ViewportSize(width=VIEWPORT["width"], height=VIEWPORT["height"]))
            page.goto(app.url)
            page.get_by_role("button", name="Take control").wait_for(timeout=60_000)
            page.locator(OPERATOR_INPUT).first.fill("Ada")
            page.get_by_role("button", name="Take control").click()
            assert wait_until(lambda: operator.call("status").status.holder_operator == "Ada", 30.0, 0.2)
            images = {name: page.locator(f'img[data-camera="{name}"]') for name in CAMERAS}
            for image in images.values():
                image.wait_for(timeout=30_000)  # each camera's first frame
            assert page.evaluate("[window.scrollX, window.scrollY]") == [0, 0]
            estop = page.get_by_role("button", name="E-STOP (both robots)")
            assert in_view(estop.bounding_box()), f"the e-stop is off the first screen: {estop.bounding_box()}"
            for name, image in images.items():
                assert in_view(image.bounding_box()), f"{name} is off the first screen: {image.bounding_box()}"
                box = image.bounding_box()
                assert box is not None and box["width"] >= 80, f"{name} is too small to see: {box}"
            before = {name: pixels(image) for name, image in images.items()}
            if os.environ.get("SAI_FIRST_SCREEN_PNG"):  # to look at it
                page.screenshot(path=os.environ["SAI_FIRST_SCREEN_PNG"])

            # The held robot moves its arms (a script takes it over and drives it through the
            # console, as any device would): its wrist cameras' images change as the frames come.
            assert operator.call("take_control", robot="A", operator="Script", force=True).ok
            assert operator.call("select_source", source="bus:script").ok
            action = robots.hold_pose_action("A")
            action[list(LEFT_ARM)[:2]] += (0.6, -0.4)  # left waist and shoulder
            action[list(RIGHT_ARM)[:2]] += (-0.6, -0.4)
            end = time.monotonic() + 2.5
            while time.monotonic() < end:
                operator.teleop("script", "A", action)
                time.sleep(0.02)
            time.sleep(1.0)  # a few frames at 5 Hz
            for name in ("A/left_wrist", "A/right_wrist"):
                after = pixels(images[name])
                changed = (
                    (np.abs(after - before[name]).sum(axis=2) > 60).mean() if after.shape == before[name].shape else 1.0
                )
                assert changed > 0.05, f"{name}: only {changed:.3f} of the image changed as the arm moved"
            assert in_view(estop.bounding_box()), "the e-stop stays on the first screen"
        finally:
            operator.call("release")
            browser.close()
