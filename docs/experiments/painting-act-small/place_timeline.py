"""What happened around `place` in one recorded painting episode: every QUANTUM seconds from
FROM_S on, the board's height, who holds it, each robot's left shoulder lift and left gripper
(measured), and how many of A's dims the operator (the corrector, in Stage 3) drove. Run from the
repository root:

    .venv/bin/python docs/experiments/painting-act-small/place_timeline.py EPISODE.mcap [FROM_S]

A shoulder lift below about -0.3 rad holds the hands up (the board lifted); the placing pose is
-0.15. A gripper of 1 is closed.
"""

import json
import sys
from pathlib import Path

from mcap.reader import make_reader

from datastore import channels as ch
from server.protocol.layout import LEFT_ARM, LEFT_GRIPPER

QUANTUM = 0.25  # seconds per row
SHOULDER = LEFT_ARM[1]


def timeline(path: Path, from_s: float) -> list[tuple[float, dict[str, object]]]:
    topics = [ch.ENV_STATE.key(), ch.MASK.key(robot="A"), *(ch.STATE.key(robot=r) for r in "AB")]
    rows: dict[float, dict[str, object]] = {}
    with open(path, "rb") as stream:
        start = None
        for _, channel, message in make_reader(stream).iter_messages(topics=topics, log_time_order=True):
            start = message.log_time if start is None else start
            at = round((message.log_time - start) / 1e9 / QUANTUM) * QUANTUM
            row = rows.setdefault(at, {})
            data = json.loads(message.data)
            if channel.topic == ch.ENV_STATE.key():
                row["board z"] = round(data["object_pose"][2], 3)
                holders = {g["gripper"][0] for g in data["grasps"] if g["target"].startswith("board")}
                row["held by"] = "".join(sorted(holders))
            elif channel.topic == ch.MASK.key(robot="A"):
                row["A dims driven"] = sum(data["mask"])
            else:
                robot = channel.topic.split("/")[2]
                row[f"{robot} shoulder"] = round(data["position"][SHOULDER], 3)
                row[f"{robot} gripper"] = round(data["position"][LEFT_GRIPPER], 3)
    return [(at, row) for at, row in sorted(rows.items()) if at >= from_s]


def main(path: Path, from_s: float) -> None:
    columns = ["board z", "held by", "A shoulder", "B shoulder", "A gripper", "B gripper", "A dims driven"]
    print("| s | " + " | ".join(columns) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for at, row in timeline(path, from_s):
        print(f"| {at:.2f} | " + " | ".join(str(row.get(c, "")) for c in columns) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), float(sys.argv[2]) if len(sys.argv) > 2 else 0.0)
