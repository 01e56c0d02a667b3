"""At the states of the eval's own pick-ups, would pi_A1 open A's grippers too, or only pi_A3? Open
loop on A's eval ticks after its grasp and before it first let go, with A's base not yet 2 cm from
where it started (the board held at the table, before any carry; every EVERY-th such tick): whether
each model's chunk opens either gripper (under 0.5) within 0.5 s. By the pipeline whose rollout the
states come from, per tick and per rollout (a rollout counts where a model opens at any of its
checked ticks). Run from the repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-cameras/curriculum-s0/eval_pickup_openloop.py RUN_DIR
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from policies.openloop import predicted_chunk, reader_for
from policies.training import load_model
from server.protocol.layout import LEFT_GRIPPER, RIGHT_GRIPPER

GRIPPERS = [LEFT_GRIPPER, RIGHT_GRIPPER]
OPEN, CLOSED = 0.5, 0.9
AHEAD = 25  # ticks: 0.5 s
NOT_CARRIED_M = 0.02
EVERY = 5


def pickup_ticks(root: Path) -> dict[int, tuple[str, set[int]]]:
    """Eval episode index -> (A's checkpoint, the ticks to check)."""
    found = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "eval" or len(info.policies) != 2:
            continue
        a = load_episode(info.path, ("A",)).robots["A"]
        closed = a.position[:, GRIPPERS].min(axis=1) >= CLOSED
        grasped = np.flatnonzero(closed)
        if not len(grasped):
            continue
        opened = np.flatnonzero(a.position[grasped[0] :, GRIPPERS].min(axis=1) < OPEN)
        end = grasped[0] + (int(opened[0]) if len(opened) else len(a.position) - grasped[0])
        ticks = np.arange(grasped[0], end)
        ticks = ticks[closed[ticks] & (np.abs(a.position[ticks, 1] - a.position[0, 1]) < NOT_CARRIED_M)]
        found[info.index] = (Path(info.policies["A"]["checkpoint"]).name, set(ticks[::EVERY].tolist()))
    return found


def main(root: Path) -> None:
    found = pickup_ticks(root)
    models = {name: load_model(root / "checkpoints" / f"{name}.pt")[0] for name in ("pi_A1", "pi_A3")}
    reader = reader_for(models["pi_A3"], root / "dataset", stages=("eval",), robots=("A",), supervised_only=False)
    ticks: dict[str, int] = {}
    opens: dict[tuple[str, str], int] = {}
    rollouts: dict[tuple[str, str], set[int]] = {}
    for i in range(len(reader)):
        index, tick = reader.where(i)
        if tick not in found.get(index, ("", set()))[1]:
            continue
        sample = reader.sample(i)
        policy = found[index][0]
        ticks[policy] = ticks.get(policy, 0) + 1
        for name, model in models.items():
            predicted = predicted_chunk(model, sample)
            if predicted[: AHEAD + 1, GRIPPERS].min() < OPEN:
                opens[policy, name] = opens.get((policy, name), 0) + 1
                rollouts.setdefault((policy, name), set()).add(index)
    print(
        "| A's states from | rollouts | ticks checked | pi_A1 opens: ticks | rollouts | pi_A3 opens: ticks | rollouts |"
    )
    print("|---|---|---|---|---|---|---|")
    for policy in sorted(ticks):
        n = sum(1 for p, t in found.values() if p == policy and t)
        cells = [
            f"{opens.get((policy, m), 0)}/{ticks[policy]} | {len(rollouts.get((policy, m), ()))}/{n}" for m in models
        ]
        print(f"| {policy} + pi_B2 | {n} | {ticks[policy]} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
