"""Can a corrector that is not told of B's pause see it? In each Stage-3 episode, the ticks where
A's base moves (over 0.03 m/s) while B's stands (under 0.01 m/s) with both holding the board, and
B's fastest arm joint then: the corrector calls B stalled only once its base and arms have been
still (arms under 0.02 rad/s) for 0.3 s. Run from the repository root with a run folder:

    .venv/bin/python docs/experiments/painting-act-seeds/carry-lag/untold_pause.py RUN_DIR
"""

import json
import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.protocol.layout import ARM_JOINTS, LEFT_ARM, LEFT_GRIPPER, RIGHT_ARM

HOLDING = 0.5
MOVING, STANDING = 0.03, 0.01  # m/s of base speed
STILL_JOINTS = 0.02  # rad/s: the corrector's stillness of the arms
ARMS = [*LEFT_ARM, *RIGHT_ARM]
assert len(ARMS) == 2 * len(ARM_JOINTS)


def main(root: Path) -> None:
    print(
        "| episode | pause (s) | known | ticks A moves, B stands | of them B's arms under 0.02 rad/s"
        " | B's fastest arm joint then, median (rad/s) |"
    )
    print("|---|---|---|---|---|---|")
    for info in list_episodes(root / "dataset")[0]:
        if info.stage != "stage3":
            continue
        pause = json.loads(info.meta["notes"])["pause"]
        episode = load_episode(info.path)
        a, b = episode.robots["A"], episode.robots["B"]
        n = min(len(a.velocity), len(b.velocity))
        both = (a.position[:n, LEFT_GRIPPER] > HOLDING) & (b.position[:n, LEFT_GRIPPER] > HOLDING)
        a_moves = np.hypot(a.velocity[:n, 0], a.velocity[:n, 1]) > MOVING
        b_stands = np.hypot(b.velocity[:n, 0], b.velocity[:n, 1]) < STANDING
        ticks = np.flatnonzero(both & a_moves & b_stands)
        arms = np.abs(b.velocity[ticks][:, ARMS]).max(axis=1) if len(ticks) else np.zeros(0)
        median = f"{np.median(arms):.3f}" if len(arms) else "-"
        still = int((arms < STILL_JOINTS).sum())
        print(f"| {info.index} | {pause['seconds']} | {pause.get('known', True)} | {len(ticks)} | {still} | {median} |")


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(Path(sys.argv[1]))
