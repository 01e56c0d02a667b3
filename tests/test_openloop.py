"""Naming the checkpoints an open-loop analysis compares (policies/openloop.py)."""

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
