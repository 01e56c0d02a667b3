"""`sai-console`: one command, one subcommand per job (an explicit registry, no import magic)."""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from typing import Annotated, Any, Union

import tyro

from datastore.catalog import DatasetError
from datastore.cli import DataConfig, run_data
from datastore.export_config import ExportConfig
from datastore.mcap_file import RecordingError
from policies.node_config import PolicyNodeConfig
from policies.train_config import TrainConfig
from server.console.config import ConsoleConfig, DemoConfig
from server.eval.config import EvalConfig, MetricsConfig
from server.experiment.config import ExperimentConfig, HostConfig
from server.review.config import ReviewConfig
from server.router import RouterConfig, run_router
from server.sim.config import ExportSceneConfig, SimConfig
from server.stop_signal import stop_on_sigterm
from server.teleop.device_config import TeleopDeviceConfig


def _run_until_stopped(run: Callable[[], None], stop: Callable[[], None], close: Callable[[], None]) -> None:
    """Run a long-lived app: SIGTERM asks it to stop (it cleans up as `run` returns), Ctrl-C closes it."""
    stop_on_sigterm(stop)
    try:
        run()
    except KeyboardInterrupt:
        close()


def run_sim(config: SimConfig) -> None:
    from server.sim.backend import SimBackend

    backend = SimBackend(config)
    endpoints = ", ".join(config.bus.listen + config.bus.connect) or "(zenoh config file)"
    print(
        f"sim: task {backend.world.spec.task}, robots {', '.join(backend.robots)}, {backend.pacing}, bus {endpoints}",
        flush=True,
    )
    _run_until_stopped(backend.run, stop=backend.stop, close=backend.close)


def run_serve(config: ConsoleConfig) -> None:
    from web_panels.app import ConsoleApp

    app = ConsoleApp(config)
    _run_until_stopped(app.run, stop=app.stop, close=app.close)


def run_demo(config: DemoConfig) -> None:
    """The simulator and (unless --no-policies) a scripted policy node per robot in child
    processes, the console here; Ctrl-C stops them all."""
    import subprocess

    sim = config.sim_config()
    common = ["--duration-s", str(sim.duration_s)]
    commands = [["sim", "--task", sim.task, "--bus.listen", *sim.bus.listen, *common]]
    for name in config.policy_names():
        robot = name.removeprefix("scripted-")
        policy = ["policy", "--robot", robot, "--scripted", sim.task, "--name", name]
        commands.append([*policy, "--bus.connect", config.endpoint, *common])
    children = [subprocess.Popen([sys.executable, "-m", "server.cli", *command]) for command in commands]
    try:
        run_serve(config.console_config())
    finally:
        for child in children:
            child.terminate()
        for child in children:
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()


def run_train(config: TrainConfig) -> None:
    from policies.training import train

    result = train(config)
    if not result.wrote:
        return  # another torchrun worker: the main one reports
    last = result.history[-1]
    held = "none held out" if not result.heldout_episodes else f"held-out {last['heldout_loss']:.4f}"
    print(f"train: {result.samples} samples, final loss {last['loss']:.4f}, {held}", flush=True)
    if config.patience:
        best = next(h for h in result.history if h["step"] == result.best_step)
        print(
            f"train: ran {result.steps_run} of {config.steps} steps; kept step {result.best_step}"
            f" (held-out {best['heldout_loss']:.4f}, the best)",
            flush=True,
        )
    print(f"train: wrote {result.path}")


def run_policy(config: PolicyNodeConfig) -> None:
    from policies.node import run_policy_node

    run_policy_node(config)


def run_eval_rollouts(config: EvalConfig) -> None:
    from server.eval.runner import run_eval

    run_eval(config)


def run_metrics_table(config: MetricsConfig) -> None:
    from server.eval.metrics_cli import run_metrics

    run_metrics(config)


def run_curriculum(config: ExperimentConfig) -> None:
    from server.experiment.run import run_experiment

    run_experiment(config)


def run_experiment_host(config: HostConfig) -> None:
    from server.experiment.host import StackHost

    host = StackHost(config)
    where = ", ".join(config.bus.connect) or "(zenoh config file)"
    print(f"host: {config.name} runs experiment stacks, via {where}, files in {config.workdir}", flush=True)
    _run_until_stopped(host.run, stop=host.stop, close=host.close)


def run_export_dataset(config: ExportConfig) -> None:
    from datastore.lerobot_export import run_export

    run_export(config)


def run_review(config: ReviewConfig) -> None:
    from server.review.app import ReviewApp

    app = ReviewApp(config)
    _run_until_stopped(app.run, stop=app.close, close=app.close)


def run_teleop(config: TeleopDeviceConfig) -> None:
    from server.protocol.bus import Bus
    from server.teleop.device_node import HandDeviceNode, LeaderArmNode, fetch_hand_ik
    from server.teleop.gamepad import GamepadState, device_events, load_recording, mapping_with_ranges
    from server.teleop.hand_jog import DeviceCommander
    from server.teleop.leader_arm import LeaderArmCalibration, load_readings, stdin_readings
    from server.teleop.spacemouse import SpaceMouseMapping, SpaceMouseState

    if config.device == "leader":
        if config.calibration is None or config.replay is None:
            raise ValueError("leader arms need --calibration FILE and --replay FILE (or - for a live reader on stdin)")
        calibration = LeaderArmCalibration.load(config.calibration)
        live = str(config.replay) == "-"
        frames = stdin_readings() if live else load_readings(config.replay)
        bus = Bus(config.bus)
        leader = LeaderArmNode(bus, config.robot, config.device_name, calibration)
        print(f"teleop: leader arms on the bus as bus:{config.device_name}, for robot {config.robot}", flush=True)
        try:
            _run_until_stopped(lambda: leader.run(frames, paced=not live), stop=leader.stop, close=leader.stop)
        finally:
            bus.close()
        return

    if config.replay is not None:
        ranges, events = load_recording(config.replay)
    elif config.path:
        try:
            ranges, events = device_events(config.path)
        except OSError as error:
            raise ValueError(f"cannot open {config.path}: {error.strerror or error}") from None
    else:
        raise ValueError(
            f"give --path /dev/input/eventN (the {config.device}) or --replay FILE (a recorded event stream)"
        )
    bus = Bus(config.bus)
    try:
        ik = fetch_hand_ik(bus, config.backend, config.robot, config.description_timeout_s)
        if ik is None and config.device == "spacemouse":
            raise ValueError(f"a space mouse only jogs the hands: no scene description from backend {config.backend!r}")
        device = (
            SpaceMouseState(SpaceMouseMapping(ranges=ranges))
            if config.device == "spacemouse"
            else GamepadState(mapping_with_ranges(ranges))
        )
        node = HandDeviceNode(bus, config.robot, config.device_name, device, DeviceCommander(ik), config.control_hz)
        print(f"teleop: {config.device} on the bus as bus:{config.device_name}, for robot {config.robot}", flush=True)
        print(f"teleop: {HOLD_TO_DRIVE[config.device]}; select the source in the console's Teleop panel", flush=True)
        _run_until_stopped(lambda: node.run(events, paced=config.replay is not None), stop=node.stop, close=node.stop)
    finally:
        bus.close()


HOLD_TO_DRIVE = {
    "gamepad": "hold the left bumper to drive, with the right bumper too to move the hands",
    "spacemouse": "hold a button (left, right or both) to move that hand with the puck",
}


def run_export_scene(config: ExportSceneConfig) -> None:
    from server.sim.export import export_scene

    export_scene(config)


COMMANDS: dict[str, tuple[type, Callable[[Any], object], str]] = {
    "demo": (DemoConfig, run_demo, "the simulator and the console together; prints the URL to open"),
    "serve": (ConsoleConfig, run_serve, "the console: web UI, control lock, teleop routing, operator API"),
    "sim": (SimConfig, run_sim, "run the MuJoCo two-robot simulator backend on the bus"),
    "router": (RouterConfig, run_router, "run a Zenoh router session for multi-machine setups"),
    "export-scene": (ExportSceneConfig, run_export_scene, "write a built-in scene as MJCF + 17-dim mapping JSON"),
    "data": (DataConfig, run_data, "list, inspect, check and recover recorded episodes"),
    "export": (ExportConfig, run_export_dataset, "write episodes as a LeRobot v3.0 dataset (parquet + mp4)"),
    "train": (TrainConfig, run_train, "behaviour cloning for one robot from chosen stages of a dataset"),
    "policy": (PolicyNodeConfig, run_policy, "run a trained policy for one robot on the bus (the console deploys it)"),
    "eval": (EvalConfig, run_eval_rollouts, "N evaluation rollouts of both deployed policies, with phase checkpoints"),
    "review": (ReviewConfig, run_review, "browse, replay and label recorded episodes in the browser"),
    "metrics": (MetricsConfig, run_metrics_table, "Success, Phase Sync and Yield/Wait per task x method (CSV too)"),
    "experiment": (
        ExperimentConfig,
        run_curriculum,
        "the SAI curriculum end to end: stages 1-3, training, the three pipelines evaluated, a report",
    ),
    "host": (HostConfig, run_experiment_host, "run experiment stacks on this machine for an experiment on another"),
    "teleop": (
        TeleopDeviceConfig,
        run_teleop,
        "a gamepad, space mouse (Linux input events, or a recording of them) or leader arms as a bus teleop device",
    ),
}


def main(argv: list[str] | None = None) -> None:
    # Offscreen rendering: mujoco picks its GL backend when first imported, so choose it before
    # any subcommand imports mujoco (this module imports only config classes).
    os.environ.setdefault("MUJOCO_GL", "egl")
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    choices = tuple(
        Annotated[cls, tyro.conf.subcommand(name, description=doc)] for name, (cls, _, doc) in COMMANDS.items()
    )
    config = tyro.cli(Union[choices], args=argv)  # type: ignore[valid-type]  # noqa: UP007
    for cls, run, _ in COMMANDS.values():
        if isinstance(config, cls):
            try:
                run(config)
            except (ValueError, FileNotFoundError, RecordingError, DatasetError) as error:  # one clear line
                raise SystemExit(f"sai-console: error: {error}") from None
            return


if __name__ == "__main__":
    main()
