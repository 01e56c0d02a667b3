"""Who carries the painting on past the table's edge? For each paired eval rollout, the tick B's
base last moved during the carry (its y changing faster than 0.03 m/s, before either let go),
both bases' y then, and A's y at the end: how far A's base went on after B's had stopped, by
pipeline and outcome (medians and ranges, in m). Run from the repository root with run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/letgo-at-rest/who_carries_on.py RUN_DIR ...
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.protocol.layout import LEFT_GRIPPER

MOVING = 0.03  # m/s of base y speed
HOLDING = 0.5  # gripper closure: still holding


def span(values: list[float]) -> str:
    return f"{np.median(values):.2f} ({min(values):.2f} to {max(values):.2f})" if values else "-"


def main(runs: list[Path]) -> None:
    print(
        "| run | A's policy | outcome | rollouts | B's y when it stopped | A's y then | A's y at the end"
        " | A went on after B stopped | of them over 5 cm |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        found: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
        for info in list_episodes(run / "dataset")[0]:
            if info.stage != "eval" or len(info.policies) != 2:
                continue
            episode = load_episode(info.path)
            a, b = episode.robots["A"], episode.robots["B"]
            ticks = min(len(a.position), len(b.position))
            both_hold = (a.position[:ticks, LEFT_GRIPPER] > HOLDING) & (b.position[:ticks, LEFT_GRIPPER] > HOLDING)
            held = np.flatnonzero(both_hold)
            if not len(held):
                continue
            carry = slice(held[0], held[-1] + 1)  # while both still hold the board
            moving = np.flatnonzero(np.abs(b.velocity[carry, 1]) > MOVING)
            stopped = held[0] + (int(moving[-1]) if len(moving) else 0)
            key = (Path(info.policies["A"]["checkpoint"]).name, info.outcome or "?")
            a_then, b_then = a.position[stopped, 1] - a.position[0, 1], b.position[stopped, 1] - b.position[0, 1]
            found.setdefault(key, []).append((b_then, a_then, a.position[ticks - 1, 1] - a.position[0, 1]))
        for (policy, outcome), rows in sorted(found.items()):
            b_then, a_then, a_end = (list(column) for column in zip(*rows, strict=True))
            went_on = [end - then for end, then in zip(a_end, a_then, strict=True)]
            print(
                f"| {run.name} | {policy} | {outcome} | {len(rows)} | {span(b_then)} | {span(a_then)} | {span(a_end)}"
                f" | {span(went_on)} | {sum(g > 0.05 for g in went_on)} |"
            )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main([Path(arg) for arg in sys.argv[1:]])
