"""A's own signals around the `grasp` checkpoint, where the tablecloth eval pauses B: its mean
shoulder torque in the 0.5 s after minus the 0.5 s before, and how far its shoulders move in
the 1 s after; per seed, in the experiment's SAI rollouts (B paused) and in the same rollouts
without the pause. Make the second set with the run's checkpoints (no --pause, the same seeds
and variation as the experiment's eval):

    E=tcp/127.0.0.1:7611; C=RUN_DIR/checkpoints
    sai-console sim --task tablecloth --lockstep --bus.listen $E --cameras.no-enabled &
    sai-console serve --lockstep --bus.connect $E --dataset NOPAUSE_DIR/dataset --port 8099 &
    sai-console policy --robot A --checkpoint $C/pi_A3.pt --name pi-A3 --lockstep --bus.connect $E &
    sai-console policy --robot B --checkpoint $C/pi_B2.pt --name pi-B2 --lockstep --bus.connect $E &
    sai-console eval --policy-a pi-A3 --policy-b pi-B2 --rollouts 10 --first-seed 1000 \
        --speed-spread 0.15 --max-delay-ticks 15 --lockstep --bus.connect $E

Then, from the repository root:

    .venv/bin/python docs/experiments/tablecloth-act-small/pause_cue.py RUN_DIR NOPAUSE_DIR
"""

import json
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from datastore.catalog import list_episodes
from server.eval.proposals import method_of
from server.protocol.layout import LEFT_ARM, RIGHT_ARM

SHOULDERS = [LEFT_ARM[1], RIGHT_ARM[1]]
TORQUE_SHOULDERS = [1, 7]  # layout.TORQUE_NAMES: left_shoulder, right_shoulder
METHOD = "pi_A3.pt + pi_B2.pt"
TOPICS = ["/events", "/robot/A/torques", "/robot/A/state"]


def signals(path: Path) -> tuple[float, float] | None:
    """(torque change at `grasp`, shoulder motion over the 1 s after it); None without `grasp`."""
    grasp = None
    torques: list[tuple[int, float]] = []
    shoulders: list[tuple[int, float]] = []
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(topics=TOPICS, log_time_order=True):
            data = json.loads(message.data)
            if channel.topic == "/events":
                if data["kind"] == "phase_checkpoint" and data["detail"]["name"] == "grasp" and grasp is None:
                    grasp = message.log_time
            elif channel.topic.endswith("torques"):
                torques.append((message.log_time, float(np.mean([data["torques"][i] for i in TORQUE_SHOULDERS]))))
            else:
                shoulders.append((message.log_time, float(np.mean([data["position"][i] for i in SHOULDERS]))))
    if grasp is None:
        return None
    t, torque = np.array(torques).T
    ts, shoulder = np.array(shoulders).T
    before = torque[(t >= grasp - 5e8) & (t < grasp)].mean()
    after = torque[(t >= grasp) & (t < grasp + 5e8)].mean()
    moved = shoulder[(ts >= grasp) & (ts < grasp + 1e9)]
    return float(after - before), float(moved[-1] - moved[0])


def by_seed(root: Path) -> dict[int, tuple[float, float] | None]:
    infos, _ = list_episodes(root / "dataset")
    chosen = [i for i in infos if i.stage == "eval" and method_of(i) == METHOD and int(i.meta["seed"]) < 1010]
    return {int(info.meta["seed"]): signals(info.path) for info in chosen}


def main(run: Path, no_pause: Path) -> None:
    paused, free = by_seed(run), by_seed(no_pause)
    print("| seed | torque change, B paused (N m) | not paused | A's shoulders over 1 s, B paused (rad) | not paused |")
    print("|---|---|---|---|---|")
    for seed in sorted(paused):
        with_pause, without = paused[seed], free.get(seed)
        if with_pause and without:
            cells = [f"{with_pause[0]:+.3f}", f"{without[0]:+.3f}", f"{with_pause[1]:+.3f}", f"{without[1]:+.3f}"]
            print(f"| {seed} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
