"""Camera failure handling, the status line, and the CLI front door."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from harness.processes import RobotClient, sim_process, wait_until
from server.protocol import messages as m
from server.protocol import topics as t
from server.sim.status_line import format_status

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime


def test_without_a_gl_context_cameras_go_off_and_control_goes_on(tmp_path) -> None:
    # glfw needs an X display, which this machine does not have: rendering cannot start.
    with sim_process(gl="glfw", tmp_path=str(tmp_path)) as backend:
        client = RobotClient(backend)
        try:
            client.wait_ready()
            assert wait_until(lambda: client.status().camera_error != "", 10.0, 0.1)
            t0 = time.monotonic()
            time.sleep(0.5)
            with client.rx.lock:
                recent = [s for when, s in client.rx.states["A"] if when >= t0]
            assert len(recent) >= 20, "the control loop keeps its rate without cameras"
            assert "cameras disabled" in backend.log()
        finally:
            client.close()


def test_status_line_shows_rates_holds_rejections_and_cameras() -> None:
    health = m.RobotHealth(
        holding=True,
        hold_reason="watchdog",
        watchdog_holds=2,
        commands_accepted=10,
        last_command_age_ms=250.0,
        step_limited=3,
    )
    status = m.BackendStatus(
        header=m.Header(stamp_ns=0, seq=0, robot="env"),
        backend="sim",
        pacing="realtime",
        tick=50,
        sim_time_ns=1_000_000_000,
        real_time_factor=0.98,
        robots={"A": health},
        rejected={"sai/v1/robot/A/command": {"non_finite": 3, "stale": 1}},
        frames_published=7,
        frames_dropped=1,
    )
    line = format_status(status)
    for part in ("rtf 0.98", "A: hold(watchdog) cmds 10 holds 2 slowed 3", "rejected 4", "frames 7 dropped 1"):
        assert part in line, line


def test_cli_lists_its_subcommands() -> None:
    result = subprocess.run([sys.executable, "-m", "server.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0
    for command in ("sim", "router", "export-scene"):
        assert command in result.stdout


def test_importing_the_cli_loads_neither_mujoco_nor_zenoh() -> None:
    """MuJoCo reads MUJOCO_GL when first imported, and `sai-console` sets it before a subcommand
    runs: importing the CLI must not import MuJoCo first (nor Zenoh, which --help never needs)."""
    heavy = "('mujoco', 'zenoh', 'torch', 'viser')"
    probe = f"import sys, server.cli; print(sorted(m for m in {heavy} if m in sys.modules))"
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]"


def test_sim_started_as_a_user_starts_it_publishes_camera_frames(tmp_path) -> None:
    with sim_process(gl="", tmp_path=str(tmp_path)) as backend:  # no MUJOCO_GL in its environment
        client = RobotClient(backend)
        try:
            client.wait_ready()
            assert wait_until(lambda: len(client.rx.frames) > 0, 20.0, 0.1), backend.log()[-2000:]
            assert client.status().camera_error == ""
            assert "DISPLAY" not in backend.log()
        finally:
            client.close()


def test_cameras_are_warm_before_start_returns_so_the_control_loop_never_waits_on_them() -> None:
    """The first render (GL and MuJoCo render contexts, shaders) took 113 ms of the backend's
    loop once its robots were live; start() now pays it before the backend joins the bus."""
    from server.sim.cameras import CameraStream, CameraWorker
    from server.sim.scenes import build_scene
    from server.sim.world import SimWorld

    build = build_scene("painting")
    world = SimWorld(build.xml, build.spec)
    streams = tuple(
        CameraStream(owner, name, cam, w, h, 5)
        for owner, name, cam, w, h in [("env", "top", build.spec.shared_cameras["top"], 320, 240)]
        + [("A", name, cam, 160, 120) for name, cam in build.spec.robots["A"].cameras.items()]
    )
    frames = []
    worker = CameraWorker(world.model, frames.append)
    started = time.perf_counter()
    worker.start(streams)
    print(f"camera warm-up: {(time.perf_counter() - started) * 1e3:.0f} ms before start() returned")
    try:
        assert worker.error is None and worker.warmed == len(streams) == 3
        assert frames == [], "the warm-up publishes nothing"
    finally:
        worker.stop()


def test_bus_option_help_is_each_options_own_and_cites_nothing_outside_the_project() -> None:
    result = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--help"], capture_output=True, text=True, timeout=60
    )
    assert result.returncode == 0
    text = " ".join(result.stdout.replace("│", " ").split())
    assert "--bus.lease-ms INT Lease of this node's links in ms" in text and "(default: 600)" in text
    assert "--bus.no-shared-memory Zenoh shared memory between processes" in text


def test_no_source_or_doc_cites_a_file_the_project_does_not_have() -> None:
    """Comments and help texts once cited a FACTS.md that lives outside the repository."""
    import pathlib

    root = pathlib.Path(__file__).parents[1]
    outside = "FACTS" + ".md"
    dirs = ("server", "web_panels", "policies", "datastore", "benchmarks", "docs")
    files = [p for d in dirs for p in (root / d).rglob("*") if p.suffix in (".py", ".md")]
    citing = [str(p.relative_to(root)) for p in [*files, root / "README.md"] if outside in p.read_text()]
    assert citing == []


def test_sim_with_the_partner_standing_in_for_a_drives_robot_b_alone(tmp_path) -> None:
    with sim_process("--cameras.no-enabled", "--partner", "human", "--human-for", "A", tmp_path=str(tmp_path)) as sim:
        client = RobotClient(sim, robots=("B",))
        try:
            client.wait_ready()
            assert not client.bus.alive(t.Role.ROBOT, "A"), "robot A's place is the partner's"
            assert [r.robot for r in client.description().robots] == ["B"]
        finally:
            client.close()
