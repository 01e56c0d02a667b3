"""Each failed paired eval rollout of a fine-tuned A (pi_A3) at its timeout: how far each base
carried (y from its start, m), each robot's gripper command (1 closed, 0 open) and left shoulder
lift (rad; the placing pose, hands at the table, is -0.15), the board's height and who holds it.
Run from the repository root with run folders:

    .venv/bin/python docs/experiments/painting-act-seeds/stage3-holds/failed_endings.py RUN_DIR ...
"""

import sys
from pathlib import Path

import msgspec
from mcap.reader import make_reader

from datastore import channels as ch
from datastore.catalog import list_episodes
from datastore.episode_arrays import load_episode
from server.eval.checkpoints import OBJECT_PREFIX, holding_sides
from server.protocol import messages as m
from server.protocol.layout import LEFT_ARM, LEFT_GRIPPER, RIGHT_GRIPPER

SHOULDER = LEFT_ARM[1]
GRIPPERS = [LEFT_GRIPPER, RIGHT_GRIPPER]


def last_env(path: Path) -> m.EnvState:
    data = b""
    with open(path, "rb") as stream:
        for _schema, _channel, message in make_reader(stream).iter_messages(topics=[ch.ENV_STATE.key()]):
            data = message.data
    return msgspec.json.decode(data, type=m.EnvState)


def main(runs: list[Path]) -> None:
    columns = [f"{robot}'s {what}" for robot in "AB" for what in ("base y", "grippers", "shoulder")]
    print("| run | seed | " + " | ".join(columns) + " | board z (m) | held by |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for run in runs:
        infos = [i for i in list_episodes(run / "dataset")[0] if i.stage == "eval" and len(i.policies) == 2]
        for info in sorted(infos, key=lambda i: int(i.meta["seed"])):
            if Path(info.policies["A"]["checkpoint"]).name != "pi_A3.pt" or info.outcome == "success":
                continue
            episode = load_episode(info.path)
            cells = []
            for robot in "AB":
                arrays = episode.robots[robot]
                cells += [
                    f"{arrays.position[-1, 1] - arrays.position[0, 1]:.2f}",
                    f"{arrays.action[-1, GRIPPERS].min():.2f}",
                    f"{arrays.position[-1, SHOULDER]:.2f}",
                ]
            env = last_env(info.path)
            holders = sorted(holding_sides(env, OBJECT_PREFIX["painting"])) or ["nobody"]
            cells += [f"{env.object_pose[2]:.3f}", ", ".join(holders)]
            print(f"| {run.name} | {info.meta['seed']} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main([Path(arg) for arg in sys.argv[1:]])
