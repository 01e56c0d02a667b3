"""Does A's own observation show that B has been paused? A's 12 arm torques at 0.1, 0.2, 0.3 and
0.5 s after the moment the board entered the path (`enter_path`, where the eval pauses B), minus
their value then: in the eval rollouts of pi_A1 + pi_B2 (B paused for 1 s) and in Stage 2 (B's
demonstrator carries on). Per joint (median over episodes), and the largest joint's change.
Run from the repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-seeds/reaction/torque_cue.py RUN_DIR
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.eval.proposals import propose

TICK_S = 0.02
OFFSETS_S = (0.1, 0.2, 0.3, 0.5)


def main(root: Path) -> None:
    changes: dict[str, list[np.ndarray]] = {}
    for info in list_episodes(root / "dataset")[0]:
        if info.stage == "eval":
            if len(info.policies) != 2 or Path(info.policies["A"]["checkpoint"]).name != "pi_A1.pt":
                continue
        elif info.stage != "stage2":
            continue
        entered = [c.time_s for c in propose(info.path, info).checkpoints if c.name == "enter_path" and c.reached]
        if not entered:
            continue
        a = load_episode(info.path, robots=("A",)).robots["A"]
        at = int(np.searchsorted(a.stamp_ns, info.start_ns + entered[0] * 1e9))
        if at + round(OFFSETS_S[-1] / TICK_S) >= len(a.stamp_ns):
            continue
        changes.setdefault(info.stage, []).append(
            np.array([a.torques[at + round(s / TICK_S)] - a.torques[at] for s in OFFSETS_S])
        )
    for stage, found in sorted(changes.items()):
        what = "eval of pi_A1 + pi_B2, B paused" if stage == "eval" else "stage 2, B carries on"
        print(f"\n{what}: {len(found)} episodes; A's torque change from enter_path (N m)\n")
        print("| after | per joint, median (left arm 0-5, right arm 6-11) | largest joint, median |")
        print("|---|---|---|")
        stacked = np.array(found)  # (episodes, offsets, 12)
        for k, s in enumerate(OFFSETS_S):
            per_joint = " ".join(f"{v:+.1f}" for v in np.median(stacked[:, k], axis=0))
            largest = float(np.median(np.abs(stacked[:, k]).max(axis=1)))
            print(f"| {s:.1f} s | {per_joint} | {largest:.2f} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
