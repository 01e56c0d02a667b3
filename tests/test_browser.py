"""The console in a real browser: Debian's chromium driven by playwright (no browser download)."""

from __future__ import annotations

import io
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from datastore import channels as ch
from datastore.catalog import read_info
from datastore.layout import DatasetLayout
from harness.browser import CHROMIUM, DRAW_COUNTERS, FLAGS, READ_COUNTERS, VIEWPORT, console_with_web_ui
from harness.processes import (
    BackendProcess,
    OperatorClient,
    RobotClient,
    first_executed_ns,
    free_port,
    recorded_events,
    sim_process,
    spawn_cli,
    stop_process,
    wait_until,
)
from policies.node import PolicyNode
from policies.scripted import ScriptedPolicy
from server.console.config import ConsoleConfig
from server.eval.checkpoints import checkpoints
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import BusConfig
from server.protocol.layout import BASE, LEFT_ARM
from tests.test_stage3 import SweepWaist
from web_panels.app import ConsoleApp
from web_panels.tab_lease import MISSES_TO_RELEASE, PERIOD_S, TIMEOUT_S

MAX_DRAW_CALLS_PER_FRAME = 8
# The control panel's first text input; viser's connection popover has one holding the ws:// URL.
OPERATOR_INPUT = "input.mantine-TextInput-input:visible:not([value^='ws://'])"

pytestmark = [
    pytest.mark.skipif(shutil.which("chromium") is None, reason="Debian chromium is not installed"),
    pytest.mark.realtime,  # a browser on wall-clock time: run alone, never beside the CPU-heavy tests
]


@dataclass
class Stack:
    backend: BackendProcess
    app: ConsoleApp
    robots: RobotClient
    operator: OperatorClient
    url: str


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = str(tmp_path_factory.mktemp("browser"))
    with sim_process("--cameras.top-hz", "5", "--cameras.wrist-hz", "0", tmp_path=tmp) as backend:
        config = ConsoleConfig(
            port=free_port(), dataset=Path(tmp) / "dataset", bus=BusConfig(connect=[backend.endpoint])
        )
        with console_with_web_ui(config, backend) as web:
            yield Stack(backend, web.app, web.robots, web.operator, web.app.url)


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        chromium = p.chromium.launch(executable_path=CHROMIUM, args=FLAGS)
        try:
            yield chromium
        finally:
            chromium.close()


def open_page(browser, url: str):
    page = browser.new_page(viewport=VIEWPORT)
    page.add_init_script(DRAW_COUNTERS)
    page.goto(url)
    # Ready when the control panel is there and the scene has drawn (SwiftShader is slow at first).
    page.get_by_role("button", name="Take control").wait_for(timeout=60_000)
    page.locator("canvas").first.wait_for(timeout=60_000)
    return page


def take_control_in(page, stack: Stack, operator: str) -> None:
    """Name yourself and click "Take control" of robot A, as an operator would; wait until held."""
    page.locator(OPERATOR_INPUT).first.fill(operator)
    page.get_by_role("button", name="Take control").click()
    assert wait_until(lambda: stack.operator.call("status").status.holder_operator == operator, 30.0, 0.2)


def canvas_image(page) -> np.ndarray:
    from PIL import Image

    png = page.locator("canvas").first.screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def settle(page, seconds: float = 2.0) -> np.ndarray:
    time.sleep(seconds)
    return canvas_image(page)


def test_the_page_shows_both_robots_and_the_view_follows_a_robot(stack: Stack, browser) -> None:
    page = open_page(browser, stack.url)
    try:
        before = settle(page, 6.0)
        # Robot A is blue, robot B orange (robot_mjcf.ROBOT_COLORS): both must be on screen.
        blue, orange = robot_pixels(before)
        assert blue > 300 and orange > 300, f"blue {blue} px, orange {orange} px"
        assert before.std() > 10, "the canvas is not blank"
        assert stack.operator.call("take_control", robot="A", operator="Script").ok
        assert stack.operator.call("select_source", source="bus:script").ok
        action = stack.robots.hold_pose_action("A")
        action[0] = -0.3  # back away from the table
        _, drawn0, calls0 = page.evaluate(READ_COUNTERS)
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            stack.operator.teleop("script", "A", action)
            time.sleep(0.02)
        _, drawn1, calls1 = page.evaluate(READ_COUNTERS)
        after = settle(page, 3.0)
        changed = (np.abs(after - before).sum(axis=2) > 60).mean()
        assert changed > 0.002, f"only {changed:.4f} of the canvas changed when robot A moved"
        # The moving scene is drawn in a few batched draw calls per frame, not one per body.
        assert drawn1 > drawn0, "the page drew nothing while robot A moved"
        per_frame = (calls1 - calls0) / (drawn1 - drawn0)
        assert per_frame <= MAX_DRAW_CALLS_PER_FRAME, f"{per_frame:.1f} draw calls per frame"
    finally:
        stack.operator.call("release")
        page.close()


def test_take_control_in_the_browser_holds_it_server_side_and_a_second_page_sees_it(stack: Stack, browser) -> None:
    first = open_page(browser, stack.url)
    second = open_page(browser, stack.url)
    try:
        take_control_in(first, stack, "Grace")
        status = stack.operator.call("status").status
        assert status.held_robot == "A" and status.holder_client.startswith("browser:")
        second.get_by_text("Robot A is held by Grace").wait_for(timeout=30_000)
        refused = stack.operator.call("take_control", robot="A", operator="Script")
        assert not refused.ok and "Grace" in refused.error
        first.close()  # a closed tab releases its robot
        assert wait_until(lambda: stack.operator.call("status").status.holder_client == "", 3.0, 0.05)
    finally:
        if not first.is_closed():
            first.close()
        second.close()


def project(app: ConsoleApp, point: np.ndarray) -> tuple[float, float]:
    """Pixel of a world point in the (only) browser client's camera (OpenCV convention)."""
    clients = app.web.server.get_clients()
    client = clients[max(clients)]  # the newest page: earlier ones may not have gone yet
    camera = client.camera
    w, x, y, z = camera.wxyz
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    p = rot.T @ (np.asarray(point) - np.asarray(camera.position))
    focal = (VIEWPORT["height"] / 2) / np.tan(camera.fov / 2)
    return VIEWPORT["width"] / 2 + focal * p[0] / p[2], VIEWPORT["height"] / 2 + focal * p[1] / p[2]


def left_arm_joints(stack: Stack) -> np.ndarray:
    return np.array(stack.robots.rx.latest_state("A").position)[list(LEFT_ARM)]  # type: ignore[union-attr]


def drag_left_gizmo_up(page, stack: Stack) -> np.ndarray:
    """Grab robot A's left-hand gizmo by its z arrow and pull it upwards on screen, as a person
    does; returns where the hand was. The caller holds robot A in this page."""
    gizmos = stack.app.web.gizmos
    assert gizmos is not None
    assert wait_until(lambda: gizmos.handles["left"].visible, 10.0, 0.1)
    time.sleep(2.0)  # the gizmo is drawn and the camera state has reached the server
    hand = np.array(gizmos.handles["left"].position)
    x0, y0 = project(stack.app, hand + np.array([0.0, 0.0, 0.18]))
    page.mouse.move(x0, y0)
    page.mouse.down()
    for step in range(1, 16):
        page.mouse.move(x0, y0 - 6 * step)
        time.sleep(0.05)
    page.mouse.up()
    return hand


def test_dragging_a_hand_gizmo_moves_the_simulated_arm(stack: Stack, browser) -> None:
    page = open_page(browser, stack.url)
    try:
        take_control_in(page, stack, "Ada")
        start_joints = left_arm_joints(stack)
        hand = drag_left_gizmo_up(page, stack)

        def arm_moved() -> bool:
            return float(np.abs(left_arm_joints(stack) - start_joints).max()) > 0.05

        assert wait_until(arm_moved, 20.0, 0.1), "the simulated left arm did not follow the gizmo"
        gizmos = stack.app.web.gizmos
        assert gizmos is not None
        site = stack.app.web.scene.site_pose(gizmos.chains[("A", "left")].site)[0]  # type: ignore[union-attr]
        assert site[2] > hand[2] + 0.02, "the hand went up, as the gizmo was pulled"
    finally:
        stack.operator.call(
            "release",
        )
        page.close()


def test_resetting_the_estop_in_the_page_restarts_nothing_the_tab_had_asked_for(stack: Stack, browser) -> None:
    page = open_page(browser, stack.url)
    try:
        take_control_in(page, stack, "Edsger")
        start_joints = left_arm_joints(stack)
        drag_left_gizmo_up(page, stack)  # an arm target, still active when the stop comes
        assert wait_until(lambda: float(np.abs(left_arm_joints(stack) - start_joints).max()) > 0.02, 20.0, 0.05)
        page.get_by_role("button", name="Forward").click()  # a base nudge, active for 0.3 s
        page.get_by_role("button", name="E-STOP (both robots)").click()
        assert wait_until(lambda: stack.operator.call("status").status.estop, 10.0, 0.02)
        assert wait_until(lambda: all(stack.robots.rx.latest_state(r).holding for r in "AB"), 2.0, 0.02)  # type: ignore[union-attr]
        page.get_by_role("button", name="Reset e-stop").click()
        assert wait_until(lambda: not stack.operator.call("status").status.estop, 10.0, 0.02)
        reset_s = time.monotonic()
        held_joints = left_arm_joints(stack)
        base = np.array(stack.robots.rx.latest_state("A").position)[:2]  # type: ignore[union-attr]
        time.sleep(1.0)
        after = [state for at, state in list(stack.robots.rx.states["A"]) if at > reset_s]
        assert len(after) > 30 and all(s.holding for s in after), "robot A moved again after the reset"
        assert np.abs(left_arm_joints(stack) - held_joints).max() < 0.01
        assert np.abs(np.array(after[-1].position)[:2] - base).max() < 2e-3
        status = stack.operator.call("status").status
        assert status.held_robot == "", "the tab must take control again to move"
        page.get_by_text("Nobody holds control").wait_for(timeout=30_000)
    finally:
        stack.operator.call("reset_estop")
        page.close()


def robot_pixels(image: np.ndarray) -> tuple[int, int]:
    """(blue robot A pixels, orange robot B pixels) of a canvas image."""
    r, g, b = image[..., 0], image[..., 1], image[..., 2]
    return int(((b > 150) & (b - r > 60)).sum()), int(((r > 180) & (r - b > 80) & (g > 80)).sum())


def test_a_frozen_tab_cannot_keep_its_robot_moving(stack: Stack, browser) -> None:
    # Its own browser process: the tab's endless loop would keep a renderer busy on one of the
    # two cores after page.close(), and starve the later tests' console; closing the browser
    # kills it.
    own = browser.browser_type.launch(executable_path=CHROMIUM, args=FLAGS)
    page = open_page(own, stack.url)
    try:
        take_control_in(page, stack, "Frozen")
        executed = stack.robots.rx.executed["A"]
        since_ns = time.time_ns()
        # One click on "Forward", then the tab's JavaScript hangs for good 100 ms later.
        frozen_ns = time.time_ns() + 100_000_000
        page.evaluate("""() => {
            const forward = [...document.querySelectorAll('button')].find(b => b.textContent.trim() === 'Forward');
            forward.click();
            setTimeout(() => { for (;;) {} }, 100);
        }""")
        assert wait_until(lambda: any(e.header.stamp_ns > since_ns and e.action[0] > 0.1 for e in list(executed)), 20.0)
        moving_ns = first_executed_ns(executed, since_ns, lambda e: e.action[0] > 0)
        stop_ns = first_executed_ns(executed, moving_ns, lambda e: e.action[0] == 0.0)
        print(f"frozen tab: the base moved for {(stop_ns - moving_ns) / 1e6:.0f} ms and stopped on its own")
        assert (stop_ns - moving_ns) / 1e9 < 0.3 + 0.1 + 0.05  # nudge expiry + ramp-down + a tick
        # Its websocket stays open, but it no longer answers the console's heartbeat: released.
        assert stack.operator.call("status").status.holder_operator == "Frozen"
        assert wait_until(lambda: stack.operator.call("status").status.holder_client == "", 6.0, 0.05)
        released_s = (time.time_ns() - frozen_ns) / 1e9
        print(f"frozen tab: control released {released_s:.2f} s after the freeze")
        assert released_s < PERIOD_S + MISSES_TO_RELEASE * (TIMEOUT_S + 0.1) + 0.5
        assert stack.operator.call("take_control", robot="A", operator="Rescuer").ok, "no force needed now"
    finally:
        stack.operator.call("release")
        own.close()


def test_a_correction_mask_and_a_partner_pause_chosen_in_the_page(stack: Stack, browser) -> None:
    events: list[m.Event] = []
    stack.robots.bus.subscribe(t.EVENTS, lambda event, _key: events.append(event), key=t.EVENTS.wildcard())
    node = PolicyNode(SweepWaist(), "A", stack.robots.bus, name="sweep-A")  # A's policy rollout
    node.start()
    page = open_page(browser, stack.url)
    try:
        assert wait_until(lambda: node.proposed > 0, 20.0)
        assert stack.operator.call("run_policy", robot="A", source="sweep-A").ok
        page.get_by_role("button", name="stage3", exact=True).click()
        assert wait_until(lambda: stack.operator.call("status").status.stage == "stage3", 30.0, 0.2)
        take_control_in(page, stack, "Hedy")  # stage 3: the operator intervenes on robot A
        page.get_by_text("Hedy holds A (intervening), correcting all dims").wait_for(timeout=30_000)
        for label in ("Left arm", "Left gripper", "Right arm", "Right gripper"):
            page.get_by_role("checkbox", name=label, exact=True).click()
        assert wait_until(lambda: stack.operator.call("status").status.correction == list(BASE), 30.0, 0.2)
        page.get_by_text("correcting base").wait_for(timeout=30_000)
        page.get_by_role("button", name="Pause", exact=True).click()  # robot B, 1.0 s: the defaults
        assert wait_until(lambda: "B" in stack.operator.call("status").status.paused, 10.0, 0.05)
        page.get_by_text("B paused").wait_for(timeout=30_000)
        assert wait_until(lambda: not stack.operator.call("status").status.paused, 10.0, 0.1)
        # The core ends the pause and the console then publishes its event: a status can come first.
        assert wait_until(lambda: any(e.kind == "pause_ended" for e in events), 5.0, 0.02)
        ended = [e for e in events if e.kind == "pause_ended"]
        assert ended and ended[-1].detail["robot"] == "B" and ended[-1].detail["planned_s"] == "1.000"
        assert round(abs(float(ended[-1].detail["actual_s"]) - 1.0), 3) <= 0.020  # one 20 ms tick, at ms resolution
        selected = [e for e in events if e.kind == "correction_selected"]
        assert selected[-1].detail == {"robot": "A", "dims": "0,1,2"}
    finally:
        stack.operator.call("release")
        stack.operator.call("stop_policy", robot="A")
        node.close()
        page.close()


def test_stage1_of_robot_b_is_chosen_in_the_page(stack: Stack, browser) -> None:
    page = open_page(browser, stack.url)
    try:
        choose(page, "Stage 1 teleoperates", "B")
        assert wait_until(lambda: stack.app.web.stage_panel.stage1_robot.value == "B", 10.0, 0.05)
        page.get_by_role("button", name="stage1", exact=True).click()
        page.get_by_text("Stage 1 (bootstrap B): robot B is teleoperated").wait_for(timeout=30_000)
        refused = stack.operator.call("take_control", robot="A", operator="Script")
        assert not refused.ok and refused.error.startswith("not_teleoperated")
    finally:
        stack.app.web.stage_panel.stage1_robot.value = "A"
        stack.operator.call("set_stage", stage="stage1")
        page.close()


def test_an_episode_started_and_stopped_in_the_page_is_recorded(stack: Stack, browser) -> None:
    page = open_page(browser, stack.url)
    try:
        page.get_by_role("button", name="stage1", exact=True).click()
        assert wait_until(lambda: stack.operator.call("status").status.stage == "stage1", 30.0, 0.2)
        take_control_in(page, stack, "Grace")
        page.get_by_role("button", name="Start episode").click()
        assert wait_until(lambda: stack.operator.call("status").status.episode > 0, 30.0, 0.2)
        index = stack.operator.call("status").status.episode
        page.get_by_text(f"Recording episode {index}").wait_for(timeout=30_000)
        time.sleep(1.0)
        page.get_by_role("button", name="Stop episode").click()
        assert wait_until(lambda: stack.operator.call("status").status.episode == 0, 30.0, 0.2)
        page.get_by_text(f"Episode {index} saved").wait_for(timeout=30_000)
    finally:
        stack.operator.call("release")
        page.close()
    info = read_info(DatasetLayout(stack.app.config.dataset).episode_path(index))
    assert (info.stage, info.teleoperated, info.operator, info.outcome) == ("stage1", "A", "Grace", "success")
    assert info.channels[ch.STATE.key("A")] > 20


def choose(page, label: str, option: str) -> None:
    """Pick `option` in the dropdown labelled `label`, as a person does: open it, click the option."""
    row = page.locator("div.mantine-Flex-root", has=page.get_by_text(label, exact=True)).last
    row.locator("input").first.click()
    page.get_by_role("option", name=option, exact=True).click()


def fill_number(page, label: str, value: str, handle=None) -> None:
    """Type `value` into the number input labelled `label` and press Enter. With the server's
    `handle`, wait until the console has the value: typed while the page re-renders the panel
    for the previous input's echo, a number can be lost (seen for "First seed" right after
    "Rollouts"), and a person would then type it again; so does this, once."""
    row = page.locator("div.mantine-Flex-root", has=page.get_by_text(label, exact=True)).last
    for attempt in range(2):
        box = row.locator("input").first
        box.fill(value)
        box.press("Enter")
        if handle is None or wait_until(lambda: str(handle.value) in (value, f"{value}.0"), 5.0, 0.05):
            return
        print(f"{label}: {value} did not reach the console (attempt {attempt + 1}); typing it again")
    raise AssertionError(f"{label}: the console never received {value}")


def test_eval_rollouts_started_in_the_page_are_recorded_with_checkpoints_and_pauses(stack: Stack, browser) -> None:
    nodes = [PolicyNode(ScriptedPolicy("painting", r), r, stack.robots.bus, name=f"pi-{r}-page") for r in "AB"]
    for node in nodes:
        node.start()
    page = open_page(browser, stack.url)
    try:
        assert wait_until(lambda: all(node.proposed > 0 for node in nodes), 20.0)
        page.get_by_text("Eval rollouts", exact=True).click()  # open its folder
        panel = stack.app.web.eval_panel
        assert wait_until(lambda: {"pi-A-page", "pi-B-page"} <= set(panel.policy_a.options), 10.0), (
            f"the panel offers {panel.policy_a.options}; the console sees the nodes {panel.deployer.nodes()}"
        )
        choose(page, "Policy on A", "pi-A-page")
        choose(page, "Policy on B", "pi-B-page")
        fill_number(page, "Rollouts", "1", panel.rollouts)
        fill_number(page, "First seed", "5", panel.first_seed)
        pauses = page.locator("div.mantine-Flex-root", has=page.get_by_text("Pauses", exact=True)).last
        pauses.locator("input").first.fill("enter_path:B:0.5")
        pauses.locator("input").first.press("Enter")
        assert wait_until(lambda: (panel.policy_b.value, panel.pauses.value) == ("pi-B-page", "enter_path:B:0.5"), 10.0)
        page.get_by_role("button", name="Run eval").click()
        page.get_by_text("1/1 rollouts, 1 succeeded. Done.").wait_for(timeout=90_000)
    finally:
        stack.app.service.evaluation.stop()
        for node in nodes:
            node.close()
        page.close()
    (result,) = stack.app.service.evaluation.progress().done
    assert (result.seed, result.outcome, len(result.reached)) == (5, "success", 5)
    info = read_info(DatasetLayout(stack.app.config.dataset).episode_path(result.episode))
    assert (info.stage, info.outcome, info.meta["seed"]) == ("eval", "success", "5")
    assert set(info.policies) == {"A", "B"}
    events = recorded_events(info.path)
    marked = [e["detail"]["name"] for e in events if e["kind"] == "phase_checkpoint"]
    assert marked == [c.name for c in checkpoints("painting")], "every checkpoint recorded, in order"
    (paused,) = [e for e in events if e["kind"] == "pause_ended"]
    assert paused["detail"]["robot"] == "B" and paused["detail"]["planned_s"] == "0.500"


def test_on_a_console_with_a_token_the_page_deploys_a_policy_with_the_token_typed_in_the_tab(
    stack: Stack, browser, tmp_path: Path
) -> None:
    config = ConsoleConfig(
        name="console-token",
        token="sesame",
        port=free_port(),
        dataset=tmp_path / "dataset",
        bus=BusConfig(connect=[stack.backend.endpoint]),
    )
    app = ConsoleApp(config)
    app.start()
    node = PolicyNode(SweepWaist(), "A", stack.robots.bus, name="sweep-token")
    node.start()
    page = open_page(browser, app.url)
    try:
        assert wait_until(lambda: "sweep-token" in app.web.stage_panel.node.options, 20.0)
        choose(page, "Policy node", "sweep-token")
        page.get_by_role("button", name="Run policy").click()
        page.get_by_text("needs an operator token to deploy a policy").wait_for(timeout=30_000)
        assert "A" not in app.service.core.policies
        row = page.locator("div.mantine-Flex-root", has=page.get_by_text("Operator token", exact=True)).last
        row.locator("input").first.fill("sesame")
        row.locator("input").first.press("Enter")
        assert wait_until(
            lambda: app.web.control_panels and next(iter(app.web.control_panels.values())).token.value, 10.0
        )
        page.get_by_role("button", name="Run policy").click()
        assert wait_until(lambda: "A" in app.service.core.policies, 20.0), "deployed with the tab's token"
    finally:
        page.close()
        app.close()
        node.close()


def test_the_demo_command_starts_everything_and_shows_both_robots(browser, tmp_path) -> None:
    port, bus_port = free_port(), free_port()
    log_path = tmp_path / "demo.log"
    demo = spawn_cli(
        ["demo", "--port", str(port), "--endpoint", f"tcp/127.0.0.1:{bus_port}", "--dataset", str(tmp_path / "data")],
        str(log_path),
    )
    try:
        assert wait_until(lambda: b"console: open http://127.0.0.1:" in log_path.read_bytes(), 60.0, 0.1)
        page = open_page(browser, f"http://127.0.0.1:{port}")
        try:
            page.get_by_text("Task painting").wait_for(timeout=60_000)
            blue, orange = robot_pixels(settle(page, 5.0))
            assert blue > 300 and orange > 300, (blue, orange)
            # Its scripted policy nodes are there to deploy: robot A's, from the Stage panel.
            choose(page, "Policy node", "scripted-A")
            page.get_by_role("button", name="Run policy").click()
            page.get_by_text("Robot A: policy scripted-A").wait_for(timeout=30_000)
            row = page.locator("div.mantine-Flex-root", has=page.get_by_text("Policy node", exact=True)).last
            row.locator("input").first.click()
            page.get_by_role("option", name="scripted-B", exact=True).wait_for(timeout=30_000)
        finally:
            page.close()
    finally:
        stop_process(demo)
        assert demo.returncode is not None
