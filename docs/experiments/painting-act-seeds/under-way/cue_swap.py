"""What in A's observation makes pi_A3 stop at Stage 3's pause stops? At every Stage-3 sample of a
labelled base stop that began while B was paused (as ../reaction/stop_fit.py finds them, read
without the lead-in as pi_A3 was trained), each checkpoint's first proposed base speed: with the observation as
recorded, and with one part of it put back to what it was on the tick before B's pause, on every
history frame from the pause on (the rest as recorded). A part whose swap brings the carry's speed
back is what the checkpoint stops on; the base pose is never swapped (it is where A stands).

    .venv/bin/python docs/experiments/painting-act-seeds/under-way/cue_swap.py RUN_DIR [CHECKPOINT ...]
"""

import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode, load_events
from policies.openloop import held_out_episodes, labelled_base_stops, load_compared, predicted_chunk, reader_for
from server.eval.proposals import pause_windows
from server.protocol.layout import ACTION_DIM

STOPPED = 0.02  # m/s: a labelled stop
TICK_S = 0.02
BANDS_S = ((0.0, 0.02), (0.02, 0.2), (0.2, 0.5), (0.5, 99.0))  # how long the stop had been under way
BASE = slice(0, 3)
ARM = slice(3, ACTION_DIM)
VELOCITY = ACTION_DIM  # state = [position (17), velocity (17)]

Sample = dict[str, np.ndarray]
# name -> (key of the sample, its columns); each is set to its value on the tick before the pause
PARTS: dict[str, tuple[str, slice]] = {
    "torques": ("torques", slice(0, 12)),
    "arm positions": ("state", ARM),
    "arm velocities": ("state", slice(VELOCITY + 3, 2 * VELOCITY)),
    "base velocity": ("state", slice(VELOCITY, VELOCITY + 3)),
    "previous actions": ("prev_actions", slice(0, ACTION_DIM)),
}


def pauses(root: Path) -> dict[int, tuple[int, int, Sample]]:
    """Stage-3 episode -> A's tick B's pause began, the tick it ended, and A's observation on the
    tick before it (state, torques, and the action prev_actions holds at the pause's first tick)."""
    out = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "stage3":
            continue
        windows = pause_windows(load_events(info.path))
        if not windows:
            continue
        a = load_episode(info.path, robots=("A",)).robots["A"]
        begin, end = (int(np.searchsorted(a.stamp_ns, stamp)) for stamp in windows[0][1:])
        tick = begin - 1
        before = {
            "state": np.concatenate([a.position[tick], a.velocity[tick]]).astype(np.float32),
            "torques": a.torques[tick].astype(np.float32),
            "prev_actions": a.action[tick].astype(np.float32),
        }
        out[info.index] = (begin, end, before)
    return out


def swapped(sample: Sample, frames: np.ndarray, before: Sample, parts: list[str]) -> Sample:
    out = {key: value.copy() if isinstance(value, np.ndarray) else value for key, value in sample.items()}
    for part in parts:
        key, columns = PARTS[part]
        out[key][frames, columns] = before[key][columns]
    return out


def main(root: Path, others: list[Path]) -> None:
    paths = [root / "checkpoints" / f"{name}.pt" for name in ("pi_A1", "pi_A3")] + others
    models, records = load_compared(paths)
    held_out = held_out_episodes(records[1])  # pi_A3's
    first = next(iter(models.values()))
    reader = reader_for(first, root / "dataset", stages=("stage3",), robots=("A",), lead_in=False)
    paused = pauses(root)
    variants: dict[str, Callable[[Sample, np.ndarray, Sample], Sample]] = {"as recorded": lambda s, f, b: s}
    for part in PARTS:
        variants[f"{part} as before"] = lambda s, f, b, part=part: swapped(s, f, b, [part])
    variants["all but torques as before"] = lambda s, f, b: swapped(s, f, b, [p for p in PARTS if p != "torques"])
    variants["all as before"] = lambda s, f, b: swapped(s, f, b, list(PARTS))
    cells: dict[tuple[bool, int], dict[tuple[str, str], list[float]]] = {}
    for sample, run_start in labelled_base_stops(reader, STOPPED):
        episode, tick = int(sample["episode"]), int(sample["tick"])
        if episode not in paused or not paused[episode][0] <= run_start < paused[episode][1]:
            continue  # a stop that did not begin in B's pause
        begin, _, before = paused[episode]
        since = (tick - run_start) * TICK_S
        band = next(k for k, (lo, hi) in enumerate(BANDS_S) if lo <= since < hi)
        frames = np.flatnonzero(tick - reader.offsets[::-1] >= begin)  # history frames from the pause on
        cell = cells.setdefault((episode in held_out, band), {})
        for variant, make in variants.items():
            probe = make(sample, frames, before)
            for name, model in models.items():
                speed = float(np.hypot(*predicted_chunk(model, probe)[0, :2]))
                cell.setdefault((variant, name), []).append(speed)
    print("First proposed base speed (m/s, median) at Stage 3's labelled stops that began in B's pause,")
    print("with parts of A's observation from the pause on put back to the tick before it:\n")
    for (out, band), cell in sorted(cells.items()):
        lo, hi = BANDS_S[band]
        n = len(next(iter(cell.values())))
        split = "held out by pi_A3" if out else "trained on"
        print(f"\n{split}, stop under way {lo:.2f} to {hi:.2f} s, {n} samples\n")
        print("| observation | " + " | ".join(models) + " |")
        print("|---|" + "---|" * len(models))
        for variant in variants:
            print(f"| {variant} | " + " | ".join(f"{np.median(cell[(variant, name)]):.3f}" for name in models) + " |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]), [Path(arg) for arg in sys.argv[2:]])
