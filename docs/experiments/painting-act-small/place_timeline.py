"""What happened around `place` in one recorded episode (painting or tablecloth): every QUANTUM
seconds from FROM_S on, the object's height (the board's, or the cloth's highest vertex), who
holds it, each robot's left shoulder lift and left gripper (measured), the gripper A's policy
proposed, and how many of A's dims the operator (the corrector, in Stage 3) drove. Run from the
repository root:

    .venv/bin/python docs/experiments/painting-act-small/place_timeline.py EPISODE.mcap [FROM_S]

A shoulder lift below about -0.3 rad holds the hands up (the object lifted); the placing pose is
-0.15. A gripper of 1 is closed.
"""

import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from datastore import channels as ch
from server.eval.checkpoints import OBJECT_PREFIX
from server.protocol.layout import LEFT_ARM, LEFT_GRIPPER

QUANTUM = 0.25  # seconds per row
SHOULDER = LEFT_ARM[1]


def episode_task(path: Path) -> str:
    with open(path, "rb") as stream:
        for record in make_reader(stream).iter_metadata():
            if record.name == ch.EPISODE_METADATA:
                return record.metadata["task"]
    raise SystemExit(f"{path}: no episode metadata record")


def timeline(path: Path, from_s: float) -> list[tuple[float, dict[str, object]]]:
    prefix = OBJECT_PREFIX[episode_task(path)]
    topics = [
        ch.ENV_STATE.key(),
        ch.MASK.key(robot="A"),
        ch.POLICY_ACTION.key(robot="A"),
        *(ch.STATE.key(robot=r) for r in "AB"),
    ]
    rows: dict[float, dict[str, object]] = {}
    with open(path, "rb") as stream:
        start = None
        for _, channel, message in make_reader(stream).iter_messages(topics=topics, log_time_order=True):
            start = message.log_time if start is None else start
            at = round((message.log_time - start) / 1e9 / QUANTUM) * QUANTUM
            row = rows.setdefault(at, {})
            data = json.loads(message.data)
            if channel.topic == ch.ENV_STATE.key():
                pose, cloth = data["object_pose"], data["cloth_vertices"]
                height = pose[2] if pose else float(np.max(np.reshape(cloth, (-1, 3))[:, 2]))
                row["object z"] = round(height, 3)
                holders = {g["gripper"].split("/")[0] for g in data["grasps"] if g["target"].startswith(prefix)}
                row["held by"] = "".join(sorted(holders))
            elif channel.topic == ch.MASK.key(robot="A"):
                row["A dims driven"] = sum(data["mask"])
            elif channel.topic == ch.POLICY_ACTION.key(robot="A"):
                row["A policy gripper"] = round(data["action"][LEFT_GRIPPER], 2)
            else:
                robot = channel.topic.split("/")[2]
                row[f"{robot} shoulder"] = round(data["position"][SHOULDER], 3)
                row[f"{robot} gripper"] = round(data["position"][LEFT_GRIPPER], 3)
    return [(at, row) for at, row in sorted(rows.items()) if at >= from_s]


def main(path: Path, from_s: float) -> None:
    columns = [
        "object z",
        "held by",
        "A shoulder",
        "B shoulder",
        "A gripper",
        "A policy gripper",
        "B gripper",
        "A dims driven",
    ]
    print("| s | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for at, row in timeline(path, from_s):
        print(f"| {at:.2f} | " + " | ".join(str(row.get(c, "")) for c in columns) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), float(sys.argv[2]) if len(sys.argv) > 2 else 0.0)
