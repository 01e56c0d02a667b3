"""What pi_A3's Stage-3 labels teach robot A's base. pi_A3 is supervised only where the corrector
drove (the recorded mask): its own rollout ticks carry no label. For every tick of the run's
Stage-3 episodes where A's base dims (0-2) were corrected, the base command the corrector gave
(carrying: |vy| over 0.05 m/s; still: under 0.01 m/s) beside what robot B's base did on that
tick (measured |v| over 0.05 m/s: moving), and the share of pi_A3's supervised base ticks, and
of their loss weight, those make with the Stage-1 demonstrations of A. Run from the repository
root, with the run folder of this experiment:

    .venv/bin/python docs/experiments/painting-act-stage3x10/stage3_labels.py RUN_DIR [WEIGHT]

WEIGHT is the run's intervention weight (default 5, the preset's).
"""

import sys
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode

BASE_VY = 1
STILL, CARRYING = 0.01, 0.05  # m/s


def main(root: Path, weight: float) -> None:
    infos = [i for i in list_episodes(root / "dataset")[0] if i.stage in ("stage1", "stage3")]
    counts = {"A still, B moving": 0, "A still, B still": 0, "A carrying": 0, "A slow": 0}
    stage1_base = 0
    episodes_with = 0
    for info in infos:
        if info.stage == "stage1" and (info.teleoperated != "A" or info.outcome != "success"):
            continue  # pi_A3 reads A's successful demonstrations, as pi_A1 does
        episode = load_episode(info.path)
        a = episode.robots["A"]
        corrected = a.mask[:, :3].all(axis=1) & ~a.override
        if info.stage == "stage1":
            stage1_base += int(corrected.sum())
            continue
        b = episode.robots["B"]
        # B's state on each of A's ticks: the newest at or before it.
        at = np.clip(np.searchsorted(b.stamp_ns, a.stamp_ns, side="right") - 1, 0, None)
        b_moving = np.hypot(b.velocity[at, 0], b.velocity[at, 1]) > CARRYING
        command = np.abs(a.action[:, BASE_VY])
        episodes_with += bool(corrected.any())
        counts["A still, B moving"] += int((corrected & (command < STILL) & b_moving).sum())
        counts["A still, B still"] += int((corrected & (command < STILL) & ~b_moving).sum())
        counts["A carrying"] += int((corrected & (command > CARRYING)).sum())
        counts["A slow"] += int((corrected & (command >= STILL) & (command <= CARRYING)).sum())
    stage3_base = sum(counts.values())
    print(f"Stage-3 episodes with a base correction of A: {episodes_with}")
    print(f"A's supervised base ticks: Stage 1 {stage1_base}, Stage 3 {stage3_base} (weight {weight:g})")
    total_weight = stage1_base + weight * stage3_base
    print("| Stage-3 base label | Ticks | Of Stage 3 | Of the base loss weight |")
    print("|---|---|---|---|")
    for name, n in counts.items():
        share = n / stage3_base if stage3_base else 0.0
        print(f"| {name} | {n} | {100 * share:.1f}% | {100 * weight * n / total_weight:.1f}% |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), float(sys.argv[2]) if len(sys.argv) > 2 else 5.0)
