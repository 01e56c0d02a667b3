"""Did pi_A3 learn the corrector's stops where it was taught them? At every Stage-3 sample whose
first label is a corrected base stop (base dims in the loss mask, labelled speed under 0.02 m/s),
read without the lead-in as pi_A3 was trained: the base speed each checkpoint proposes first in
its chunk, split by how long the stop had been under way then, by whether it began while B was
paused (the corrector's answer to the pause) or not (at the table's edge, mostly), and by whether
pi_A3 trained on the episode or held it out (its checkpoint's manifest).

    .venv/bin/python docs/experiments/painting-act-seeds/reaction/stop_fit.py RUN_DIR [CHECKPOINT ...]
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode, load_events
from policies.openloop import held_out_episodes, labelled_base_stops, load_compared, predicted_chunk, reader_for
from server.eval.proposals import pause_windows

STOPPED = 0.02  # m/s: a labelled stop
SINCE_S = ((0.0, 0.02), (0.02, 0.1), (0.1, 0.2), (0.2, 0.5), (0.5, 1.0), (1.0, 99.0))
TICK_S = 0.02


def paused_ticks(root: Path) -> dict[int, range]:
    """Stage-3 episode -> A's ticks while B was paused."""
    out = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "stage3":
            continue
        windows = pause_windows(load_events(info.path))
        stamps = load_episode(info.path, robots=("A",)).robots["A"].stamp_ns
        if windows:
            _, begin, end = windows[0]
            out[info.index] = range(int(np.searchsorted(stamps, begin)), int(np.searchsorted(stamps, end)))
    return out


def main(root: Path, others: list[Path]) -> None:
    paths = [root / "checkpoints" / f"{name}.pt" for name in ("pi_A1", "pi_A3")] + others
    models, records = load_compared(paths)
    held_out = held_out_episodes(records[1])  # pi_A3's
    first = next(iter(models.values()))
    reader = reader_for(first, root / "dataset", stages=("stage3",), robots=("A",), lead_in=False)
    paused = paused_ticks(root)
    rows: dict[tuple[bool, bool, int], dict[str, list[float]]] = {}
    for sample, run_start in labelled_base_stops(reader, STOPPED):
        episode, tick = int(sample["episode"]), int(sample["tick"])
        since = (tick - run_start) * TICK_S
        band = next(k for k, (lo, hi) in enumerate(SINCE_S) if lo <= since < hi)
        in_pause = run_start in paused.get(episode, range(0))
        cell = rows.setdefault((episode in held_out, not in_pause, band), {name: [] for name in models})
        for name, model in models.items():
            cell[name].append(float(np.hypot(*predicted_chunk(model, sample)[0, :2])))
    print("Base speed (m/s) each checkpoint proposes first at Stage 3's labelled stops (label under 0.02),")
    print("median [p75]:\n")
    print("| episodes | stop began | under way | samples | " + " | ".join(models) + " |")
    print("|---|---|---|---|" + "---|" * len(models))
    for (out, not_in_pause, band), cell in sorted(rows.items()):
        lo, hi = SINCE_S[band]
        n = len(next(iter(cell.values())))
        cells = [f"{np.median(v):.3f} [{np.percentile(v, 75):.3f}]" for v in cell.values()]
        split = "held out by pi_A3" if out else "trained on"
        began = "otherwise" if not_in_pause else "B paused"
        print(f"| {split} | {began} | {lo:.2f} to {hi:.2f} s | {n} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), [Path(arg) for arg in sys.argv[2:]])
