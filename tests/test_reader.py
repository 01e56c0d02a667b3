"""The training reader on a small synthetic recording, against values worked out by hand."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from datastore.loss_mask import own_run_ends, tick_weights
from datastore.reader import DatasetReader, ReaderConfig, log_offsets
from datastore.recorder import EpisodeMeta, Recorder
from harness.datasets import base_only, record_demo, record_robot
from server.protocol.layout import BASE, LEFT_ARM


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("reader")
    recorder = Recorder(root)
    try:
        # 1: stage 3, the operator corrects A's base on ticks 3 and 4; B runs a policy, with a
        # safety override on ticks 1 and 2 (driven by a person, but not a label).
        recorder.start_episode(EpisodeMeta(stage="stage3", task="painting", teleoperated="A", operator="Ada"))
        record_robot(recorder, "A", 8, {2: [False] * 17, 3: base_only(), 4: base_only(), 5: [False] * 17})
        record_robot(recorder, "B", 8, {1: [True] * 17, 2: [True] * 17}, overrides=frozenset({1, 2}))
        recorder.stop_episode("success")
        # 2: stage 1, B teleoperated for 5 ticks.
        recorder.start_episode(EpisodeMeta(stage="stage1", task="tablecloth", teleoperated="B", operator="Bo"))
        record_robot(recorder, "B", 5, {i: [True] * 17 for i in range(5)})
        recorder.stop_episode("success")
        # 3: stage 2, a failure.
        recorder.start_episode(EpisodeMeta(stage="stage2", task="painting", teleoperated="B"))
        record_robot(recorder, "B", 3, {i: [True] * 17 for i in range(3)})
        recorder.stop_episode("failure")
    finally:
        recorder.close()
    return root


def test_history_offsets_are_log_spaced_denser_near_now() -> None:
    assert log_offsets(30, 12).tolist() == [0, 1, 2, 3, 4, 5, 6, 8, 11, 15, 21, 29]
    assert log_offsets(5, 3).tolist() == [0, 1, 4]
    assert log_offsets(12, 12).tolist() == list(range(12))
    with pytest.raises(ValueError):
        log_offsets(3, 4)


CONFIG = ReaderConfig(history=5, history_frames=3, chunk=4, intervention_weight=3.0)


def find(reader: DatasetReader, episode: int, robot: str, tick: int) -> dict[str, np.ndarray]:
    for i in range(len(reader)):
        sample = reader.sample(i)
        if (int(sample["episode"]), str(sample["robot"]), int(sample["tick"])) == (episode, robot, tick):
            return sample
    raise AssertionError(f"no sample {episode}/{robot}/{tick}")


def test_where_names_each_samples_episode_and_tick_without_building_it(dataset: Path) -> None:
    reader = DatasetReader(dataset, CONFIG)
    assert len(reader) > 5
    assert [reader.where(i) for i in range(len(reader))] == [
        (int(reader.sample(i)["episode"]), int(reader.sample(i)["tick"])) for i in range(len(reader))
    ]


def test_an_intervention_sample_has_its_history_chunk_mask_and_weight(dataset: Path) -> None:
    reader = DatasetReader(dataset, ReaderConfig(**{**CONFIG.__dict__, "stages": ("stage3",)}))
    # Robot A, supervised while a correction lies ahead (ticks 0..4); robot B only by an override.
    assert sorted((str(reader.sample(i)["robot"]), int(reader.sample(i)["tick"])) for i in range(len(reader))) == [
        ("A", t) for t in range(5)
    ]
    s = find(reader, 1, "A", 3)
    # History ticks 3-4, 3-1, 3-0 = -1, 2, 3 (oldest first); tick -1 is before the start.
    assert s["history_valid"].tolist() == [False, True, True]
    np.testing.assert_allclose(s["state"][:, 0], [0, 2, 3])  # position held at tick 0 for the invalid one
    np.testing.assert_allclose(s["state"][:, 17], [10, 12, 13])  # velocity
    np.testing.assert_allclose(s["torques"][:, 0], [20, 22, 23])
    np.testing.assert_allclose(s["prev_actions"][:, 0], [0.0, 0.01, 0.02])  # ticks -2 (none), 1, 2
    np.testing.assert_allclose(s["target"][:, 5], [0.03, 0.04, 0.05, 0.06])
    expected_mask = np.zeros((4, 17), dtype=bool)
    expected_mask[:2, list(BASE)] = True  # ticks 3 and 4: base corrected; ticks 5, 6: nothing
    assert (s["loss_mask"] == expected_mask).all()
    assert s["weight"] == 3.0
    s = find(reader, 1, "A", 0)
    assert s["weight"] == 1.0 and s["loss_mask"][3, list(BASE)].all() and not s["loss_mask"][:3].any()


def test_an_intervention_longer_than_intervention_ticks_shares_their_weight(dataset: Path) -> None:
    """Episode 1's correction of A runs over ticks 3 and 4: with intervention_ticks 1 the two
    share the weight of one tick; with 2 or more each keeps the whole weight."""
    for ticks, each in ((1, 1.5), (2, 3.0), (0, 3.0)):
        config = ReaderConfig(**{**CONFIG.__dict__, "stages": ("stage3",), "intervention_ticks": ticks})
        reader = DatasetReader(dataset, config)
        assert [float(find(reader, 1, "A", t)["weight"]) for t in range(5)] == [1.0, 1.0, 1.0, each, each], ticks
    with pytest.raises(ValueError, match="intervention_ticks must be 0"):
        ReaderConfig(intervention_ticks=-1)
    weights = tick_weights(np.array([1, 1, 1, 1, 0, 1, 0, 1, 1], dtype=bool), 4.0, 2)
    np.testing.assert_allclose(weights, [2.0, 2.0, 2.0, 2.0, 1.0, 4.0, 1.0, 4.0, 4.0])


def test_without_lead_in_stage_3_learns_each_intervention_only_from_its_own_ticks(tmp_path: Path) -> None:
    """A's base corrected on ticks 2-3, its arms on tick 5 (K = 4). With lead-in, the policy's own
    ticks 0, 1 and 4 learn the labels their chunks reach; without, only ticks 2, 3 and 5 are
    samples, each learning its own intervention to its end, not the next one."""
    arms = [i in LEFT_ARM for i in range(17)]
    recorder = Recorder(tmp_path)
    try:
        recorder.start_episode(EpisodeMeta(stage="stage3", task="painting", teleoperated="A", operator="Ada"))
        record_robot(recorder, "A", 8, {2: base_only(), 3: base_only(), 4: [False] * 17, 5: arms, 6: [False] * 17})
        recorder.stop_episode("success")
    finally:
        recorder.close()
    with_lead_in = DatasetReader(tmp_path, ReaderConfig(**{**CONFIG.__dict__, "robots": ("A",)}))
    assert [with_lead_in.where(i)[1] for i in range(len(with_lead_in))] == [0, 1, 2, 3, 4, 5]
    assert find(with_lead_in, 1, "A", 0)["loss_mask"][2:, list(BASE)].all()
    assert find(with_lead_in, 1, "A", 2)["loss_mask"][3, list(LEFT_ARM)].all()  # tick 5, the next intervention
    own = DatasetReader(tmp_path, ReaderConfig(**{**CONFIG.__dict__, "robots": ("A",), "lead_in": False}))
    assert [own.where(i)[1] for i in range(len(own))] == [2, 3, 5]
    expected = np.zeros((4, 17), dtype=bool)
    expected[:2, list(BASE)] = True
    assert (find(own, 1, "A", 2)["loss_mask"] == expected).all()  # not tick 5's arms
    expected[1] = False
    assert (find(own, 1, "A", 3)["loss_mask"] == expected).all()  # tick 3 only
    np.testing.assert_array_equal(find(own, 1, "A", 3)["target"], find(with_lead_in, 1, "A", 3)["target"])
    assert find(own, 1, "A", 5)["loss_mask"][0, list(LEFT_ARM)].all() and find(own, 1, "A", 5)["weight"] == 3.0
    # Demonstrations are the same either way.
    demos = record_demo(tmp_path / "demo", ticks=6)
    for lead_in in (True, False):
        reader = DatasetReader(demos, ReaderConfig(**{**CONFIG.__dict__, "lead_in": lead_in}))
        assert len(reader) == 6 and reader.sample(2)["loss_mask"][:4].all()
    np.testing.assert_array_equal(own_run_ends(np.array([0, 1, 1, 0, 1], dtype=bool)), [0, 3, 3, 3, 5])


def test_approved_policy_ticks_of_a_successful_stage_3_episode_are_labels_at_their_weight(tmp_path: Path) -> None:
    """80 ticks of 20 ms (actions 0.005 i: within the base's limits), A's base corrected on ticks
    60-61, the policy's own everywhere else (K = 4). With approved_weight 0.5, the successful
    episode also supervises the policy's ticks, every dim, at 0.5, except the second (50 ticks)
    before the intervention; the failed one does not; at 0 nothing of the policy's is a label."""
    policy = {i: [False] * 17 for i in range(80)}
    recorder = Recorder(tmp_path)
    try:
        for outcome in ("success", "failure"):
            recorder.start_episode(EpisodeMeta(stage="stage3", task="painting", teleoperated="A", operator="Ada"))
            record_robot(recorder, "A", 80, {**policy, 60: base_only(), 61: base_only()}, action_step=0.005)
            recorder.stop_episode(outcome)
    finally:
        recorder.close()
    base = {**CONFIG.__dict__, "robots": ("A",), "lead_in": False}
    off = DatasetReader(tmp_path, ReaderConfig(**base))
    assert [off.where(i) for i in range(len(off))] == [(1, 60), (1, 61), (2, 60), (2, 61)]
    approved = DatasetReader(tmp_path, ReaderConfig(**{**base, "approved_weight": 0.5}))
    ticks = [*range(10), 60, 61, *range(62, 80)]
    assert [approved.where(i) for i in range(len(approved))] == [(1, t) for t in ticks] + [(2, 60), (2, 61)]
    first = find(approved, 1, "A", 0)
    assert first["loss_mask"].all() and first["weight"] == 0.5
    np.testing.assert_allclose(first["target"][:, 0], [0.0, 0.005, 0.01, 0.015])  # what the policy did
    assert find(approved, 1, "A", 9)["loss_mask"].any(axis=1).tolist() == [True, False, False, False]
    corrected = find(approved, 1, "A", 60)
    assert corrected["weight"] == 3.0 and corrected["loss_mask"][:2, list(BASE)].all()
    assert not corrected["loss_mask"][2:].any(), "its own intervention only, not the approved ticks after it"
    with_lead_in = DatasetReader(tmp_path, ReaderConfig(**{**base, "lead_in": True, "approved_weight": 0.5}))
    assert find(with_lead_in, 1, "A", 60)["loss_mask"][2:].all()  # ticks 62, 63: approved
    for weight in (-1.0, float("nan")):
        with pytest.raises(ValueError, match="approved_weight must be 0"):
            ReaderConfig(approved_weight=weight)


def test_a_demonstration_is_supervised_everywhere_and_zero_past_its_end(dataset: Path) -> None:
    reader = DatasetReader(dataset, ReaderConfig(**{**CONFIG.__dict__, "tasks": ("tablecloth",)}))
    assert len(reader) == 5
    s = find(reader, 2, "B", 3)
    np.testing.assert_allclose(s["target"][:, 0], [0.03, 0.04, 0.0, 0.0])  # the episode has 5 ticks
    assert s["loss_mask"][:2].all() and not s["loss_mask"][2:].any()
    assert s["weight"] == 1.0


def test_filters_and_the_torch_dataset(dataset: Path) -> None:
    assert {int(v) for v in DatasetReader(dataset, ReaderConfig(outcomes=("failure",))).arrays()["episode"]} == {3}
    assert {str(v) for v in DatasetReader(dataset, ReaderConfig(robots=("B",))).arrays()["robot"]} == {"B"}
    everything = DatasetReader(dataset, ReaderConfig(**{**CONFIG.__dict__, "supervised_only": False}))
    assert len(everything) == 8 + 8 + 5 + 3
    batch = everything.arrays()
    assert batch["target"].shape == (24, 4, 17) and batch["loss_mask"].dtype == bool

    from datastore.torch_dataset import EpisodeDataset

    torch_set = EpisodeDataset(dataset, CONFIG)
    assert len(torch_set) == len(DatasetReader(dataset, CONFIG))
    item = torch_set[0]
    assert item["target"].shape == (4, 17) and str(item["loss_mask"].dtype) == "torch.bool"
