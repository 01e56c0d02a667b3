"""Where does pi_A3 fall behind B in the carry, and is it its own doing? For each paired eval
rollout: A's base travel (y from the start) minus B's at the first tick B's has reached 5, 10, 15
and 20 cm while both hold the board; then, open loop at A's own states of those carries (every
EVERY-th tick while B's base moves), the lateral base command (base_vy, m/s) each model proposes
first in its chunk, beside what A applied. Run from the repository root with a run folder that
holds both checkpoints and the eval episodes of pi_A1 + pi_B2 and pi_A3 + pi_B2, and any other
checkpoints of A to compare (named by file stem, with their run folder where stems repeat):

    .venv/bin/python docs/experiments/painting-act-seeds/carry-lag/carry_lag.py RUN_DIR [CHECKPOINT ...]
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from policies.openloop import checkpoint_labels, predicted_chunk, reader_for
from policies.training import load_model
from server.protocol.layout import LEFT_GRIPPER

BASE_VY = 1
HOLDING = 0.5  # gripper closure: still holding
MOVING = 0.03  # m/s of B's base y speed
MARKS = (0.05, 0.10, 0.15, 0.20)  # m of B's travel
EVERY = 5


def span(values: list[float]) -> str:
    return f"{np.median(values):+.3f} ({min(values):+.3f} to {max(values):+.3f})" if values else "-"


def carries(root: Path) -> dict[int, tuple[str, str, np.ndarray, list[float], np.ndarray]]:
    """Episode index -> (A's checkpoint, outcome, ticks of the carry while B moves, gaps at MARKS,
    A's applied base_vy per tick)."""
    found = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "eval" or len(info.policies) != 2:
            continue
        episode = load_episode(info.path)
        a, b = episode.robots["A"], episode.robots["B"]
        ticks = min(len(a.position), len(b.position))
        held = np.flatnonzero(
            (a.position[:ticks, LEFT_GRIPPER] > HOLDING) & (b.position[:ticks, LEFT_GRIPPER] > HOLDING)
        )
        if not len(held):
            continue
        a_y = a.position[:ticks, 1] - a.position[0, 1]
        b_y = b.position[:ticks, 1] - b.position[0, 1]
        gaps = []
        for mark in MARKS:
            reached = held[b_y[held] >= mark]
            gaps.append(float(a_y[reached[0]] - b_y[reached[0]]) if len(reached) else float("nan"))
        moving = held[np.abs(b.velocity[held, 1]) > MOVING]
        policy = Path(info.policies["A"]["checkpoint"]).name
        found[info.index] = (policy, info.outcome or "?", moving, gaps, a.action[:, BASE_VY])
    return found


def main(root: Path, others: list[Path]) -> None:
    found = carries(root)
    print("A's base travel minus B's, m, when B's has gone (median (range)):\n")
    print("| A's policy | outcome | rollouts | " + " | ".join(f"B at {m * 100:.0f} cm" for m in MARKS) + " |")
    print("|---|---|---|" + "---|" * len(MARKS))
    groups: dict[tuple[str, str], list[list[float]]] = {}
    for policy, outcome, _moving, gaps, _vy in found.values():
        groups.setdefault((policy, outcome), []).append(gaps)
    for (policy, outcome), rows in sorted(groups.items()):
        columns = [[g for g in column if np.isfinite(g)] for column in zip(*rows, strict=True)]
        print(f"| {policy} | {outcome} | {len(rows)} | " + " | ".join(span(c) for c in columns) + " |")

    paths = [root / "checkpoints" / f"{name}.pt" for name in ("pi_A1", "pi_A3")] + others
    models = {name: load_model(path)[0] for name, path in zip(checkpoint_labels(paths), paths, strict=True)}
    first = next(iter(models.values()))  # they read samples alike: one family of checkpoints
    reader = reader_for(first, root / "dataset", stages=("eval",), robots=("A",), supervised_only=False)
    wanted = {index: set(carry[2][::EVERY].tolist()) for index, carry in found.items()}
    commands: dict[str, dict[str, list[float]]] = {}
    for i in range(len(reader)):
        index, tick = reader.where(i)
        if tick not in wanted.get(index, ()):
            continue
        sample = reader.sample(i)
        row = commands.setdefault(found[index][0], {"applied": [], **{name: [] for name in models}})
        row["applied"].append(float(found[index][4][tick]))
        for name, model in models.items():
            row[name].append(float(predicted_chunk(model, sample)[0, BASE_VY]))
    print(f"\nbase_vy (m/s) at A's states while B's base moves in the carry, every {EVERY} ticks")
    print("(median [p25, p75]):\n")
    print("| A's states from | ticks | applied | " + " | ".join(f"{name} proposes" for name in models) + " |")
    print("|---|---|---|" + "---|" * len(models))
    for policy, row in sorted(commands.items()):
        cells = [
            f"{np.median(v):+.3f} [{np.percentile(v, 25):+.3f}, {np.percentile(v, 75):+.3f}]" for v in row.values()
        ]
        print(f"| {policy} + pi_B2 | {len(row['applied'])} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), [Path(arg) for arg in sys.argv[2:]])
