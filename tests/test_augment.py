"""Partner-region masking for Stage 1 images: dilation, the three replacements, and the
masks the reader finds in a recording, down to a training step."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from datastore import channels as ch
from datastore.reader import DatasetReader, ReaderConfig
from datastore.recorder import EpisodeMeta, Recorder
from harness.datasets import record_robot
from policies.augment import METHODS, PartnerMasking, dilate, mask_partner, mask_partner_in_batch, replace_region
from policies.train_config import TrainConfig
from policies.training import train
from server.protocol import messages as m

H, W = 48, 64
PARTNER = (slice(10, 30), slice(20, 36))  # the partner's pixels in every test image


def test_dilation_grows_the_mask_by_a_disk() -> None:
    mask = np.zeros((H, W), dtype=bool)
    mask[24, 32] = True
    grown = dilate(mask, 5)
    assert grown[24, 37] and grown[24, 27] and grown[19, 32] and grown[29, 32]  # radius 5 along the axes
    assert not grown[24, 38] and not grown[19, 37], "beyond the disk: a circle, not a square"
    assert (dilate(mask, 0) == mask).all()


def scene() -> tuple[np.ndarray, np.ndarray]:
    """A grey-gradient image with a red partner patch, and the patch's mask."""
    image = np.repeat(np.linspace(60, 140, W, dtype=np.uint8)[None, :, None], H, axis=0).repeat(3, axis=2)
    mask = np.zeros((H, W), dtype=bool)
    image[PARTNER] = (230, 20, 20)
    mask[PARTNER] = True
    return image, mask


@pytest.mark.parametrize("method", METHODS)
def test_each_replacement_changes_only_the_region(method: str) -> None:
    image, mask = scene()
    out = replace_region(image, mask, method, np.random.default_rng(0), PartnerMasking())
    assert (out[~mask] == image[~mask]).all(), "pixels outside the region are untouched"
    red = out[mask].astype(int)
    assert np.abs(red - image[mask].astype(int)).mean() > 30, "the partner's colour is gone"
    if method == "inpaint":  # filled from the surroundings: grey, like the gradient around it
        assert np.abs(red[:, 0] - red[:, 1]).mean() < 15


def test_the_method_is_chosen_at_random_per_image() -> None:
    image, mask = scene()
    rng = np.random.default_rng(1)
    chosen = {mask_partner(image, mask, rng, PartnerMasking())[1] for _ in range(40)}
    assert chosen == set(METHODS)
    with pytest.raises(ValueError):
        PartnerMasking(methods=("erase",))


def png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image)
    assert ok
    return data.tobytes()


def test_the_reader_pairs_each_image_with_its_recorded_mask_and_training_uses_it(tmp_path: Path) -> None:
    image, mask = scene()
    recorder = Recorder(tmp_path)
    try:
        recorder.start_episode(EpisodeMeta(stage="stage1", task="painting", teleoperated="A"))
        record_robot(recorder, "A", 20, {i: [True] * 17 for i in range(20)})
        base = 1_800_000_000_000_000_000
        for i in range(20):  # one camera frame per tick, received just before the tick's log time
            stamp = base + i * 20_000_000
            record_top_frame(recorder, i, stamp, image, mask)
        recorder.stop_episode("success")
    finally:
        recorder.close()
    reader = DatasetReader(tmp_path, ReaderConfig(chunk=4, cameras=("top",), partner_masks=True))
    sample = reader.sample(10)
    assert sample["image_top"].shape == (12, H, W, 3)
    assert (sample["partner_mask_top"] == mask).all(), "each image comes with the mask of the same stamp"
    assert (sample["image_top"][-1] == image).all()
    masked = mask_partner_in_batch(
        {k: v[None] for k, v in sample.items()}, ("top",), np.random.default_rng(0), PartnerMasking()
    )
    grown = dilate(mask, PartnerMasking().dilate_radius_px)
    out = masked["image_top"][0]
    assert (out[:, ~grown] == image[~grown]).all()
    assert (np.abs(out[:, mask].astype(int) - image[mask].astype(int)).mean(axis=(1, 2)) > 30).all()

    config = TrainConfig(
        dataset=tmp_path, out=tmp_path / "m.pt", chunk=4, cameras=("top",), partner_masking=True, steps=2
    )
    assert train(config, progress=False).path.is_file()


def test_training_reads_each_recorded_frame_once_and_every_sample_sees_the_same_images(tmp_path: Path) -> None:
    """frame_arrays (what training reads) gives, looked up, exactly the images and partner masks
    that sample() gives, with one decoded frame per recorded frame (a camera at a third of the
    tick rate here), not one per sample and history slot."""
    image, mask = scene()
    recorder = Recorder(tmp_path)
    try:
        for episode in range(2):
            record_shifting_frames(recorder, image, mask, shift=20 * episode)
    finally:
        recorder.close()
    reader = DatasetReader(tmp_path, ReaderConfig(chunk=4, cameras=("top",), partner_masks=True))
    samples, frames = reader.frame_arrays()
    every = reader.arrays(images=True)
    assert frames["image_top"].shape == (20, H, W, 3) and frames["partner_mask_top"].shape == (20, H, W)
    assert samples["image_top"].shape == (len(reader), 12)
    for key in ("image_top", "partner_mask_top"):
        assert np.array_equal(frames[key][samples[key]], every[key]), key
    assert len({tuple(row) for row in samples["image_top"]}) > 10, "the samples see different frames"
    assert set(samples) == set(every) and all(np.array_equal(samples[k], every[k]) for k in every if "_top" not in k)


def record_shifting_frames(recorder: Recorder, image: np.ndarray, mask: np.ndarray, shift: int) -> None:
    """30 ticks with a frame every third tick, each image and mask shifted its own way."""
    recorder.start_episode(EpisodeMeta(stage="stage1", task="painting", teleoperated="A"))
    record_robot(recorder, "A", 30, {i: [True] * 17 for i in range(30)})
    base = 1_800_000_000_000_000_000
    for i in range(0, 30, 3):
        stamp = base + i * 20_000_000
        record_top_frame(recorder, i, stamp, np.roll(image, i + shift, axis=1), np.roll(mask, i + shift, axis=1))
    recorder.stop_episode("success")


def record_top_frame(recorder: Recorder, seq: int, stamp: int, image: np.ndarray, mask: np.ndarray) -> None:
    """The top camera's RGB frame and its partner mask, same stamp, received just after it."""
    for name, data in (("top", png(image[:, :, ::-1])), ("top_partner_mask", png(mask.astype(np.uint8) * 255))):
        frame = m.CameraFrame(
            header=m.Header(stamp_ns=stamp, seq=seq, robot="env"),
            camera=name,
            encoding="png",
            width=W,
            height=H,
            data=data,
        )
        recorder.record_frame(ch.CAMERA.key("env", name), frame, stamp + 500_000)
        time.sleep(0.001)
