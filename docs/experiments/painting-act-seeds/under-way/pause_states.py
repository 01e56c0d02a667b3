"""What was A doing when B was paused? Per Stage-3 episode of a run, and pooled over the eval's
rollouts of each pair: the checkpoint B was paused after, when, A's commanded base speed in the
half second before the pause and 0.3-0.8 s into it, and whether A's base was under way at the
pause (as `--stage3-pause-while-moving` judges it: over 0.03 m/s on each of its last 5 ticks).

    .venv/bin/python docs/experiments/painting-act-seeds/under-way/pause_states.py RUN_DIR
"""

import json
import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import RobotArrays, load_episode, load_events
from server.eval.proposals import pause_windows
from server.teleop.corrector import MOVING

TICK_S = 0.02


def at_pause(a: RobotArrays, begin_ns: int) -> tuple[float, float, bool]:
    """A's commanded base speed before and 0.3-0.8 s into the pause, and whether its base was under way."""
    tick = int(np.searchsorted(a.stamp_ns, begin_ns))
    speed = np.hypot(a.action[:, 0], a.action[:, 1])
    before = float(speed[max(tick - 25, 0) : tick].mean()) if tick else 0.0
    during = float(speed[tick + 15 : tick + 40].mean()) if tick + 15 < len(speed) else float("nan")
    recent = slice(max(tick - 4, 0), tick + 1)
    under_way = tick >= 4 and bool((np.hypot(a.velocity[recent, 0], a.velocity[recent, 1]) > MOVING).all())
    return before, during, under_way


def main(root: Path) -> None:
    print("| Stage-3 episode | paused after | at | A's base before | 0.3-0.8 s in | A under way | corrections |")
    print("|---|---|---|---|---|---|---|")
    pairs: dict[str, list[tuple[float, float, bool]]] = {}
    for info in sorted(list_episodes(root / "dataset")[0], key=lambda i: i.index):
        if info.stage not in ("stage3", "eval") or len(info.policies) != 2:
            continue
        windows = pause_windows(load_events(info.path))
        a = load_episode(info.path, robots=("A",)).robots["A"]
        if info.stage == "eval":
            if windows:
                pair = " + ".join(Path(p["checkpoint"]).stem for _, p in sorted(info.policies.items()))
                pairs.setdefault(pair, []).append(at_pause(a, windows[0][1]))
            continue
        pause = json.loads(info.meta["notes"])["pause"]
        corrections = info.end.get("notes", "").split("corrections: ")[-1]
        if not windows:
            print(f"| {info.index} | {pause['at']} | not reached | | | | {corrections} |")
            continue
        before, during, under_way = at_pause(a, windows[0][1])
        at_s = (windows[0][1] - info.start_ns) / 1e9
        row = f"{before:.3f} | {during:.3f} | {'yes' if under_way else 'no'}"
        print(f"| {info.index} | {pause['at']} | {at_s:.2f} s | {row} | {corrections} |")
    print("\n| eval pair | paused rollouts | A under way | A's base before, median | 0.3-0.8 s in, median |")
    print("|---|---|---|---|---|")
    for pair, found in sorted(pairs.items()):
        before, during, moving = (np.array(column) for column in zip(*found, strict=True))
        print(f"| {pair} | {len(found)} | {int(moving.sum())} | {np.median(before):.3f} | {np.nanmedian(during):.3f} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
