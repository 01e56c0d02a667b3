"""How often does A let go in each paired eval rollout? For each, the checkpoints reached and
the number of times A's left gripper went from closed (over 0.9) to open (under 0.5): one at the
place in a rollout that succeeds; more where A let go of the board and grasped it again. With
A's base y travel at its first let-go (0 m: at the pick-up, before any carry). By pipeline.
Run from the repository root with run folders:

    .venv/bin/python docs/experiments/painting-act-cameras/curriculum-s0/grasp_letgo.py RUN_DIR ...
"""

import sys
from collections import Counter
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.protocol.layout import LEFT_GRIPPER

CLOSED, OPEN = 0.9, 0.5


def let_goes(gripper: np.ndarray) -> list[int]:
    """Ticks where the gripper, closed since it last was, first reads open."""
    ticks, closed = [], False
    for tick, value in enumerate(gripper):
        if value > CLOSED:
            closed = True
        elif value < OPEN and closed:
            ticks.append(tick)
            closed = False
    return ticks


def main(runs: list[Path]) -> None:
    print(
        "| run | A's policy | rollouts | checkpoints reached: rollouts | A's let-goes: rollouts"
        " | first let-go before any carry (< 2 cm) |"
    )
    print("|---|---|---|---|---|---|")
    for run in runs:
        found: dict[str, list[tuple[int, int, bool]]] = {}
        for info in list_episodes(run / "dataset")[0]:
            if info.stage != "eval" or len(info.policies) != 2 or info.outcome == "aborted":
                continue  # a rollout stopped mid-way is run again, and the report leaves it out
            a = load_episode(info.path, ("A",)).robots["A"]
            ticks = let_goes(a.position[:, LEFT_GRIPPER])
            early = bool(ticks) and abs(a.position[ticks[0], 1] - a.position[0, 1]) < 0.02
            reached = int(info.end["notes"].split(": ")[1].split("/")[0])  # "eval rollout 1/30: 5/5 checkpoints"
            found.setdefault(Path(info.policies["A"]["checkpoint"]).name, []).append((reached, len(ticks), early))
        for policy, rows in sorted(found.items()):
            reached = Counter(r for r, _, _ in rows)
            counts = Counter(n for _, n, _ in rows)
            cells = [
                ", ".join(f"{k}: {v}" for k, v in sorted(reached.items())),
                ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())),
                str(sum(e for _, _, e in rows)),
            ]
            print(f"| {run.name} | {policy} | {len(rows)} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main([Path(arg) for arg in sys.argv[1:]])
