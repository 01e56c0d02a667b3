"""Experiment stacks on another machine: `sai-console host` through a Zenoh router, each stack in
a Zenoh namespace of its own (here both machines are this one, on loopback)."""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from datastore.catalog import list_episodes
from harness.processes import wait_until
from server.experiment.config import ExperimentConfig
from server.experiment.processes import ProcessRig, free_port
from server.experiment.run import Experiment
from server.experiment.stacks import HostError, HostLink, stack_namespace
from server.protocol import messages as m
from server.protocol import topics as t
from server.protocol.bus import Bus
from server.protocol.bus_config import BusConfig


@contextmanager
def router_and_host(
    tmp_path: Path, name: str = "lab-2", owner_wait_s: float = 10.0
) -> Iterator[tuple[BusConfig, ProcessRig]]:
    """A router and a host on it; yields the bus config a node on the router uses."""
    rig = ProcessRig(tmp_path / "rig-logs")
    try:
        _, port = rig.spawn_on_port("router", lambda p: ["router", "--bus.listen", f"tcp/127.0.0.1:{p}"], "listening")
        bus = BusConfig(connect=[f"tcp/127.0.0.1:{port}"], mode="client")
        host_argv = ["host", "--name", name, "--workdir", str(tmp_path / name), "--owner-wait-s", str(owner_wait_s)]
        host_argv += bus.cli_options()
        rig.spawn("host", host_argv, "host: ")
        yield bus, rig
    finally:
        rig.close()


# An experiment on the router that asks the host for a stack, then waits to be killed.
KILLED_EXPERIMENT = """
import time
from server.experiment.stacks import HostLink
from server.protocol import messages as m, topics as t
from server.protocol.bus_config import BusConfig
link = HostLink(BusConfig(connect=["{connect}"], mode="client"), owner="exp-killed")
link.wait_hosts(["lab-2"])
header = m.Header(stamp_ns=1, seq=0, robot=m.ENV_ID)
start = m.HostStartSim(header=header, stack="exp-killed/s1", owner="exp-killed", task="painting")
link.ask(t.HOST_START_SIM, start, "lab-2", 80.0)
print("started", flush=True)
time.sleep(600)
"""


def spawn_cli_python(code: str, log_path: Path) -> subprocess.Popen[bytes]:
    with open(log_path, "wb") as log:
        return subprocess.Popen([sys.executable, "-c", code], stdout=log, stderr=subprocess.STDOUT)


def _header() -> m.Header:
    return m.Header(stamp_ns=1, seq=0, robot=m.ENV_ID)


def test_a_host_runs_stacks_apart_refuses_bad_requests_and_stops_a_vanished_experiments_stack(tmp_path) -> None:
    with router_and_host(tmp_path, owner_wait_s=3.0) as (bus, _):
        link = HostLink(bus, owner="exp-test")
        other = Bus(BusConfig(connect=bus.connect, mode="client"))  # a second experiment's session
        try:
            link.wait_hosts(["lab-2"])
            with pytest.raises(HostError, match="no `sai-console host` named lab-9"):
                link.wait_hosts(["lab-2", "lab-9"], timeout_s=1.0)

            # Refusals, each with its reason.
            data = b"not really a checkpoint"
            wrong = m.CheckpointUpload(header=_header(), sha256="0" * 64, filename="pi_A1.pt", data=data)
            with pytest.raises(HostError, match="the data's sha256 is"):
                link.ask(t.HOST_UPLOAD, wrong, "lab-2", 10.0)
            unknown = m.HostStartPolicy(
                header=_header(),
                stack="exp-test/s1",
                owner="exp-test",
                robot="A",
                name="pi-A1",
                checkpoint_sha256=hashlib.sha256(data).hexdigest(),
                checkpoint_name="pi_A1.pt",
            )
            with pytest.raises(HostError, match="unknown_checkpoint"):
                link.ask(t.HOST_START_POLICY, unknown, "lab-2", 10.0)
            bad_task = m.HostStartSim(header=_header(), stack="exp-test/s0", owner="exp-test", task="no-such-task")
            with pytest.raises(HostError, match="start_failed"):
                link.ask(t.HOST_START_SIM, bad_task, "lab-2", 80.0)
            for invalid in (
                {"stack": "a//b"},
                {"stack": "a/*"},
                {"owner": ""},
                {"human_for": "C"},
                {"task": "../x"},
            ):
                fields = {"stack": "exp-test/s1", "owner": "exp-test", "task": "painting", **invalid}
                with pytest.raises(ValueError, match="invalid"):
                    m.HostStartSim(header=_header(), **fields)  # type: ignore[arg-type]
            with pytest.raises(ValueError, match="exactly one of"):
                m.HostStartPolicy(header=_header(), stack="e/s", owner="e", robot="A", name="p")

            # Two stacks of this experiment, each in its namespace, and one of another experiment.
            for stack in ("exp-test/s1", "exp-test/s2"):
                start = m.HostStartSim(header=_header(), stack=stack, owner="exp-test", task="painting", lockstep=True)
                link.ask(t.HOST_START_SIM, start, "lab-2", 80.0)
            other.declare_alive(t.Role.EXPERIMENT, "exp-other")
            theirs = m.HostStartSim(header=_header(), stack="exp-other/s1", owner="exp-other", task="painting")
            other.request(t.HOST_START_SIM, theirs, m.Reply, timeout_s=80.0, host="lab-2")
            taken = m.HostStartSim(header=_header(), stack="exp-other/s1", owner="exp-test", task="painting")
            with pytest.raises(HostError, match="belongs to experiment exp-other"):
                link.ask(t.HOST_START_SIM, taken, "lab-2", 10.0)

            views = {
                ns: Bus(BusConfig(connect=bus.connect, mode="client", namespace=ns)) for ns in ("exp-test/s1", "x")
            }
            try:
                assert views["exp-test/s1"].alive(t.Role.BACKEND, "sim")
                assert not views["x"].alive(t.Role.BACKEND, "sim"), "a namespace hears only its own nodes"
                assert views["exp-test/s1"].alive(t.Role.ROBOT, "A")

                # An experiment killed (SIGKILL) after its host started a stack for it: the host
                # stops that stack once the experiment's lease runs out, and no other.
                killed = spawn_cli_python(KILLED_EXPERIMENT.format(connect=bus.connect[0]), tmp_path / "killed.log")
                try:
                    assert wait_until(lambda: b"started" in (tmp_path / "killed.log").read_bytes(), 80.0, 0.1)
                    one_more = m.HostStartSim(header=_header(), stack="exp-test/s3", owner="exp-test", task="painting")
                    with pytest.raises(HostError, match=r"busy: this host runs 4 stacks"):
                        link.ask(t.HOST_START_SIM, one_more, "lab-2", 10.0)  # the failed start took no place
                    watch = Bus(BusConfig(connect=bus.connect, mode="client", namespace="exp-killed/s1"))
                    try:
                        assert watch.alive(t.Role.BACKEND, "sim")
                        killed.kill()
                        assert wait_until(lambda: not watch.alive(t.Role.BACKEND, "sim", timeout_s=0.5), 15.0, 0.1)
                    finally:
                        watch.close()
                finally:
                    killed.kill()
                    killed.wait()

                # A start from an experiment whose token never shows up (it died while its
                # request was on the way): the stack runs, and is stopped after --owner-wait-s.
                # Its simulator's token is watched from before the start, so that a loaded
                # machine's slow check cannot miss the few seconds it is up.
                ghost = m.HostStartSim(header=_header(), stack="exp-ghost/s1", owner="exp-ghost", task="painting")
                watch = Bus(BusConfig(connect=bus.connect, mode="client", namespace="exp-ghost/s1"))
                try:
                    sim_alive: list[bool] = []
                    watch.watch_alive(t.liveliness_key(t.Role.BACKEND, "sim"), lambda _, up: sim_alive.append(up))
                    assert other.request(t.HOST_START_SIM, ghost, m.Reply, timeout_s=80.0, host="lab-2").ok
                    assert wait_until(lambda: sim_alive[:2] == [True, False], 30.0, 0.1), sim_alive
                finally:
                    watch.close()
                assert views["exp-test/s1"].alive(t.Role.BACKEND, "sim"), "the living experiment's stack stays"
            finally:
                for view in views.values():
                    view.close()
        finally:
            other.close()
            link.close()


def test_collection_and_an_eval_shared_with_a_host_record_what_this_machine_records(tmp_path) -> None:
    """Stage 1 of A and the eval of pi_A1 alone, over a stack here and one on a host: the host
    gets the checkpoint over the bus, and each seed's episode is the one this machine records."""
    from rich.console import Console

    from datastore.episode_arrays import load_episode

    def run(out: Path, hosts: list[str], bus: BusConfig | None = None, only: tuple[str, ...] = ()) -> None:
        config = ExperimentConfig(
            out=out, preset="tiny", lockstep=True, rollouts=2, only=list(only), hosts=hosts, bus=bus or BusConfig()
        )
        experiment = Experiment(config, out=Console(stderr=True, quiet=True))
        experiment.report = dict  # type: ignore[method-assign]  # the recordings are compared below
        experiment.run()

    def by_seed(dataset: Path, stage: str) -> dict[int, Path]:
        infos, problems = list_episodes(dataset)
        assert not problems
        return {int(i.meta["seed"]): i.path for i in infos if i.stage == stage}

    shared = tmp_path / "shared"
    with router_and_host(tmp_path) as (bus, _):
        run(shared, ["lab-2"], bus, ("eval solo-A",))
    logs = {path.name for path in (tmp_path / "lab-2" / "logs").iterdir()}
    assert any(name.endswith("-policy-pi-A1.log") for name in logs), logs
    assert any(name.endswith("-sim.log") for name in logs), logs
    sent = list((tmp_path / "lab-2" / "checkpoints").glob("*/pi_A1.pt"))
    checkpoint = shared / "checkpoints" / "pi_A1.pt"
    assert [path.read_bytes() for path in sent] == [checkpoint.read_bytes()]
    assert sent[0].parent.name == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    evals = by_seed(shared / "dataset", "eval")
    assert sorted(evals) == [1000, 1001]
    recorded = {int(i.meta["seed"]): i.policies for i in list_episodes(shared / "dataset")[0] if i.stage == "eval"}
    for seed, policies in recorded.items():  # the hosted rollout names the same checkpoint by its hash
        assert policies["A"]["sha256"] == sent[0].parent.name, seed
    assert str(tmp_path / "lab-2") in recorded[1001]["A"]["checkpoint"], "seed 1001 ran on the host"

    # The same steps on this machine alone: Stage 1 in a folder of its own, the eval again on the
    # shared run's checkpoint (its eval episodes moved aside), seed for seed the same actions.
    alone = tmp_path / "alone"
    run(alone, [], only=("stage1-A",))
    aside = tmp_path / "aside"
    aside.mkdir()
    for path in evals.values():
        path.rename(aside / path.name)
    state = json.loads((shared / "experiment.json").read_text())
    del state["steps"]["eval solo-A"]
    (shared / "experiment.json").write_text(json.dumps(state))
    run(shared, [], only=("eval solo-A",))
    pairs = [(by_seed(shared / "dataset", "stage1"), by_seed(alone / "dataset", "stage1"))]
    pairs.append(({seed: aside / path.name for seed, path in evals.items()}, by_seed(shared / "dataset", "eval")))
    for hosted, here in pairs:
        assert sorted(hosted) == sorted(here)
        for seed in hosted:
            mine, theirs = load_episode(hosted[seed]), load_episode(here[seed])
            assert len(mine.robots["A"].action) > 100
            np.testing.assert_array_equal(mine.robots["A"].action, theirs.robots["A"].action)
    assert stack_namespace("exp-x-1", "eval solo-A 2") == "exp-x-1/eval-solo-A-2"


def test_an_experiment_whose_router_is_not_there_says_so(tmp_path) -> None:
    port = free_port()
    config = ExperimentConfig(
        out=tmp_path / "run",
        preset="tiny",
        lockstep=True,
        only=["stage1-A"],
        hosts=["lab-7"],
        bus=BusConfig(connect=[f"tcp/127.0.0.1:{port}"], mode="client"),
    )
    with pytest.raises(HostError, match=rf"cannot join the hosts' router via tcp/127.0.0.1:{port}"):
        Experiment(config).run()
    assert not (tmp_path / "run" / "dataset").exists(), "nothing ran"
