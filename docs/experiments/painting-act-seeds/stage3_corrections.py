"""Where the corrector drove robot A in each seed's Stage 3 (pi_A3's only Stage-3 labels): per
action group, the corrected ticks before and after 3.6 s (the end of the Stage-1 demonstrations'
reach and grasp), beside all of A's Stage-3 ticks. Run from the repository root with the seeds'
run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/stage3_corrections.py RUN_DIR/train-seed-0 ...
"""

import sys
from pathlib import Path

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.protocol.layout import GROUP_NAMES, GROUPS

GRASP_END_S = 3.6


def main(runs: list[Path]) -> None:
    print(
        "| run | Stage-3 ticks of A | "
        + " | ".join(f"{g} (before / after {GRASP_END_S} s)" for g in GROUP_NAMES)
        + " |"
    )
    print("|---|---|" + "---|" * len(GROUP_NAMES))
    for run in runs:
        ticks = 0
        before = dict.fromkeys(GROUP_NAMES, 0)
        after = dict.fromkeys(GROUP_NAMES, 0)
        for info in list_episodes(run / "dataset")[0]:
            if info.stage != "stage3":
                continue
            a = load_episode(info.path).robots["A"]
            ticks += len(a.action)
            early = (a.stamp_ns - a.stamp_ns[0]) / 1e9 < GRASP_END_S
            for group in GROUP_NAMES:
                dims = list(GROUPS[group])
                corrected = a.mask[:, dims].any(axis=1) & ~a.override
                before[group] += int((corrected & early).sum())
                after[group] += int((corrected & ~early).sum())
        cells = " | ".join(f"{before[g]} / {after[g]}" for g in GROUP_NAMES)
        print(f"| {run.name} | {ticks} | {cells} |")


if __name__ == "__main__":
    main([Path(arg) for arg in sys.argv[1:]])
