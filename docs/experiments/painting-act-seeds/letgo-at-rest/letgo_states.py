"""Where does a person let go of A's grippers, in each stage's episodes? For every episode of
Stage 1 (the demonstrator) and Stage 3 (the corrector) whose recorded mask drove A's grippers, the
last tick the applied left gripper falls from closed (at least 0.99, driven by a person), and A's
state there: its left shoulder lift and speed, 0.5 s before and at the let-go, the summed
absolute torques of its left arm (the board's weight in its hands), and how many ticks of the
person's drive are left after it (labels of the opening) before the hand-back. Run from the
repository root with one or more run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/letgo-at-rest/letgo_states.py RUN_DIR...
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.protocol.layout import LEFT_ARM, LEFT_GRIPPER

SHOULDER = LEFT_ARM[1]
CLOSED = 0.99
BEFORE = 25  # ticks: 0.5 s


def main(roots: list[Path]) -> None:
    print(
        "| run | stage | episode | let-go tick | shoulder 0.5 s before | shoulder | its speed (rad/s)"
        " | arm torques 0.5 s before | arm torques | ticks driven after |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    for root in roots:
        infos, _ = list_episodes(root / "dataset")
        for info in infos:
            if info.stage not in ("stage1", "stage3"):
                continue
            arrays = load_episode(info.path, ("A",)).robots.get("A")
            if arrays is None:
                continue
            applied, driven = arrays.action[:, LEFT_GRIPPER], arrays.mask[:, LEFT_GRIPPER].astype(bool)
            falls = np.flatnonzero((applied[:-1] >= CLOSED) & (applied[1:] < CLOSED) & driven[1:]) + 1
            if not len(falls):
                continue
            tick = int(falls[-1])
            after = int(np.argmin(driven[tick:])) if not driven[tick:].all() else len(driven) - tick
            torques = np.abs(arrays.torques[:, :6]).sum(axis=1)
            before = max(tick - BEFORE, 0)
            print(
                f"| {root.name} | {info.stage} | {info.path.stem} | {tick} | {arrays.position[before, SHOULDER]:.3f}"
                f" | {arrays.position[tick, SHOULDER]:.3f} | {arrays.velocity[tick, SHOULDER]:.3f}"
                f" | {torques[before]:.1f} | {torques[tick]:.1f} | {after} |"
            )


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main([Path(arg) for arg in sys.argv[1:]])
