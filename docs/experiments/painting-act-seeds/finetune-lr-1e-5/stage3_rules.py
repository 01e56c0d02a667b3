"""Which corrector rules fired in each seed's Stage 3 (from the episodes' end notes, "corrections:
rule@tick, ..."), how many ticks of A the corrections took, and the longest interventions (runs
of corrected ticks: a correction that grows into another rule is one intervention). Run from the
repository root with the seeds' run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/finetune-lr-1e-5/stage3_rules.py RUN_DIR/train-seed-0 ...
"""

import sys
from collections import Counter
from pathlib import Path

import numpy as np

from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode

RULES = ("partner_stalled", "at_table_edge", "tilt", "lift_alone", "lower_alone", "release_early", "held_alone")


def rules_of(notes: str) -> list[str]:
    """The rules named in an end note: "5/5 checkpoints; corrections: lift_alone@203, ..."."""
    listed = notes.partition("corrections: ")[2]
    return [] if listed in ("", "none") else [item.split("@")[0] for item in listed.split(", ")]


def main(runs: list[Path]) -> None:
    print(
        "| run | episodes (failed) | corrected ticks of A | longest interventions (ticks) | " + " | ".join(RULES) + " |"
    )
    print("|---|---|---|---|" + "---|" * len(RULES))
    for run in runs:
        rules: Counter[str] = Counter()
        episodes = failed = corrected = 0
        lengths: list[int] = []
        for info in list_episodes(run / "dataset")[0]:
            if info.stage != "stage3":
                continue
            episodes += 1
            failed += info.outcome != "success"
            rules.update(rules_of(info.end.get("notes", "")))
            a = load_episode(info.path).robots["A"]
            ticks = (a.mask.any(axis=1) & ~a.override).astype(int)
            corrected += int(ticks.sum())
            edges = np.diff(np.concatenate([[0], ticks, [0]]))
            lengths += (np.flatnonzero(edges == -1) - np.flatnonzero(edges == 1)).tolist()
        unknown = set(rules) - set(RULES)
        assert not unknown, f"rules this table does not list: {unknown}"
        cells = " | ".join(str(rules[r]) for r in RULES)
        longest = ", ".join(map(str, sorted(lengths, reverse=True)[:5]))
        print(f"| {run.name} | {episodes} ({failed}) | {corrected} | {longest} | {cells} |")


if __name__ == "__main__":
    main([Path(arg) for arg in sys.argv[1:]])
