"""Recorded successes against where the board ended: per pipeline of one stage, the episodes
recorded as successes, how many of those ended with the board on the floor (it was let go at
table height past the table's edge and fell), how far the board was carried (its y when last
lifted), and the success count the checkpoints of this checkout give from the same recordings.
Run from the repository root:

    .venv/bin/python docs/experiments/painting-act-small/placed.py RUN_DIR [STAGE]
"""

import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import list_episodes
from server.eval.checkpoints import LIFTED_M
from server.eval.proposals import method_of, propose

FLOOR_M = 0.3  # a board that ends below this height is on the floor (the table top is at 0.6)


def board_track(path: Path) -> tuple[float, float]:
    """(y when the board was last lifted, height at the end)."""
    rest = lifted_y = end_z = None
    with open(path, "rb") as stream:
        for _, _, message in make_reader(stream).iter_messages(topics=[ch.ENV_STATE.key()]):
            _, y, z = json.loads(message.data)["object_pose"][:3]
            rest = z if rest is None else rest
            lifted_y = y if z - rest > LIFTED_M else lifted_y
            end_z = z
    return float(lifted_y or 0.0), float(end_z or 0.0)


def main(root: Path, stage: str) -> None:
    infos, _ = list_episodes(root / "dataset")
    rows: dict[str, list[tuple[bool, bool, float, bool]]] = {}
    for info in infos:
        if info.stage != stage or info.task != "painting":
            continue
        carried, end_z = board_track(info.path)
        placed = propose(info.path, info).outcome == "success"
        rows.setdefault(method_of(info), []).append((info.outcome == "success", end_z < FLOOR_M, carried, placed))
    print("| Pipeline | Recorded successes | of them on the floor | carried y (m): median, max | Successes now |")
    print("|---|---|---|---|---|")
    for method, episodes in rows.items():
        recorded = sum(r[0] for r in episodes)
        fell = sum(r[0] and r[1] for r in episodes)
        carried = np.array([r[2] for r in episodes])
        now = sum(r[3] for r in episodes)
        total = len(episodes)
        cells = [f"{recorded}/{total}", str(fell), f"{np.median(carried):.2f}, {carried.max():.2f}", f"{now}/{total}"]
        print(f"| {method} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "eval")
