"""The policy backbones (ACT-style, diffusion): masks and weights in the loss, the diffusion
recipe, and each overfitting a tiny recorded dataset; `sai-console train`."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from datastore.reader import DatasetReader, ReaderConfig
from harness.datasets import record_demo
from harness.processes import read_log, spawn_cli
from policies.act import ActConfig, ActPolicyModel, action_error
from policies.checkpoint_policy import CheckpointPolicy
from policies.diffusion import DiffusionConfig, DiffusionPolicyModel, squared_cosine_alphas_cumprod
from policies.distributed import weights_digest
from policies.encoders import MinMaxNormalizer, Normalizer, masked_mean
from policies.history import HistoryBuffer
from policies.interface import Observation
from policies.openloop import predicted_chunk, reader_for
from policies.training import TrainConfig, heldout_by_stage, heldout_episodes, heldout_loss, load_model, train
from server.protocol.layout import BASE

K = 10


def fake_batch(b: int, f: int = 12, k: int = K) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "state": torch.randn(b, f, 34, generator=g),
        "torques": torch.randn(b, f, 12, generator=g),
        "prev_actions": torch.randn(b, f, 17, generator=g),
        "history_valid": torch.ones(b, f, dtype=torch.bool),
        "target": torch.randn(b, k, 17, generator=g),
        "loss_mask": torch.ones(b, k, 17, dtype=torch.bool),
        "weight": torch.ones(b),
    }


def test_masked_dims_get_exactly_zero_gradient() -> None:
    model = ActPolicyModel(ActConfig(chunk=K, use_cvae=False))
    batch = fake_batch(4)
    batch["loss_mask"][:, :, list(BASE)] = False  # the operator corrected only the arms
    prediction, _ = model(batch)
    prediction.retain_grad()
    error = action_error(prediction, batch["target"], model.config.base_loss)
    masked_mean(error, batch["loss_mask"], batch["weight"]).backward()
    assert prediction.grad is not None
    assert (prediction.grad[:, :, list(BASE)] == 0).all(), "a masked dim got gradient"
    assert (prediction.grad[:, :, 3:] != 0).all()


def test_the_ablations_drop_the_history_token_or_the_cascade() -> None:
    """The paper's Table 2 variants: without the history token only the newest slot matters;
    the flat head predicts all 17 dims at once, with no base head for the arms to read."""
    batch = fake_batch(3)
    older = {**batch, "state": batch["state"].clone()}
    older["state"][:, :-1] += 1.0  # every slot but the newest changed
    for history_token in (True, False):
        torch.manual_seed(0)
        model = ActPolicyModel(ActConfig(chunk=K, use_cvae=False, history_token=history_token)).eval()
        same = torch.allclose(model(batch)[0], model(older)[0])
        assert same == (not history_token), "the history token carries the older slots, and only it"
    flat = ActPolicyModel(ActConfig(chunk=K, use_cvae=False, cascaded_head=False))
    assert flat(batch)[0].shape == (3, K, 17)
    assert not hasattr(flat, "base_head") and not hasattr(flat, "arm_head")
    with pytest.raises(ValueError, match="ACT ablations"):
        TrainConfig(dataset=Path("d"), out=Path("o"), backbone="diffusion", cascaded_head=False).model_config()


def test_intervention_weights_scale_each_samples_share_of_the_loss() -> None:
    prediction = torch.zeros(2, 1, 17)
    target = torch.zeros(2, 1, 17)
    target[0] = 1.0  # sample 0 is off by 1 on every dim, sample 1 is exact
    mask = torch.ones(2, 1, 17, dtype=torch.bool)
    error = action_error(prediction, target, "l1")
    assert float(masked_mean(error, mask, torch.tensor([1.0, 1.0]))) == pytest.approx(0.5)
    assert float(masked_mean(error, mask, torch.tensor([3.0, 1.0]))) == pytest.approx(0.75)
    mask[0, 0, :9] = False  # 8 of sample 0's dims supervised, all 17 of sample 1's
    assert float(masked_mean(error, mask, torch.tensor([3.0, 1.0]))) == pytest.approx(24 / (24 + 17))


def test_the_base_dims_lose_half_the_squared_error_and_the_arm_dims_l1() -> None:
    prediction = torch.zeros(1, 1, 17)
    target = torch.full((1, 1, 17), 2.0)
    error = action_error(prediction, target, "l2")
    assert error[0, 0, list(BASE)].tolist() == [2.0, 2.0, 2.0]  # 0.5 * 2^2
    assert error[0, 0, 3:].tolist() == [2.0] * 14


def test_a_base_motion_in_a_few_percent_of_the_samples_is_learned() -> None:
    """The tablecloth finding: the base moves in ~6% of the samples and is still otherwise.
    Under L1 that point mass at zero pins the base output at zero; the default base loss learns
    to move where the inputs say so (here a state flag in 1 of 16 samples; with base_loss="l1" the
    moving samples' vx stays at -0.001)."""
    torch.manual_seed(0)
    model = ActPolicyModel(ActConfig(chunk=K, use_cvae=False, dropout=0.0))
    data = fake_batch(128)
    moving = torch.arange(128) % 16 == 0
    data["state"][:, :, 17] = torch.where(moving, 3.0, 0.0)[:, None]  # the base's measured vx
    data["target"][:, :, list(BASE)] = 0.0
    data["target"][moving, :, 0] = -0.06  # backing away, as the tablecloth demonstrator does
    model.fit_normalization(data)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for _ in range(150):
        loss, _ = model.loss(data)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    vx = model.predict_actions(data)[:, :, 0]
    assert float(vx[moving].mean()) < -0.045, "the rare base motion was learned"
    assert float(vx[~moving].abs().mean()) < 0.01, "and the still samples stay still"


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return record_demo(tmp_path_factory.mktemp("tiny"), ticks=50, episodes=2)  # actions 0 .. 0.49


def test_a_small_act_model_overfits_a_tiny_recorded_dataset(tiny_dataset: Path, tmp_path: Path) -> None:
    started = time.perf_counter()
    result = train(
        TrainConfig(dataset=tiny_dataset, out=tmp_path / "a1.pt", robot="A", chunk=K, steps=300, lr=1e-3),
        progress=False,
    )
    print(f"trained {result.samples} samples in {time.perf_counter() - started:.1f} s")
    first, last = np.mean(result.losses[:10]), np.mean(result.losses[-10:])
    assert last < 0.15 * first, f"loss only fell from {first:.3f} to {last:.3f}"
    model, record = load_model(result.path)
    assert record["robot"] == "A" and len(record["manifest"]) == 2
    assert all(len(entry["sha256"]) == 64 for entry in record["manifest"])
    assert model.config.history_start == "held"  # tick 25 has slots before the start: both read them so
    sample = reader_for(model, tiny_dataset).sample(25)  # read as the model was trained to read it
    predicted = predicted_chunk(model, sample)
    error = np.abs(predicted - sample["target"])[sample["loss_mask"]].mean()
    assert error < 0.03, f"predicted actions are off by {error:.3f} (targets span 0 .. 0.49)"

    # Behind the Policy interface, fed by the live history, the checkpoint predicts the same.
    policy = CheckpointPolicy(result.path)
    live = HistoryBuffer(start=policy.history_start)
    for tick in range(26):
        live.push(
            tick, np.full(17, float(tick)), np.full(17, 10.0 + tick), np.full(17, 0.01 * tick), np.full(12, 20.0 + tick)
        )
    assert len(policy.sha256) == 64
    np.testing.assert_allclose(policy.predict(live.observation()), predicted, atol=1e-5)


def test_the_heldout_episodes_are_chosen_within_each_stage() -> None:
    """Ten demonstrations and three interventions: one demonstration is held out and every
    intervention is trained on; a single stage is split as before, by the same seed."""
    stage_of = {**{i: "stage1" for i in range(1, 11)}, **{i: "stage3" for i in range(31, 34)}}
    held = heldout_by_stage(stage_of, 0.1, seed=0)
    assert len(held) == 1 and stage_of[held[0]] == "stage1"
    assert heldout_by_stage({i: "stage1" for i in range(1, 11)}, 0.1, 0) == heldout_episodes([*range(1, 11)], 0.1, 0)
    assert len(heldout_by_stage({**stage_of, **{i: "stage3" for i in range(31, 51)}}, 0.1, 0)) == 3


def test_sai_console_train_writes_a_checkpoint_and_refuses_an_empty_selection(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    out = tmp_path / "cli.pt"
    log_path = str(tmp_path / "train.log")
    args = ["train", "--dataset", str(tiny_dataset), "--out", str(out), "--chunk", "10", "--steps", "20"]
    assert spawn_cli([*args, "--val-fraction", "0.5"], log_path).wait(timeout=300) == 0, read_log(log_path)
    log = read_log(log_path)
    assert "train: wrote" in log and out.is_file()
    # Progress in a log file, as a background run writes it: 20 steps, a line every step.
    lines = re.findall(r"train: step (\d+)/20 loss ([\d.]+) held-out ([\d.]+) \| \d+ s, ~\d+ s left", log)
    assert [int(step) for step, _, _ in lines] == [*range(1, 21)], log
    record = load_model(out)[1]
    assert record["train"]["steps"] == 20
    splits = sorted(entry["split"] for entry in record["manifest"])
    assert splits == ["heldout", "train"], "one of the two episodes held out"
    history = record["loss_history"]
    assert [h["step"] for h in history] == [*range(1, 21)]
    assert [f"{h['heldout_loss']:.4f}" for h in history] == [held for _, _, held in lines]
    assert f"final loss {history[-1]['loss']:.4f}, held-out {history[-1]['heldout_loss']:.4f}" in log
    refused = spawn_cli([*args, "--stages", "stage3"], log_path)
    assert refused.wait(timeout=300) != 0
    assert "no supervised samples of robot A in stages stage3" in read_log(log_path)
    assert "Traceback" not in read_log(log_path)


def test_early_stopping_keeps_the_weights_of_the_best_heldout_report(tiny_dataset: Path, tmp_path: Path) -> None:
    """Two episodes, one held out: a model that overfits the other one stops improving on it."""
    out = tmp_path / "early.pt"
    log_path = str(tmp_path / "early.log")
    args = ["train", "--dataset", str(tiny_dataset), "--out", str(out), "--chunk", "10", "--val-fraction", "0.5"]
    args += ["--steps", "3000", "--lr", "3e-3", "--report-every", "10", "--patience", "3"]
    assert spawn_cli(args, log_path).wait(timeout=300) == 0, read_log(log_path)
    model, record = load_model(out)
    history = record["loss_history"]
    best = min(history, key=lambda h: h["heldout_loss"])
    assert record["steps_run"] < 3000, "it stopped early"
    assert record["steps_run"] == history[-1]["step"] == best["step"] + 30, "three reports after its best"
    assert record["best_step"] == best["step"]
    # The checkpoint holds the best report's weights: its held-out loss is that report's.
    reader = reader_for(model, tiny_dataset)
    heldout = [e["index"] for e in record["manifest"] if e["split"] == "heldout"]
    data = {k: torch.from_numpy(v) for k, v in reader.arrays(images=True).items() if k != "robot"}
    keep = torch.isin(data["episode"], torch.tensor(heldout, dtype=data["episode"].dtype))
    loss = heldout_loss(model, data, torch.nonzero(keep).squeeze(1), 32)  # as training scores it
    assert loss == pytest.approx(best["heldout_loss"], rel=1e-5)
    assert loss < history[-1]["heldout_loss"], "not the last report's weights"
    log = read_log(log_path)
    assert f"ran {record['steps_run']} of 3000 steps; kept step {best['step']}" in log
    refused = spawn_cli([*args[:-6], "--val-fraction", "0", "--patience", "3"], log_path)
    assert refused.wait(timeout=300) != 0
    assert "patience needs held-out episodes" in read_log(log_path) and "Traceback" not in read_log(log_path)


def test_sai_console_train_runs_data_parallel_under_torchrun(tiny_dataset: Path, tmp_path: Path) -> None:
    """Two CPU workers (gloo), each drawing its own batches: the averaged gradients keep their
    weights equal, and those weights are not what one worker alone would have learned."""
    args = ["train", "--dataset", str(tiny_dataset), "--chunk", "10", "--steps", "30", "--lr", "1e-3"]
    log_path = str(tmp_path / "ddp.log")
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    with open(log_path, "wb") as log:
        command = [*torchrun, "-m", "server.cli", *args, "--out", str(tmp_path / "ddp.pt")]
        assert subprocess.run(command, stdout=log, stderr=subprocess.STDOUT, timeout=300).returncode == 0, read_log(
            log_path
        )
    text = read_log(log_path)
    digests = dict(re.findall(r"train: worker (\d) of 2: weights ([0-9a-f]{16})", text))
    assert sorted(digests) == ["0", "1"] and digests["0"] == digests["1"], text
    assert len(re.findall(r"^train: wrote", text, re.MULTILINE)) == 1, "only the main worker writes and reports"
    model, record = load_model(tmp_path / "ddp.pt")
    assert record["workers"] == 2 and weights_digest(model) == digests["0"]
    alone = spawn_cli([*args, "--out", str(tmp_path / "alone.pt")], str(tmp_path / "alone.log"))
    assert alone.wait(timeout=300) == 0, read_log(str(tmp_path / "alone.log"))
    assert weights_digest(load_model(tmp_path / "alone.pt")[0]) != digests["0"], "worker 1's gradients counted"


def test_the_diffusion_recipe_squared_cosine_schedule_and_ten_ddim_steps() -> None:
    alpha_bar = squared_cosine_alphas_cumprod(100)
    assert alpha_bar.shape == (100,) and alpha_bar[0] > 0.999 and alpha_bar[-1] < 1e-3
    assert (alpha_bar[1:] < alpha_bar[:-1]).all()
    model = DiffusionPolicyModel(DiffusionConfig(chunk=K))
    calls: list[int] = []
    denoise = model.denoise

    def counting(noisy: torch.Tensor, t: torch.Tensor, condition: torch.Tensor) -> torch.Tensor:
        calls.append(int(t[0]))
        return denoise(noisy, t, condition)

    model.denoise = counting  # type: ignore[method-assign]
    actions = model.predict_actions(fake_batch(2))
    assert calls == [99, 88, 77, 66, 55, 44, 33, 22, 11, 0], "10 DDIM steps from the last training step to 0"
    # Min-max normalized to [-1, 1]: the clean sample is clamped there, so actions stay in range.
    assert actions.shape == (2, K, 17) and bool(((actions >= -1 - 1e-6) & (actions <= 1 + 1e-6)).all())


def test_a_small_diffusion_model_overfits_a_tiny_recorded_dataset(tiny_dataset: Path, tmp_path: Path) -> None:
    config = TrainConfig(dataset=tiny_dataset, out=tmp_path / "d.pt", chunk=K, steps=400, lr=1e-3, backbone="diffusion")
    result = train(config, progress=False)
    first, last = np.mean(result.losses[:10]), np.mean(result.losses[-10:])
    assert last < 0.05 * first, f"loss only fell from {first:.4f} to {last:.4f}"
    policy = CheckpointPolicy(result.path)
    assert policy.record["backbone"] == "diffusion"
    reader = DatasetReader(tiny_dataset, ReaderConfig(chunk=K, history_start=policy.history_start))
    for index in (5, 25, 45):
        sample = reader.sample(index)
        batch = {k: torch.from_numpy(np.asarray(v))[None] for k, v in sample.items() if k != "robot"}
        predicted = policy.model.predict_actions(batch, generator=torch.Generator().manual_seed(0))[0].numpy()
        error = np.abs(predicted - sample["target"])[sample["loss_mask"]].mean()
        assert error < 0.03, f"sample {index}: predicted actions are off by {error:.3f}"
    # Deployed, its sampling noise comes from the deployment's seed: a rollout repeats whatever the
    # node ran before it, and another seed samples other noise.
    sample = reader.sample(25)
    observation = Observation(
        int(sample["tick"]), sample["state"], sample["torques"], sample["prev_actions"], sample["history_valid"]
    )
    policy.reset(7)
    first_chunks = [policy.predict(observation) for _ in range(2)]
    assert not np.array_equal(first_chunks[0], first_chunks[1]), "each prediction draws new noise"
    policy.reset(3)
    other = policy.predict(observation)
    policy.reset(7)
    assert all(np.array_equal(policy.predict(observation), chunk) for chunk in first_chunks)
    assert not np.array_equal(other, first_chunks[0])


def test_a_frozen_pretrained_backbone_loads_from_a_local_file_and_never_trains(tmp_path: Path) -> None:
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 8, 3, stride=4), torch.nn.ReLU())
    path = tmp_path / "backbone.pt2"
    n, h, w = torch.export.Dim("n"), torch.export.Dim("h", min=16, max=2048), torch.export.Dim("w", min=16, max=2048)
    program = torch.export.export(net, (torch.zeros(2, 3, 64, 64),), dynamic_shapes=({0: n, 2: h, 3: w},))
    torch.export.save(program, str(path))
    config = ActConfig(chunk=K, cameras=("top",), backbone=str(path), use_cvae=False, image_downsample=1)
    model = ActPolicyModel(config)  # a pretrained backbone sees the images at the size it was made for
    backbone = model.encoder_history.backbone
    assert backbone is not None and backbone.channels == 8
    assert not any(p.requires_grad for p in backbone.parameters()), "a pretrained backbone stays frozen"
    batch = fake_batch(2)
    batch["image_top"] = torch.randint(0, 255, (2, 12, 48, 64, 3), dtype=torch.uint8)
    prediction, _ = model(batch)
    prediction.sum().backward()
    assert all(p.grad is None for p in backbone.parameters())
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        ActPolicyModel(ActConfig(chunk=K, cameras=("top",), backbone=str(tmp_path / "missing.pt2")))
    (tmp_path / "junk.pt2").write_bytes(b"not a program")
    with pytest.raises(ValueError, match=r"not a torch\.export program"):
        ActPolicyModel(ActConfig(chunk=K, cameras=("top",), backbone=str(tmp_path / "junk.pt2")))


def test_each_run_of_equal_history_frames_goes_through_the_backbone_once_downsampled() -> None:
    """A 10 Hz camera under 50 Hz history slots repeats frames: the backbone sees each distinct
    frame once, average-pooled by image_downsample, and every slot gets exactly the features the
    backbone gives its own frame."""
    model = ActPolicyModel(ActConfig(chunk=K, cameras=("top",), image_downsample=2, use_cvae=False))
    encoder = model.encoder_history
    assert encoder.backbone is not None
    g = torch.Generator().manual_seed(1)
    frames = torch.randint(0, 255, (2, 4, 48, 64, 3), dtype=torch.uint8, generator=g)
    runs = [[0, 0, 1, 1, 1, 2, 3, 3], [0, 1, 1, 2, 2, 2, 2, 3]]  # each sample's frame per slot
    images = torch.stack([frames[i, run] for i, run in enumerate(runs)])
    seen: list[tuple[int, ...]] = []
    encoder.backbone.register_forward_hook(lambda _m, inputs, _o: seen.append(tuple(inputs[0].shape)))
    batch = fake_batch(2, f=8)
    batch["image_top"] = images
    with torch.no_grad():
        maps = encoder._frame_maps(encoder.backbone, images)
        each = encoder.backbone(
            torch.nn.functional.avg_pool2d(images.flatten(0, 1).float().div(255).permute(0, 3, 1, 2), 2)
        )
    assert seen[0] == (8, 3, 24, 32), "4 distinct frames per sample, each at half size"
    torch.testing.assert_close(maps, each.view(2, 8, *each.shape[1:]))
    assert ActConfig().image_downsample == 4 and ActConfig.preset("paper").image_downsample == 1
    assert DiffusionConfig.preset("paper").image_downsample == 1
    with pytest.raises(ValueError, match="image_downsample must be 1"):
        ActPolicyModel(ActConfig(chunk=K, cameras=("top",), image_downsample=0))


def test_a_checkpoint_from_before_image_downsampling_keeps_full_images_and_so_does_its_fine_tune(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    new = train(TrainConfig(dataset=tiny_dataset, out=tmp_path / "new.pt", chunk=K, steps=2), progress=False)
    assert load_model(new.path)[1]["model"]["image_downsample"] == 4
    record = torch.load(new.path, map_location="cpu", weights_only=False)
    del record["model"]["image_downsample"]
    torch.save(record, tmp_path / "old.pt")
    assert load_model(tmp_path / "old.pt")[1]["model"]["image_downsample"] == 1
    tuned = train(
        TrainConfig(dataset=tiny_dataset, out=tmp_path / "tuned.pt", chunk=K, steps=2, init=tmp_path / "old.pt"),
        progress=False,
    )
    assert load_model(tuned.path)[1]["model"]["image_downsample"] == 1
    with pytest.raises(ValueError, match="not the act model"):
        train(
            TrainConfig(
                dataset=tiny_dataset, out=tmp_path / "x.pt", chunk=K, steps=1, init=new.path, image_downsample=1
            )
        )


def test_fine_tuning_starts_from_the_given_checkpoint_and_refuses_another_model(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """pi_A(3) is fine-tuned from pi_A(1): `init` loads its weights and normalization, so the
    first steps already have the trained model's loss, and the checkpoint names where it began."""
    base = train(TrainConfig(dataset=tiny_dataset, out=tmp_path / "a1.pt", chunk=K, steps=300, lr=1e-3), progress=False)
    tuned = train(
        TrainConfig(dataset=tiny_dataset, out=tmp_path / "a3.pt", chunk=K, steps=20, lr=1e-4, init=base.path),
        progress=False,
    )
    fresh = train(TrainConfig(dataset=tiny_dataset, out=tmp_path / "f.pt", chunk=K, steps=20, lr=1e-4), progress=False)
    trained_loss = np.mean(base.losses[-10:])
    assert np.mean(tuned.losses[:5]) < 2 * trained_loss < np.mean(fresh.losses[:5])
    _, record = load_model(tuned.path)
    assert record["init"]["path"] == str(base.path) and len(record["init"]["sha256"]) == 64
    assert not (tmp_path / "a3.pt.partial").exists()
    with pytest.raises(ValueError, match="not the act model"):
        train(TrainConfig(dataset=tiny_dataset, out=tmp_path / "x.pt", chunk=2 * K, steps=1, init=base.path))
    with pytest.raises(ValueError, match="a policy for robot A, not B"):
        train(TrainConfig(dataset=tiny_dataset, out=tmp_path / "x.pt", robot="B", chunk=K, steps=1, init=base.path))


def test_a_checkpoint_from_before_held_starts_keeps_reading_its_history_as_invalid(
    tiny_dataset: Path, tmp_path: Path
) -> None:
    """New checkpoints read the history before an episode's start as held; one made before the
    field existed was trained on invalid starts, is deployed with them, and a fine-tune from it
    keeps them (its weights learned that input)."""
    new = train(TrainConfig(dataset=tiny_dataset, out=tmp_path / "new.pt", chunk=K, steps=2), progress=False)
    assert CheckpointPolicy(new.path).history_start == "held"
    record = torch.load(new.path, map_location="cpu", weights_only=False)
    del record["model"]["history_start"]
    torch.save(record, tmp_path / "old.pt")
    assert CheckpointPolicy(tmp_path / "old.pt").history_start == "invalid"
    tuned = train(
        TrainConfig(dataset=tiny_dataset, out=tmp_path / "tuned.pt", chunk=K, steps=2, init=tmp_path / "old.pt"),
        progress=False,
    )
    assert load_model(tuned.path)[1]["model"]["history_start"] == "invalid"
    with pytest.raises(ValueError, match="not the act model"):
        train(
            TrainConfig(
                dataset=tiny_dataset, out=tmp_path / "x.pt", chunk=K, steps=1, init=new.path, history_start="invalid"
            )
        )
    with pytest.raises(ValueError, match="unknown history start"):
        ReaderConfig(history_start="soon")  # type: ignore[arg-type]


@pytest.mark.parametrize("kind", [Normalizer, MinMaxNormalizer])
def test_a_dim_that_barely_varies_in_training_is_not_amplified_at_deployment(kind: type) -> None:
    """The painting's Stage-1 base never moves sideways (x std 0.0006 m). Deployed against a
    partner that pulls, A's base drifts 1.7 cm: that must stay a small input, not 17 sigmas."""
    torch.manual_seed(0)
    scale = torch.tensor([0.0006, 0.1, 1.0])
    values = torch.randn(4000, 3) * scale
    normalizer = kind(3)
    normalizer.fit(values)
    centre = normalizer(torch.zeros(1, 3))
    drifted = normalizer(torch.tensor([[0.017, 0.0, 0.0]]))
    assert float((drifted - centre)[0, 0].abs()) < 2.0, "1.7 cm is under 2 sigmas (the ACT recipe's 1e-2 floor)"
    varied = normalizer(torch.tensor([[0.0, 0.1, 1.0]])) - centre
    assert float(varied[0, 1]) > 0.2 and float(varied[0, 2]) > 0.2, "dims that vary keep their own scale"
    restored = normalizer.inverse(normalizer(values[:5]))
    assert torch.allclose(restored, values[:5], atol=1e-5)


class _RunsCode:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ['SAI_TEST_MARK']}",))


def test_a_checkpoint_that_would_run_code_when_loaded_is_refused(tmp_path, monkeypatch) -> None:
    """Checkpoints may come from another machine (an experiment's host): loading one unpickles
    only tensors and plain data, never an object that runs code."""
    mark = tmp_path / "ran"
    monkeypatch.setenv("SAI_TEST_MARK", str(mark))
    path = tmp_path / "evil.pt"
    torch.save({"kind": "x", "payload": _RunsCode()}, path)
    with pytest.raises(ValueError, match="is not an SAI policy checkpoint"):
        load_model(path)
    assert not mark.exists()


@pytest.mark.parametrize("kind", ["act", "diffusion"])
def test_a_prediction_answers_in_eval_mode_and_leaves_the_mode_as_it_found_it(kind: str, monkeypatch) -> None:
    """A model being trained predicts without dropout and goes on training; a deployed (eval
    mode) model predicts without switching any module's mode, which cost a policy node about a
    fifth of its Python time per tick."""
    model = ActPolicyModel(ActConfig(chunk=K)) if kind == "act" else DiffusionPolicyModel(DiffusionConfig(chunk=K))
    batch = fake_batch(1)

    def predict() -> torch.Tensor:
        if isinstance(model, DiffusionPolicyModel):
            return model.predict_actions(batch, generator=torch.Generator().manual_seed(0))
        return model.predict_actions(batch)

    model.eval()
    reference = predict()
    switches: list[bool] = []
    train = torch.nn.Module.train

    def counting(module: torch.nn.Module, mode: bool = True) -> torch.nn.Module:
        switches.append(mode)
        return train(module, mode)

    monkeypatch.setattr(torch.nn.Module, "train", counting)
    assert torch.equal(predict(), reference)
    assert switches == [] and not model.training
    model.train()
    assert torch.equal(predict(), reference), "no dropout in the answer"
    assert all(module.training for module in model.modules()), "still training afterwards"
