"""When each robot began to lower at `place` in a stage's episodes, and how much B's left
shoulder torque (in B's own observation) moved just before B began, against its spread in the
second before: does B's state carry the cue its Stage-2 demonstrator lowered on (the cloth
starting down, seen in the simulator's privileged state)? Run from the repository root:

    .venv/bin/python docs/experiments/tablecloth-act-small/lower_cue.py RUN_DIR [STAGE]

A robot begins to lower when its left shoulder lift, after its highest point before it lets
go, has come down 0.03 rad.
"""

import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import list_episodes
from server.protocol.layout import LEFT_ARM, LEFT_GRIPPER

SHOULDER = LEFT_ARM[1]
LOWERED_RAD = 0.03
CHANGE = "B shoulder torque change (N m)"


def lowering_start(t: np.ndarray, shoulder: np.ndarray, gripper: np.ndarray) -> float | None:
    closed = np.flatnonzero(gripper > 0.9)
    if not len(closed):
        return None
    opened = np.flatnonzero((gripper < 0.5) & (np.arange(len(t)) > closed[0]))
    end = opened[0] if len(opened) else len(t)
    top = int(np.argmin(shoulder[:end]))  # the most lifted (negative lift raises the hands)
    down = np.flatnonzero(shoulder[top:end] > shoulder[top] + LOWERED_RAD)
    return float(t[top + down[0]]) if len(down) else None


def main(root: Path, stage: str) -> None:
    topics = [ch.STATE.key(robot="A"), ch.STATE.key(robot="B"), ch.TORQUES.key(robot="B")]
    print(f"| episode | outcome | A begins to lower (s) | B begins (s) | {CHANGE} | its std the second before |")
    print("|---|---|---|---|---|---|")
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != stage:
            continue
        rows: dict[str, list[tuple[float, float, float]]] = {"A": [], "B": [], "torque": []}
        with open(info.path, "rb") as stream:
            for _, channel, message in make_reader(stream).iter_messages(topics=topics, log_time_order=True):
                data, at = json.loads(message.data), message.log_time / 1e9
                if channel.topic == ch.TORQUES.key(robot="B"):
                    rows["torque"].append((at, data["torques"][1], 0.0))
                else:
                    position = data["position"]
                    rows[channel.topic.split("/")[2]].append((at, position[SHOULDER], position[LEFT_GRIPPER]))
        start = rows["A"][0][0]
        began = {}
        for robot in "AB":
            t, shoulder, gripper = (np.array(column) for column in zip(*rows[robot], strict=True))
            began[robot] = lowering_start(t - start, shoulder, gripper)
        t, torque, _ = (np.array(column) for column in zip(*rows["torque"], strict=True))
        t -= start
        change = spread = "-"
        if began["B"] is not None:
            b = began["B"]
            change = f"{torque[(t > b - 0.1) & (t <= b)].mean() - torque[(t > b - 1.0) & (t <= b - 0.5)].mean():+.2f}"
            spread = f"{torque[(t > b - 2.0) & (t <= b - 1.0)].std():.2f}"
        cells = ["-" if began[r] is None else f"{began[r]:.2f}" for r in "AB"]
        print(f"| {info.index} | {info.outcome} | {cells[0]} | {cells[1]} | {change} | {spread} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "stage2")
