"""Success against a deployed policy's start delay: for every eval pipeline, its rollouts
grouped by how many control ticks late the policy on ROBOT started (the deployment variation
drawn from the seed, recorded with each episode). Run from the repository root:

    .venv/bin/python docs/experiments/tablecloth-act-small/start_delay.py RUN_DIR [ROBOT]
"""

import json
import sys
from pathlib import Path

from datastore.catalog import list_episodes
from server.eval.proposals import method_of

GROUPS = ((0, 4), (5, 7), (8, 15))  # start delay in ticks, both ends included


def main(root: Path, robot: str) -> None:
    infos, _ = list_episodes(root / "dataset")
    tallies: dict[str, dict[tuple[int, int], list[int]]] = {}
    for info in infos:
        variation = json.loads(info.meta.get("variation") or "{}")
        if info.stage != "eval" or robot not in variation:
            continue
        delay = int(variation[robot]["delay_ticks"])
        group = next(g for g in GROUPS if g[0] <= delay <= g[1])
        counts = tallies.setdefault(method_of(info), {g: [0, 0] for g in GROUPS})[group]
        counts[0] += info.outcome == "success"
        counts[1] += 1
    print("| Pipeline | " + " | ".join(f"{robot} {low}-{high} ticks late" for low, high in GROUPS) + " |")
    print("|---" * (len(GROUPS) + 1) + "|")
    for method, groups in sorted(tallies.items()):
        print(f"| {method} | " + " | ".join(f"{ok}/{n}" for ok, n in groups.values()) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "B")
