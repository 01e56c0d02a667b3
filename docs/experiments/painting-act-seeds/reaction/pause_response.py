"""What A does when B is paused mid-carry, and what each checkpoint of A would do there.

1. In each paired eval rollout: A's executed base speed (m/s, dims 0-1) in half-second windows
   from one second before B's pause to two seconds after its start, and the Yield/Wait label
   (`sai-console metrics`' own proposal), grouped by A's policy.
2. Open loop at A's recorded states from PAUSE_OFFSETS after B's pause began, in the rollouts of
   pi_A1 + pi_B2 (A carries on, dragging B): the mean base speed of the first half second of
   each checkpoint's chunk. The same at Stage 2's carry (enter_path, where the eval pauses B, and
   after; B's demonstrator carries on) is the control: a checkpoint that stops there too has
   learnt to stop, not to yield.

Run from the repository root with a run folder (its pi_A1 and pi_A3) and other checkpoints of A:

    .venv/bin/python docs/experiments/painting-act-seeds/reaction/pause_response.py RUN_DIR [CHECKPOINT ...]
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode, load_events
from policies.openloop import checkpoint_labels, predicted_chunk, reader_for
from policies.training import load_model
from server.eval.proposals import pause_windows, propose

TICK_S = 0.02
WINDOWS_S = ((-1.0, 0.0), (0.0, 0.5), (0.5, 1.0), (1.0, 1.5), (1.5, 2.0))
PAUSE_OFFSETS_S = (0.0, 0.2, 0.4, 0.6, 0.8)
HEAD = 25  # chunk positions averaged: the first half second


def base_speed(actions: np.ndarray) -> np.ndarray:
    return np.hypot(actions[..., 0], actions[..., 1])


def main(root: Path, others: list[Path]) -> None:
    paused_at: dict[int, int] = {}  # pi_A1 + pi_B2 rollout -> A's tick at B's pause start
    rows: dict[str, list[tuple[list[float], bool]]] = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "eval" or len(info.policies) != 2:
            continue
        a = load_episode(info.path).robots["A"]
        windows = pause_windows(load_events(info.path))
        if not windows:
            continue
        _, begin, _ = windows[0]
        start = int(np.searchsorted(a.stamp_ns, begin))
        speeds = [
            float(base_speed(a.action[start + round(lo / TICK_S) : start + round(hi / TICK_S)]).mean())
            for lo, hi in WINDOWS_S
        ]
        labels = propose(info.path, info)
        policy = Path(info.policies["A"]["checkpoint"]).name
        rows.setdefault(policy, []).append((speeds, bool(labels.yields and labels.yields[0].correct)))
        if policy == "pi_A1.pt":
            paused_at[info.index] = start
    print("A's executed base speed (m/s, median over rollouts) around B's pause:\n")
    columns = " | ".join(f"{lo:+.1f} to {hi:+.1f} s" for lo, hi in WINDOWS_S)
    print(f"| A's policy | rollouts | yielded | {columns} |")
    print("|---|---|---|" + "---|" * len(WINDOWS_S))
    for policy, found in sorted(rows.items()):
        medians = np.median(np.array([speeds for speeds, _ in found]), axis=0)
        yielded = sum(correct for _, correct in found)
        print(f"| {policy} | {len(found)} | {yielded} | " + " | ".join(f"{v:.3f}" for v in medians) + " |")

    paths = [root / "checkpoints" / f"{name}.pt" for name in ("pi_A1", "pi_A3")] + others
    models = {name: load_model(path)[0] for name, path in zip(checkpoint_labels(paths), paths, strict=True)}
    first = next(iter(models.values()))  # they read samples alike: one family of checkpoints
    offsets = [round(s / TICK_S) for s in PAUSE_OFFSETS_S]
    wanted_eval = {index: {start + o: o for o in offsets} for index, start in paused_at.items()}
    entered = {}  # Stage 2 episode -> A's tick at enter_path
    for info in list_episodes(root / "dataset")[0]:
        if info.stage == "stage2":
            reached = [c for c in propose(info.path, info).checkpoints if c.name == "enter_path" and c.reached]
            if reached:
                entered[info.index] = round(reached[0].time_s / TICK_S)
    wanted_stage2 = {index: {start + o: o for o in offsets} for index, start in entered.items()}
    proposed: dict[tuple[str, int], dict[str, list[float]]] = {}
    for stage, wanted in (("eval", wanted_eval), ("stage2", wanted_stage2)):
        reader = reader_for(first, root / "dataset", stages=(stage,), robots=("A",), supervised_only=False)
        for i in range(len(reader)):
            index, tick = reader.where(i)
            offset = wanted.get(index, {}).get(tick)
            if offset is None:
                continue
            sample = reader.sample(i)
            cell = proposed.setdefault((stage, offset), {name: [] for name in models})
            for name, model in models.items():
                cell[name].append(float(base_speed(predicted_chunk(model, sample)[:HEAD]).mean()))
    print(f"\nOpen loop: the mean base speed (m/s) of the first {HEAD} ticks of each chunk, median over states")
    print("(eval: pi_A1 + pi_B2 rollouts, from B's pause start; stage2: from enter_path, B carrying on):\n")
    print("| states | from | n | " + " | ".join(models) + " |")
    print("|---|---|---|" + "---|" * len(models))
    for (stage, offset), cell in sorted(proposed.items()):
        n = len(next(iter(cell.values())))
        what = "eval, B paused" if stage == "eval" else "stage2, B carries"
        medians = " | ".join(f"{np.median(v):.3f}" for v in cell.values())
        print(f"| {what} | +{offset * TICK_S:.1f} s | {n} | {medians} |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), [Path(arg) for arg in sys.argv[2:]])
