"""When B first and last held the object, against A, per pipeline: the per-robot times the
`grasp` and `place` checkpoints' Phase Sync compares (in sync within 1 s). Reads the recorded
environment states of one stage's episodes. Run from the repository root:

    .venv/bin/python docs/experiments/tablecloth-act-small/hold_gap.py RUN_DIR [STAGE]
"""

import sys
from pathlib import Path

import msgspec
import numpy as np
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import list_episodes
from server.eval.checkpoints import OBJECT_PREFIX, SYNC_TOLERANCE_S
from server.eval.proposals import method_of
from server.protocol import messages as m


def hold_times(path: Path, prefix: str) -> dict[str, tuple[float, float]]:
    """Robot -> (first, last) time it held the object, in seconds from the first env state."""
    decoder = msgspec.json.Decoder(m.EnvState)
    held: dict[str, tuple[float, float]] = {}
    start = None
    with open(path, "rb") as stream:
        for _, _, message in make_reader(stream).iter_messages(topics=[ch.ENV_STATE.key()]):
            state = decoder.decode(message.data)
            start = state.header.stamp_ns if start is None else start
            now = (state.header.stamp_ns - start) / 1e9
            for grasp in state.grasps:
                if grasp.target.startswith(prefix):
                    robot = grasp.gripper.split("/")[0]
                    held[robot] = (held.get(robot, (now, now))[0], now)
    return held


def main(root: Path, stage: str) -> None:
    infos, _ = list_episodes(root / "dataset")
    gaps: dict[str, list[tuple[float, float]]] = {}
    tolerance = 1.0
    for info in infos:
        if info.stage != stage:
            continue
        held = hold_times(info.path, OBJECT_PREFIX[info.task])
        if "A" in held and "B" in held:
            first, last = (held["B"][i] - held["A"][i] for i in (0, 1))
            gaps.setdefault(method_of(info), []).append((first, last))
        tolerance = SYNC_TOLERANCE_S[info.task]
    columns = ["B's grasp after A's (s): median, range", "B's release after A's (s): median, range"]
    print(f"| Pipeline | Rollouts | {' | '.join(columns)} | released over 1 s apart |")
    print("|---|---|---|---|---|")
    for method, rows in gaps.items():
        first, last = np.array(rows).T
        cells = [f"{np.median(g):+.2f}, {g.min():+.2f} .. {g.max():+.2f}" for g in (first, last)]
        print(f"| {method} | {len(rows)} | {cells[0]} | {cells[1]} | {(np.abs(last) > tolerance).sum()} |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2] if len(sys.argv) > 2 else "eval")
