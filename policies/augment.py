"""Partner-region masking for Stage 1 images (SAI paper, appendix B).

In Stage 1 a person, not robot B, holds the far side of the object. A policy trained on those
images must not learn to look for a human. So the partner's pixels are:
- dilated with a circular kernel, to cover the edges;
- replaced by one of RGB randomization, Gaussian blur or classical inpainting, chosen at random
  each time a sample is loaded.
The mask comes from the simulator's segmentation, recorded as a `<camera>_partner_mask` PNG
frame with the same stamp as its image.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

METHODS = ("randomize", "blur", "inpaint")


@dataclass(frozen=True)
class PartnerMasking:
    dilate_radius_px: int = 5
    methods: tuple[str, ...] = METHODS
    blur_sigma: float = 9.0
    inpaint_radius_px: int = 3

    def __post_init__(self) -> None:
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown or not self.methods:
            raise ValueError(f"partner masking methods must be among {METHODS}, got {self.methods}")


def dilate(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """A boolean mask grown by a disk of `radius_px`."""
    binary = (np.asarray(mask) > 0).astype(np.uint8)
    if radius_px <= 0:
        return binary.astype(bool)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius_px + 1, 2 * radius_px + 1))
    return cv2.dilate(binary, kernel).astype(bool)


def replace_region(
    image: np.ndarray, region: np.ndarray, method: str, rng: np.random.Generator, config: PartnerMasking
) -> np.ndarray:
    """`image` (H, W, 3) uint8 with the pixels of `region` (H, W) replaced; the rest untouched."""
    out = image.copy()
    if not region.any():
        return out
    if method == "randomize":
        out[region] = rng.integers(0, 256, size=(int(region.sum()), 3), dtype=np.uint8)
    elif method == "blur":
        out[region] = cv2.GaussianBlur(image, (0, 0), config.blur_sigma)[region]
    elif method == "inpaint":
        out[region] = cv2.inpaint(image, region.astype(np.uint8) * 255, config.inpaint_radius_px, cv2.INPAINT_TELEA)[
            region
        ]
    else:
        raise ValueError(f"unknown partner masking method {method!r}")
    return out


def mask_partner(
    image: np.ndarray, mask: np.ndarray, rng: np.random.Generator, config: PartnerMasking
) -> tuple[np.ndarray, str]:
    """The image with the dilated partner region replaced by a randomly chosen method."""
    method = config.methods[int(rng.integers(len(config.methods)))]
    return replace_region(image, dilate(mask, config.dilate_radius_px), method, rng, config), method


def mask_partner_in_batch(
    batch: dict[str, np.ndarray], cameras: tuple[str, ...], rng: np.random.Generator, config: PartnerMasking
) -> dict[str, np.ndarray]:
    """Every (sample, history frame) image of `cameras` masked where its partner mask says,
    each with its own random method. Images without a mask pass unchanged."""
    out = dict(batch)
    for name in cameras:
        images, masks = batch[f"image_{name}"], batch.get(f"partner_mask_{name}")
        if masks is None:
            continue
        masked = images.copy()
        for index in np.ndindex(*images.shape[:-3]):
            if masks[index].any():
                masked[index] = mask_partner(images[index], masks[index], rng, config)[0]
        out[f"image_{name}"] = masked
    return out
