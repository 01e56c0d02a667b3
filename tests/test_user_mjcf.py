"""Pointing the simulator at a user's own MJCF with a mapping of its actuators to the 17 dims."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from harness.processes import LockstepDriver, RobotClient, sim_process
from server.sim.config import ExportSceneConfig
from server.sim.export import export_scene

# On wall-clock time (real-time processes, timing bounds): run alone, never beside the suite's CPU-heavy tests.
pytestmark = pytest.mark.realtime


def test_the_simulator_runs_a_user_mjcf_through_its_mapping(tmp_path) -> None:
    xml_path, mapping_path = export_scene(ExportSceneConfig(out=tmp_path / "scene", task="painting"))
    # The user's model: ours with a marker only it has, so we can tell which MJCF is served.
    xml = xml_path.read_text().replace(
        "<worldbody>", '<worldbody>\n    <geom name="user_marker" type="sphere" size="0.01" pos="3 3 0.01"/>', 1
    )
    xml_path.write_text(xml)
    args = ("--lockstep", "--cameras.no-enabled", "--mjcf", str(xml_path), "--mapping", str(mapping_path))
    with sim_process(*args, tmp_path=str(tmp_path)) as backend:
        client = RobotClient(backend)
        try:
            driver = LockstepDriver(client)
            assert 'name="user_marker"' in client.description().mjcf
            start = driver.state("B")
            action = client.hold_pose_action("B")
            action[0] = 0.25  # B faces -x: forward in its frame is -x in the world
            for _ in range(50):
                driver.step({"B": action})
            moved = driver.state("B")[:2] - start[:2]
            assert moved[0] < -0.2 and abs(moved[1]) < 0.01, moved
            assert np.isfinite(driver.state("A")).all()
        finally:
            client.close()


def test_a_mapping_that_names_missing_actuators_is_refused_clearly(tmp_path) -> None:
    xml_path, mapping_path = export_scene(ExportSceneConfig(out=tmp_path / "scene"))
    mapping = json.loads(mapping_path.read_text())
    mapping["robots"]["A"]["actuators"][4] = "A_left_shouldr"
    mapping_path.write_text(json.dumps(mapping))
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "server.cli",
            "sim",
            "--mjcf",
            str(xml_path),
            "--mapping",
            str(mapping_path),
            "--duration-s",
            "1",
            "--bus.listen",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0
    assert "actuator 'A_left_shouldr'" in result.stderr
    assert "Traceback" not in result.stderr


def test_mjcf_without_mapping_is_refused(tmp_path) -> None:
    xml_path, _ = export_scene(ExportSceneConfig(out=tmp_path / "scene"))
    result = subprocess.run(
        [sys.executable, "-m", "server.cli", "sim", "--mjcf", str(xml_path), "--duration-s", "1", "--bus.listen"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode != 0 and "--mjcf needs --mapping" in result.stderr
