"""What do A's labels say at the placing pose? Over the ticks where a person drove A's grippers
(the recorded mask) with A's shoulder lift at the placing pose (at least -0.17 rad) and at rest
(under 0.05 rad/s), how many have the grippers still closed (at least 0.9) 0.5 s later, and how
many have them open (under 0.5), in each stage. ACT's L1 loss fits the median of what similar
inputs were labelled. Run from the repository root with one or more run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/letgo-at-rest/at_the_pose.py RUN_DIR...
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.protocol.layout import LEFT_ARM, LEFT_GRIPPER

SHOULDER = LEFT_ARM[1]
AT_POSE, AT_REST = -0.17, 0.05
CLOSED, OPEN = 0.9, 0.5
AHEAD = 25  # ticks: 0.5 s


def main(roots: list[Path]) -> None:
    print("| run | stage | driven ticks at the pose, at rest | closed 0.5 s later | open 0.5 s later | episodes |")
    print("|---|---|---|---|---|---|")
    for root in roots:
        infos, _ = list_episodes(root / "dataset")
        for stage in ("stage1", "stage3"):
            counts, episodes = np.zeros(3, dtype=int), 0
            for info in infos:
                if info.stage != stage:
                    continue
                arrays = load_episode(info.path, ("A",)).robots.get("A")
                if arrays is None:
                    continue
                later = np.clip(np.arange(len(arrays.action)) + AHEAD, None, len(arrays.action) - 1)
                driven = arrays.mask[:, LEFT_GRIPPER].astype(bool) & arrays.mask[later, LEFT_GRIPPER].astype(bool)
                pose = (arrays.position[:, SHOULDER] >= AT_POSE) & (np.abs(arrays.velocity[:, SHOULDER]) < AT_REST)
                chosen = driven & pose & (arrays.action[:, LEFT_GRIPPER] >= CLOSED)
                ahead = arrays.action[later[chosen], LEFT_GRIPPER]
                counts += [chosen.sum(), (ahead >= CLOSED).sum(), (ahead < OPEN).sum()]
                episodes += bool(chosen.any())
            print(f"| {root.name} | {stage} | {counts[0]} | {counts[1]} | {counts[2]} | {episodes} |")


if __name__ == "__main__":
    if len(sys.argv) < 2:
        sys.exit(__doc__)
    main([Path(arg) for arg in sys.argv[1:]])
