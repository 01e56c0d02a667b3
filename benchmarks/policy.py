"""Policy inference on this machine's CPUs: one forward pass (a K x 17 chunk) per backbone and
preset, state only and with the three cameras (top 240x320, two wrists 120x160), next to the
CPU-preset state-only ACT measured in the same run (ratio). Then the rate a policy node sustains
on the bus against the simulator at 50 Hz. And one training step (batch 32) of the CPU-preset ACT
with the top camera, full images and average-pooled 4x (the cpu preset's), next to the state-only
training step."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from datastore.reader import log_offsets
from harness.datasets import record_demo
from harness.processes import RobotClient, client_bus, sim_process, wait_until
from policies.backbones import build_model, model_config
from policies.checkpoint_policy import CheckpointPolicy
from policies.node import PolicyNode
from policies.train_config import TrainConfig
from policies.training import train

CAMERAS = {"top": (240, 320), "left_wrist": (120, 160), "right_wrist": (120, 160)}
REPEATS = 7
TRAIN_REPEATS = 5
NODE_SECONDS = 5.0


def batch_for(cameras: tuple[str, ...], frames: int = 12) -> dict[str, torch.Tensor]:
    batch = {
        "state": torch.randn(1, frames, 34),
        "torques": torch.randn(1, frames, 12),
        "prev_actions": torch.randn(1, frames, 17),
        "history_valid": torch.ones(1, frames, dtype=torch.bool),
    }
    for name in cameras:
        h, w = CAMERAS[name]
        batch[f"image_{name}"] = torch.randint(0, 255, (1, frames, h, w, 3), dtype=torch.uint8)
    return batch


def step_ms(backbone: str, preset: str, cameras: tuple[str, ...]) -> float:
    model = build_model(backbone, model_config(backbone, preset, chunk=100, cameras=cameras))
    model.eval()
    batch = batch_for(cameras)
    model.predict_actions(batch)  # warm-up
    times = []
    for _ in range(REPEATS):
        started = time.perf_counter()
        model.predict_actions(batch)
        times.append((time.perf_counter() - started) * 1e3)
    return statistics.median(times)


def camera_slots(frames: int = 12, history: int = 30, ticks_per_frame: int = 5) -> list[int]:
    """Which camera frame each log-spaced history slot holds, as the reader gives them: a 10 Hz
    camera under 50 Hz control ticks repeats its frame across neighbouring slots."""
    return [(history - offset) // ticks_per_frame for offset in log_offsets(history, frames)]


def train_step_ms(cameras: tuple[str, ...], image_downsample: int, batch: int = 32) -> float:
    """One optimizer step of the cpu-preset ACT, K = 100, on a batch of random samples."""
    model = build_model(
        "act", model_config("act", "cpu", chunk=100, cameras=cameras, image_downsample=image_downsample)
    )
    model.train()
    one = batch_for(cameras)
    samples = {key: value.repeat(batch, *[1] * (value.dim() - 1)) for key, value in one.items()}
    for name in cameras:  # frames repeated across slots as recorded
        slots = camera_slots()
        samples[f"image_{name}"] = samples[f"image_{name}"][:, [slots.index(frame) for frame in slots]]
    samples |= {
        "target": torch.randn(batch, 100, 17),
        "loss_mask": torch.ones(batch, 100, 17, dtype=torch.bool),
        "weight": torch.ones(batch),
    }
    optimizer = torch.optim.AdamW(model.parameters(), 1e-4)
    times = []
    for _ in range(TRAIN_REPEATS + 1):  # the first is a warm-up
        started = time.perf_counter()
        loss, _ = model.loss(samples)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        times.append((time.perf_counter() - started) * 1e3)
    return statistics.median(times[1:])


def node_rate() -> tuple[float, float]:
    """(proposals per second, median inference ms) of a CPU-preset state-only node."""
    with tempfile.TemporaryDirectory() as tmp:
        dataset = record_demo(Path(tmp) / "set", ticks=30)
        checkpoint = train(TrainConfig(dataset=dataset, out=Path(tmp) / "a.pt", steps=5), progress=False).path
        with sim_process("--cameras.no-enabled", tmp_path=tmp) as backend:
            robots = RobotClient(backend)
            bus = client_bus(backend.endpoint)
            node = PolicyNode(CheckpointPolicy(checkpoint), "A", bus, name="bench")
            try:
                robots.wait_ready()
                node.start()
                assert wait_until(lambda: node.proposed > 0, 30.0)
                before = node.proposed
                time.sleep(NODE_SECONDS)
                rate = (node.proposed - before) / NODE_SECONDS
                latency = 1e3 * statistics.median(node.runner.latencies_s)
            finally:
                node.close()
                bus.close()
                robots.close()
    return rate, latency


def run() -> dict[str, float]:
    torch.set_num_threads(2)
    baseline = step_ms("act", "cpu", ())
    rows: list[tuple[str, float]] = []
    for backbone in ("act", "diffusion"):
        for preset in ("cpu", "paper"):
            for cameras in ((), tuple(CAMERAS)):
                label = f"{backbone:9} {preset:5} {'3 cameras' if cameras else 'state only':10}"
                rows.append((label, step_ms(backbone, preset, cameras)))
    train_baseline = train_step_ms((), 4)
    training = [(f"top camera, image_downsample {d}", train_step_ms(("top",), d)) for d in (1, 4)]
    rate, latency = node_rate()
    print("\nPolicy inference, one K = 100 chunk, 12 history frames, torch CPU, 2 threads (medians)")
    for label, ms in rows:
        print(f"  {label} {ms:8.1f} ms   {ms / baseline:6.1f}x the cpu-preset state-only ACT ({baseline:.1f} ms)")
    print("\nTraining step, act cpu, batch 32, K = 100, 12 history frames of a 10 Hz camera (medians)")
    for label, ms in training:
        print(f"  {label:32} {ms:8.1f} ms   {ms / train_baseline:6.1f}x the state-only step ({train_baseline:.1f} ms)")
    print(
        f"  policy node (act cpu, state only) against the 50 Hz simulator: {rate:.1f} proposals/s,"
        f" inference {latency:.1f} ms"
    )
    return {
        "baseline_ms": baseline,
        "node_rate_hz": rate,
        "train_baseline_ms": train_baseline,
        **{label.strip(): ms for label, ms in rows},
        **{f"train {label}": ms for label, ms in training},
    }


if __name__ == "__main__":
    np.random.seed(0)
    run()
