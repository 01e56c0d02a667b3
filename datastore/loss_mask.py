"""Where the loss mask is made: which recorded ticks and dims a policy learns from, at what weight.

The recorded intervention mask (17 dims per tick, true where a person drove that dim) becomes the
training loss mask here, with each tick's weight and how far ahead a sample at that tick may
learn (its label end). The stage's rules (server.protocol.stages) say whether its labels are
interventions on a policy rollout (stage 3): only those are weighted, lead into, or approved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from server.protocol.stages import labels_are_interventions

from .episode_arrays import RobotArrays

APPROVAL_GAP_S = 1.0  # a policy's own ticks this close before an intervention are what a person stepped in on


@dataclass(frozen=True)
class LabelRules:
    """The reader's settings that decide supervision (datastore.reader.ReaderConfig has the why)."""

    intervention_weight: float = 5.0
    intervention_ticks: int = 0
    lead_in: bool = True
    approved_weight: float = 0.0


@dataclass(frozen=True)
class Supervision:
    """One robot's labels over one episode."""

    loss_mask: np.ndarray  # (T, 17) bool
    weight: np.ndarray  # (T,) each tick's loss weight
    label_end: np.ndarray  # (T,) one past the last tick whose labels a sample at each tick learns


def supervision(
    arrays: RobotArrays, stage: str, outcome: str, stretch_end: np.ndarray, rules: LabelRules
) -> Supervision:
    """The loss mask, weights and label ends of one robot's recorded episode; `stretch_end` is
    one past the last tick of each tick's stretch between offline gaps."""
    interventions = labels_are_interventions(stage)
    intervening = interventions & arrays.mask.any(axis=1) & ~arrays.override
    weight = tick_weights(intervening, rules.intervention_weight, rules.intervention_ticks)
    mask = loss_mask_for(arrays.mask, arrays.override)
    approved = np.zeros(len(intervening), dtype=bool)
    if interventions and rules.approved_weight > 0 and outcome == "success":
        approved = approved_ticks(intervening, arrays.override, gap_ticks(arrays.stamp_ns))
        mask = mask | approved[:, None]
        weight = np.where(approved, rules.approved_weight, weight)
    label_end = stretch_end
    if interventions and not rules.lead_in:
        own_runs = np.where(approved, own_run_ends(approved), own_run_ends(intervening))
        label_end = np.minimum(stretch_end, own_runs)
    return Supervision(mask, weight, label_end)


def loss_mask_for(recorded: np.ndarray, override: np.ndarray) -> np.ndarray:
    """Supervise exactly the dims a person drove (the recorded mask), never on ticks a safety
    override drove. The stage is not consulted: an episode labelled stage1 whose robot a policy
    drove has an all-false mask, so training on a policy's own rollout cannot happen by accident."""
    return recorded.astype(bool) & ~override[:, None]


def true_runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) of each run of true flags, end one past its last tick."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], flags.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def own_run_ends(flags: np.ndarray) -> np.ndarray:
    """(T,) for each tick in a run of true flags, one past the run's last tick; for any other
    tick, the tick itself (an empty span)."""
    out = np.arange(len(flags))
    for start, end in true_runs(flags):
        out[start:end] = end
    return out


def tick_weights(intervening: np.ndarray, weight: float, share_ticks: int) -> np.ndarray:
    """Each tick's loss weight: `weight` where `intervening`, else 1; with share_ticks N > 0, a
    run of intervening ticks longer than N spreads weight x N evenly over its ticks."""
    out = np.where(intervening, weight, 1.0)
    if share_ticks > 0:
        for start, end in true_runs(intervening):
            if end - start > share_ticks:
                out[start:end] = weight * share_ticks / (end - start)
    return out


def gap_ticks(stamp_ns: np.ndarray) -> int:
    """APPROVAL_GAP_S in ticks of this robot's control rate (its median tick)."""
    tick_ns = float(np.median(np.diff(stamp_ns))) if len(stamp_ns) > 1 else 0.0
    return round(APPROVAL_GAP_S * 1e9 / tick_ns) if tick_ns > 0 else 0


def approved_ticks(intervening: np.ndarray, override: np.ndarray, gap_ticks: int) -> np.ndarray:
    """The policy's own ticks a watching person let run: neither corrected nor a safety
    override's, and not in the `gap_ticks` before an intervention began."""
    out = ~intervening & ~override
    for start, _ in true_runs(intervening):
        out[max(start - gap_ticks, 0) : start] = False
    return out
