"""How far each robot's base carried the board sideways in the eval rollouts of each paired
pipeline (its base y at the rollout's end, the board's sideways axis), and how many rollouts
ended with A's base more than 10 cm short of B's. Run from the repository root:

    .venv/bin/python docs/experiments/painting-act-stage3x10/carry_distance.py RUN_DIR
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.eval.metrics import DECIDED
from server.eval.proposals import method_of

BASE_Y = 1
SHORT_M = 0.10


def main(root: Path) -> None:
    ends: dict[str, list[tuple[float, float, str]]] = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "eval" or info.outcome not in DECIDED or len(info.policies) != 2:
            continue
        robots = load_episode(info.path).robots
        a, b = (float(robots[r].position[-1, BASE_Y]) for r in "AB")
        ends.setdefault(method_of(info), []).append((a, b, info.outcome))
    print("| Pipeline | Rollouts | A's base y at the end: median [min, max] | B's | A > 10 cm short of B | failed |")
    print("|---|---|---|---|---|---|")
    for method, rows in ends.items():
        a, b = np.array([r[0] for r in rows]), np.array([r[1] for r in rows])
        short = [r for r in rows if r[1] - r[0] > SHORT_M]
        print(
            f"| {method} | {len(rows)} | {np.median(a):.2f} [{a.min():.2f}, {a.max():.2f}] "
            f"| {np.median(b):.2f} [{b.min():.2f}, {b.max():.2f}] | {len(short)} "
            f"| {sum(r[2] == 'failure' for r in short)} |"
        )


if __name__ == "__main__":
    main(Path(sys.argv[1]))
