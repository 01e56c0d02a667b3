"""Open-loop analysis helpers (policies/openloop.py): naming the checkpoints compared, finding labelled stops."""

from pathlib import Path

from policies.openloop import checkpoint_labels


def test_checkpoints_of_one_name_are_told_apart_by_as_much_of_their_run_folder_as_it_takes() -> None:
    paths = [
        Path("/runs/a/train-seed-0/checkpoints/pi_A1.pt"),
        Path("/runs/a/train-seed-0/checkpoints/pi_A3.pt"),
        Path("/runs/b/train-seed-0/checkpoints/pi_A3.pt"),
        Path("/runs/c/checkpoints/pi_B2.pt"),
    ]
    assert checkpoint_labels(paths) == ["pi_A1", "pi_A3 (a/train-seed-0)", "pi_A3 (b/train-seed-0)", "pi_B2"]
    assert checkpoint_labels(paths[:2]) == ["pi_A1", "pi_A3"]


def test_labelled_base_stops_are_the_supervised_base_stops_with_the_start_of_their_run(tmp_path: Path) -> None:
    """Stage 3, A's base corrected on ticks 2-4, 8-9 and 20; the labelled base speed is
    0.001 i x sqrt(2) m/s, a stop (under 0.02) up to tick 14: the stops are ticks 2-4 (a run from
    2) and 8-9 (from 8), not tick 20, nor the policy's own ticks."""
    from datastore.reader import DatasetReader, ReaderConfig
    from datastore.recorder import EpisodeMeta, Recorder
    from harness.datasets import base_only, record_robot
    from policies.openloop import labelled_base_stops

    recorder = Recorder(tmp_path)
    try:
        recorder.start_episode(EpisodeMeta(stage="stage3", task="painting", teleoperated="A", operator="Ada"))
        commands = {i: base_only() if i in (2, 3, 4, 8, 9, 20) else [False] * 17 for i in range(24)}
        record_robot(recorder, "A", 24, commands, action_step=0.001)
        recorder.stop_episode("success")
    finally:
        recorder.close()
    reader = DatasetReader(tmp_path, ReaderConfig(history=5, history_frames=3, chunk=4, robots=("A",), lead_in=False))
    stops = [(int(sample["tick"]), start) for sample, start in labelled_base_stops(reader)]
    assert stops == [(2, 2), (3, 2), (4, 2), (8, 8), (9, 8)]
