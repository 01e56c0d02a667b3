"""Policy inference on this machine's CPUs: one forward pass (a K x 17 chunk) per backbone and
preset, state only and with the three cameras (top 240x320, two wrists 120x160), next to the
CPU-preset state-only ACT measured in the same run (ratio). Then the rate a policy node sustains
on the bus against the simulator at 50 Hz."""

from __future__ import annotations

import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from policies.backbones import build_model, model_config
from policies.checkpoint_policy import CheckpointPolicy
from policies.node import PolicyNode
from policies.train_config import TrainConfig
from policies.training import train
from tests.support import RobotClient, client_bus, sim_process, wait_until
from tests.test_reader import record_demo

CAMERAS = {"top": (240, 320), "left_wrist": (120, 160), "right_wrist": (120, 160)}
REPEATS = 7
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
    rate, latency = node_rate()
    print("\nPolicy inference, one K = 100 chunk, 12 history frames, torch CPU, 2 threads (medians)")
    for label, ms in rows:
        print(f"  {label} {ms:8.1f} ms   {ms / baseline:6.1f}x the cpu-preset state-only ACT ({baseline:.1f} ms)")
    print(
        f"  policy node (act cpu, state only) against the 50 Hz simulator: {rate:.1f} proposals/s,"
        f" inference {latency:.1f} ms"
    )
    return {"baseline_ms": baseline, "node_rate_hz": rate, **{label.strip(): ms for label, ms in rows}}


if __name__ == "__main__":
    np.random.seed(0)
    run()
