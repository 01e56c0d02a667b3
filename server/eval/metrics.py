"""The SAI paper's metrics per task x method (its table 1 and appendix C):

- Success: rollouts whose outcome is success, over N rollouts.
- Phase Sync: checkpoints reached and synchronized, over N x K (K checkpoints per rollout of
  the task); a checkpoint a rollout never reached, or has no label for, counts as failed.
- Yield/Wait: partner-contingent opportunities the robot responded to correctly, over all
  opportunities.

An episode's labels are its proposals (server/eval/proposals.py) overridden by a person's
(datastore/labels.py). Its outcome is, in order: a person's label, the recorded outcome
(success or failure, as the operator or the eval runner ended it), the proposal.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from datastore.catalog import EpisodeInfo
from datastore.labels import EpisodeLabels

from .checkpoints import checkpoints
from .proposals import method_of

DECIDED = ("success", "failure")


@dataclass
class MetricRow:
    task: str
    method: str
    rollouts: int = 0
    successes: int = 0
    synced: int = 0
    checkpoints: int = 0  # N x K
    opportunities: int = 0
    yielded: int = 0

    @staticmethod
    def percent(part: int, whole: int) -> float | None:
        return round(100.0 * part / whole, 1) if whole else None

    @property
    def success(self) -> float | None:
        return self.percent(self.successes, self.rollouts)

    @property
    def phase_sync(self) -> float | None:
        return self.percent(self.synced, self.checkpoints)

    @property
    def yield_wait(self) -> float | None:
        return self.percent(self.yielded, self.opportunities)


def outcome_of(info: EpisodeInfo, labels: EpisodeLabels, proposed_outcome: str) -> str:
    if labels.outcome:
        return labels.outcome
    if info.outcome in DECIDED:
        return info.outcome
    return proposed_outcome or info.outcome


def compute(episodes: Iterable[tuple[EpisodeInfo, EpisodeLabels, str]]) -> list[MetricRow]:
    """(info, merged labels, proposed outcome) per rollout -> one row per task x method."""
    rows: dict[tuple[str, str], MetricRow] = {}
    for info, labels, proposed_outcome in episodes:
        method = labels.method or method_of(info)
        row = rows.setdefault((info.task, method), MetricRow(info.task, method))
        row.rollouts += 1
        row.successes += outcome_of(info, labels, proposed_outcome) == "success"
        k = len(checkpoints(info.task))
        row.checkpoints += k
        row.synced += sum(1 for c in labels.checkpoints if c.index <= k and c.reached and c.synced)
        row.opportunities += len(labels.yields)
        row.yielded += sum(1 for y in labels.yields if y.correct)
    return [rows[key] for key in sorted(rows)]


def _cell(value: float | None, part: int, whole: int) -> str:
    return "-" if value is None else f"{value:.1f}% ({part}/{whole})"


def table_rows(rows: list[MetricRow]) -> list[list[str]]:
    return [
        [
            row.task,
            row.method,
            str(row.rollouts),
            _cell(row.success, row.successes, row.rollouts),
            _cell(row.phase_sync, row.synced, row.checkpoints),
            _cell(row.yield_wait, row.yielded, row.opportunities),
        ]
        for row in rows
    ]


HEADER = ["Task", "Method", "Rollouts", "Success ↑", "Phase Sync. ↑", "Yield/Wait ↑"]


def write_csv(rows: list[MetricRow], path: Path) -> None:
    with open(path, "w", newline="") as stream:
        writer = csv.writer(stream)
        writer.writerow(
            [
                "task",
                "method",
                "rollouts",
                "successes",
                "success_pct",
                "synced_checkpoints",
                "checkpoints",
                "phase_sync_pct",
                "opportunities",
                "yielded",
                "yield_wait_pct",
            ]
        )
        for row in rows:
            writer.writerow(
                [
                    row.task,
                    row.method,
                    row.rollouts,
                    row.successes,
                    "" if row.success is None else row.success,
                    row.synced,
                    row.checkpoints,
                    "" if row.phase_sync is None else row.phase_sync,
                    row.opportunities,
                    row.yielded,
                    "" if row.yield_wait is None else row.yield_wait,
                ]
            )
