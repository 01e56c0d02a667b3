"""The fuzz fault: FUZZ_PER_KEY invalid payloads (harness/fuzz_payloads.py) on every key a node
of the Stage-3 rig subscribes to, mid-episode."""

from __future__ import annotations

import time
from pathlib import Path

import msgspec
import zenoh
from mcap.reader import make_reader

from datastore import channels as ch
from server.protocol import messages as m
from server.protocol import topics as t

from .fault_rig import DEVICE, SETTLE_S, FaultResult, FaultRig, policy_name, stop_episode
from .fuzz_payloads import invalid_payloads

FUZZ_PER_KEY = 10_000
WATCHDOG_MS = 200.0  # the robots' (docs/protocol.md section 7)


def _fuzz_targets(rig: FaultRig) -> dict[str, tuple[str, msgspec.Struct]]:
    """Every key a node of the rig subscribes to -> (the nodes that do, a valid message for it)."""
    rx, now = rig.robots.rx, time.time_ns()
    targets: dict[str, tuple[str, msgspec.Struct]] = {}
    for robot in ("A", "B"):
        hold = rig.robots.hold_pose_action(robot).tolist()
        header = m.Header(stamp_ns=now, seq=0, robot=robot)
        targets[t.COMMAND.key(robot=robot)] = ("simulator", m.RobotCommand(header=header, action=hold))
        targets[t.STATE.key(robot=robot)] = (f"console, policy node {robot}", rx.latest_state(robot))  # type: ignore[assignment]
        targets[t.EXECUTED.key(robot=robot)] = ("console", rx.executed[robot][-1])
        targets[t.TORQUES.key(robot=robot)] = ("console", rx.torques[robot][-1])
        proposal = m.PolicyProposal(header=header, action=hold)
        targets[t.PROPOSAL.key(policy=policy_name(robot))] = ("console", proposal)
    targets[t.ENV_STATE.key()] = ("console, both policy nodes", rx.env[-1])
    teleop = m.TeleopCommand(header=m.Header(stamp_ns=now, seq=0, robot="A"), action=rig.device.action.tolist())
    targets[t.TELEOP.key(device=DEVICE)] = ("console", teleop)
    return targets


def fuzz(rig: FaultRig) -> FaultResult:
    """FUZZ_PER_KEY invalid payloads on every key a node of the rig subscribes to, mid-episode:
    every one refused and counted, no robot executing anything the console did not send, the
    console's 50 Hz loop and the policies' proposals going on."""
    time.sleep(SETTLE_S)
    targets = _fuzz_targets(rig)
    payloads = {
        key: invalid_payloads(message, FUZZ_PER_KEY, seed=i) for i, (key, (_, message)) in enumerate(targets.items())
    }
    sim_before = rig.robots.status().rejected
    console_before = rig.operator.call("status").status.rejected
    started_ns, started = time.time_ns(), time.monotonic()
    for key, batch in payloads.items():
        publisher = rig.robots.bus.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
        for payload in batch:
            publisher.put(payload)
        publisher.undeclare()
    sent_s = time.monotonic() - started
    time.sleep(SETTLE_S)
    ended_ns = time.time_ns()
    sim_after = rig.robots.status().rejected
    console_after = rig.operator.call("status").status.rejected
    alive = [rig.robots.bus.alive(t.Role.POLICY, policy_name(r)) for r in ("A", "B")]
    stop_episode(rig)

    def refused(before: dict[str, dict[str, int]], after: dict[str, dict[str, int]], key: str) -> int:
        return sum(after.get(key, {}).values()) - sum(before.get(key, {}).values())

    counted = {
        key: refused(sim_before, sim_after, key)
        if nodes == "simulator"
        else refused(console_before, console_after, key)
        for key, (nodes, _) in targets.items()
    }
    (episode,) = sorted(Path(rig.console.dataset, "episodes").glob("*.mcap"))
    sent_seqs, executed_seqs, gaps_ms = _commands_and_gaps(episode, started_ns, ended_ns)
    foreign = {robot: executed_seqs[robot] - sent_seqs[robot] - {-1} for robot in ("A", "B")}
    if any(foreign.values()):
        print(f"fuzz: executed seqs the console never sent: {foreign}", flush=True)
    short = {key: n for key, n in counted.items() if n < FUZZ_PER_KEY}
    gap = max(gaps_ms)
    return FaultResult(
        f"{FUZZ_PER_KEY:,} invalid payloads on each of {len(targets)} keys",
        f"sent in {sent_s:.1f} s; refused and counted: {'all' if not short else f'short on {short}'}; "
        f"policy nodes alive: {all(alive)}; longest gap between the console's commands {gap:.0f} ms",
        gap,
        WATCHDOG_MS,  # longer, and the robots would hold for want of commands
        "nothing",
        moved_on_bad_input=any(foreign.values()),
        records_why=not short and all(alive),
    )


def _commands_and_gaps(episode: Path, start_ns: int, end_ns: int) -> tuple[dict, dict, list[float]]:
    """Per robot: the seqs of every command the console sent in the episode, and of those the
    robot executed in the window; and the gaps between robot A's consecutive commands in it [ms]."""
    sent: dict[str, set[int]] = {"A": set(), "B": set()}
    executed: dict[str, set[int]] = {"A": set(), "B": set()}
    stamps: list[int] = []
    topics = {ch.COMMAND.key(r): ("sent", r) for r in "AB"} | {ch.EXECUTED.key(r): ("executed", r) for r in "AB"}
    with open(episode, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(topics=list(topics)):
            kind, robot = topics[channel.topic]
            decoded = msgspec.json.decode(message.data)
            inside = start_ns <= message.log_time <= end_ns
            if kind == "sent":
                sent[robot].add(decoded["header"]["seq"])
                if robot == "A" and inside:
                    stamps.append(message.log_time)
            elif inside:
                executed[robot].add(decoded["command_seq"])
    gaps = [(b - a) / 1e6 for a, b in zip(sorted(stamps), sorted(stamps)[1:], strict=False)]
    return sent, executed, gaps or [float("inf")]
