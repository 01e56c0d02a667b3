"""The experiment's report, shaped like the SAI paper's Table 1: Success, Phase Sync and
Yield/Wait per pipeline with counts and 95% Wilson intervals, one SVG bar chart per metric, and
the same numbers as JSON and CSV. The rows come from the recorded eval episodes through the same
code as `sai-console metrics`, so the two always agree."""

from __future__ import annotations

import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path

from server.eval.metrics import MetricRow, write_csv

Z95 = 1.959964


@dataclass(frozen=True)
class Pipeline:
    key: str
    title: str
    policy_a: str  # the method name's parts: checkpoint file names, or scripted node names
    policy_b: str

    @property
    def parts(self) -> tuple[str, ...]:
        """What it deploys: one part for a solo pipeline, two for a pair."""
        return tuple(part for part in (self.policy_a, self.policy_b) if part)

    @property
    def method(self) -> str:
        """As `sai-console metrics` names it."""
        return " + ".join(self.parts)

    @property
    def partner_for(self) -> str:
        """The robot whose place the compliant partner takes ("" for a pair of policies)."""
        return "B" if not self.policy_b else "A" if not self.policy_a else ""


PIPELINES = (
    Pipeline("independent", "Independent Imitation", "pi_A1.pt", "pi_B1.pt"),
    Pipeline("partner", "Partner-Conditioned Imitation", "pi_A1.pt", "pi_B2.pt"),
    Pipeline("sai", "SAI", "pi_A3.pt", "pi_B2.pt"),
)
SCRIPTED = Pipeline("scripted", "Scripted pair (reference)", "scripted-A", "scripted-B")
# Each Stage-1 policy alone with the compliant partner, as it was trained: has it learned the task?
SOLO = (
    Pipeline("solo-A", "pi_A(1) with the compliant partner", "pi_A1.pt", ""),
    Pipeline("solo-B", "pi_B(1) with the compliant partner", "", "pi_B1.pt"),
)
# The paper's policy ablations (its Table 2): pi_A(1) retrained with one component off, each
# evaluated alone with the compliant partner (as pi_A(1) was trained) and with pi_B(2) and the
# eval's pauses (as the Partner-Conditioned pipeline is), where A has to react to its partner.
ABLATIONS = {
    "pi_A1_no_history": {"history_token": False},
    "pi_A1_flat_head": {"cascaded_head": False},
}
ABLATED = (
    Pipeline("ablation-no-history", "pi_A(1) without the history token", "pi_A1_no_history.pt", ""),
    Pipeline("ablation-flat-head", "pi_A(1) with a flat head", "pi_A1_flat_head.pt", ""),
    Pipeline(
        "ablation-no-history-partner", "pi_A(1) without the history token + pi_B(2)", "pi_A1_no_history.pt", "pi_B2.pt"
    ),
    Pipeline("ablation-flat-head-partner", "pi_A(1) with a flat head + pi_B(2)", "pi_A1_flat_head.pt", "pi_B2.pt"),
)
METRICS = (("success", "Success"), ("phase_sync", "Phase Sync."), ("yield_wait", "Yield/Wait"))


def wilson(successes: int, n: int) -> tuple[float, float] | None:
    """The 95% Wilson score interval of a proportion, in percent; None without trials."""
    if n <= 0:
        return None
    p = successes / n
    denominator = 1 + Z95**2 / n
    centre = (p + Z95**2 / (2 * n)) / denominator
    half = Z95 * math.sqrt(p * (1 - p) / n + Z95**2 / (4 * n * n)) / denominator
    return 100 * max(0.0, centre - half), 100 * min(1.0, centre + half)


def counts(row: MetricRow, metric: str) -> tuple[int, int]:
    return {
        "success": (row.successes, row.rollouts),
        "phase_sync": (row.synced, row.checkpoints),
        "yield_wait": (row.yielded, row.opportunities),
    }[metric]


def cell(row: MetricRow | None, metric: str) -> str:
    if row is None:
        return "-"
    return fraction_cell(*counts(row, metric))


def fraction_cell(part: int, whole: int) -> str:
    """A percentage with its count and 95% Wilson interval."""
    interval = wilson(part, whole)
    if interval is None:
        return "- (0/0)"
    return f"{100 * part / whole:.1f}% ({part}/{whole}) [{interval[0]:.1f}, {interval[1]:.1f}]"


def ordering(rows: dict[str, MetricRow], metric: str) -> str:
    """Whether SAI > Partner-Conditioned > Independent holds, and beyond the intervals."""
    chain = [rows.get(p.key) for p in PIPELINES]
    if any(row is None or counts(row, metric)[1] == 0 for row in chain):
        return "not measured"
    values = [counts(row, metric)[0] / counts(row, metric)[1] for row in chain if row is not None]
    intervals = [wilson(*counts(row, metric)) for row in chain if row is not None]
    ordered = values[0] < values[1] < values[2]
    beyond = ordered and all(
        lo is not None and hi is not None and lo[1] < hi[0] for lo, hi in itertools.pairwise(intervals)
    )
    if beyond:
        return "SAI > Partner-Conditioned > Independent, beyond the 95% intervals"
    if ordered:
        return "SAI > Partner-Conditioned > Independent, but the 95% intervals overlap"
    return "the paper's ordering does not hold: " + " / ".join(f"{100 * v:.1f}%" for v in values)


def bar_chart_svg(rows: list[tuple[str, MetricRow | None]], metric: str, title: str) -> str:
    """Bars with 95% Wilson whiskers, 0-100%."""
    width, height, left, bottom, top = 560, 300, 60, 70, 30
    plot_h = height - bottom - top
    bar_w = (width - left - 20) / max(1, len(rows))
    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" '
        'font-size="12">',
        f'<text x="{width / 2}" y="18" text-anchor="middle" font-size="14">{title}</text>',
    ]
    for tick in range(0, 101, 25):
        y = top + plot_h * (1 - tick / 100)
        parts.append(f'<line x1="{left}" y1="{y:.1f}" x2="{width - 20}" y2="{y:.1f}" stroke="#ddd"/>')
        parts.append(f'<text x="{left - 6}" y="{y + 4:.1f}" text-anchor="end">{tick}%</text>')
    colours = ("#9e9e9e", "#64b5f6", "#1565c0", "#bdbdbd")
    for i, (label, row) in enumerate(rows):
        x = left + i * bar_w + bar_w * 0.15
        w = bar_w * 0.7
        parts.append(f'<text x="{x + w / 2:.1f}" y="{height - bottom + 16}" text-anchor="middle">{label}</text>')
        if row is None or counts(row, metric)[1] == 0:
            parts.append(f'<text x="{x + w / 2:.1f}" y="{top + plot_h - 4}" text-anchor="middle">n/a</text>')
            continue
        part, whole = counts(row, metric)
        value = 100 * part / whole
        y = top + plot_h * (1 - value / 100)
        colour = colours[i % len(colours)]
        parts.append(f'<rect x="{x:.1f}" y="{y:.1f}" width="{w:.1f}" height="{top + plot_h - y:.1f}" fill="{colour}"/>')
        interval = wilson(part, whole)
        assert interval is not None
        y_lo, y_hi = (top + plot_h * (1 - v / 100) for v in interval)
        cx = x + w / 2
        parts.append(f'<line x1="{cx:.1f}" y1="{y_lo:.1f}" x2="{cx:.1f}" y2="{y_hi:.1f}" stroke="black"/>')
        for yy in (y_lo, y_hi):
            parts.append(f'<line x1="{cx - 6:.1f}" y1="{yy:.1f}" x2="{cx + 6:.1f}" y2="{yy:.1f}" stroke="black"/>')
        parts.append(
            f'<text x="{cx:.1f}" y="{height - bottom + 32}" text-anchor="middle">{value:.1f}% ({part}/{whole})</text>'
        )
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


def by_pipeline(rows: list[MetricRow], task: str, pipelines: list[Pipeline]) -> dict[str, MetricRow]:
    methods = {p.method: p.key for p in pipelines}
    return {methods[row.method]: row for row in rows if row.task == task and row.method in methods}


def write_report(
    out: Path,
    rows: list[MetricRow],
    task: str,
    evaluated: list[Pipeline],
    header: list[str],
    sections: list[tuple[str, list[str]]],
) -> dict[str, object]:
    """report.md, report.json, metrics.csv and one SVG per metric under `out`; returns the JSON.
    Table 1 and the charts show the three pipelines and the scripted pair; the JSON and CSV hold
    every evaluated pipeline."""
    keyed = by_pipeline(rows, task, evaluated)
    pairs = [p for p in evaluated if p in (*PIPELINES, SCRIPTED)]
    lines = [*header, "", "## Table 1: the three pipelines", ""]
    lines.append("| Pipeline | Policies | " + " | ".join(f"{name} ↑" for _, name in METRICS) + " |")
    lines.append("|---|---|" + "---|" * len(METRICS))
    for p in pairs:
        cells = [cell(keyed.get(p.key), metric) for metric, _ in METRICS]
        lines.append(f"| {p.title} | {p.method} | " + " | ".join(cells) + " |")
    lines += ["", "Cells: percent (count/total) [95% Wilson interval].", ""]
    for metric, name in METRICS:
        lines.append(f"- {name}: {ordering(keyed, metric)}.")
    lines.append("")
    for metric, name in METRICS:
        svg = out / f"{metric}.svg"
        svg.write_text(bar_chart_svg([(p.key, keyed.get(p.key)) for p in pairs], metric, f"{task}: {name}"))
        lines.append(f"![{name}]({svg.name})")
    for title, body in sections:
        lines += ["", f"## {title}", "", *body]
    (out / "report.md").write_text("\n".join(lines) + "\n")
    write_csv([keyed[p.key] for p in evaluated if p.key in keyed], out / "metrics.csv")
    record: dict[str, object] = {
        "task": task,
        "pipelines": {
            p.key: {
                "method": p.method,
                **{
                    metric: dict(zip(("count", "total"), counts(keyed[p.key], metric), strict=True))
                    | {"wilson95": wilson(*counts(keyed[p.key], metric))}
                    for metric, _ in METRICS
                },
            }
            for p in evaluated
            if p.key in keyed
        },
        "ordering": {metric: ordering(keyed, metric) for metric, _ in METRICS},
    }
    (out / "report.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
