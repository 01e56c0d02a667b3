"""Small synthetic recordings with values that can be worked out by hand, made through the real
recorder: for the training reader's tests, the policies' and the export's, and the benchmarks."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from datastore import channels as ch
from datastore.recorder import EpisodeMeta, Recorder
from server.protocol import messages as m
from server.protocol.layout import BASE

T0 = 1_800_000_000_000_000_000
TICK_NS = 20_000_000


def record_robot(
    recorder: Recorder,
    robot: str,
    ticks: int,
    commands: Mapping[int, list[bool] | None],
    overrides: frozenset[int] = frozenset(),
    action_step: float = 0.01,
) -> None:
    """Tick i: position i, velocity 10 + i, torques 20 + i, action `action_step` i; ticks in `commands`
    applied console command seq 100 + i, whose recorded mask is commands[i] (None: no mask);
    ticks in `overrides` were a safety override's (label false)."""
    for i in range(ticks):
        stamp = T0 + i * TICK_NS

        def header(seq: int, stamp: int = stamp) -> m.Header:
            return m.Header(stamp_ns=stamp, seq=seq, robot=robot)

        log_ns = stamp + 1_000_000
        recorder.record(
            ch.STATE.key(robot),
            m.RobotState(header=header(i), position=[float(i)] * 17, velocity=[10.0 + i] * 17, holding=False),
            log_ns,
        )
        recorder.record(ch.TORQUES.key(robot), m.ArmTorques(header=header(i), torques=[20.0 + i] * 12), log_ns)
        seq = 100 + i if i in commands else -1
        executed = m.ExecutedCommand(header=header(i), action=[action_step * i] * 17, command_seq=seq, holding=seq < 0)
        recorder.record(ch.EXECUTED.key(robot), executed, log_ns)
        mask = commands.get(i)
        if mask is not None:
            label = i not in overrides
            recorder.record(ch.MASK.key(robot), m.InterventionMask(header=header(seq), mask=mask, label=label), log_ns)


def record_demo(root: Path, robot: str = "A", ticks: int = 40, episodes: int = 1) -> Path:
    """A dataset of stage 1 demonstrations of `robot` (record_robot's ticks, all dims driven)."""
    recorder = Recorder(root)
    try:
        for _ in range(episodes):
            recorder.start_episode(EpisodeMeta(stage="stage1", task="painting", teleoperated=robot, operator="Ada"))
            record_robot(recorder, robot, ticks, {i: [True] * 17 for i in range(ticks)})
            recorder.stop_episode("success")
    finally:
        recorder.close()
    return root


def base_only() -> list[bool]:
    return [i in BASE for i in range(17)]
