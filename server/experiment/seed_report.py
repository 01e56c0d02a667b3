"""The report of an experiment over several training seeds: each pipeline's metrics per seed, their
mean with a 95% t-interval over the seeds, the rollouts pooled with a Wilson interval, and the
paper's ordering judged on paired differences (the same seed's pipelines share pi_B(2) and its
data). The Wilson interval of pooled rollouts counts only rollout noise; the t-interval over seeds
also counts how much one training differs from another, which one run per row cannot show."""

from __future__ import annotations

import functools
import json
import math
import statistics
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.experiment.report import METRICS, PIPELINES, SCRIPTED, SOLO, fraction_cell

# Rows of the over-seeds tables: the three pipelines, then the references.
ROWS = (*PIPELINES, SCRIPTED, *SOLO)
SEED_COLOURS = ("#1565c0", "#ef6c00", "#2e7d32", "#6a1b9a", "#c62828", "#00838f", "#5d4037", "#455a64")


@dataclass(frozen=True)
class SeedRun:
    seed: int
    folder: Path  # the seed's run, with its own report.md
    record: dict[str, Any]  # its report.json


@functools.cache
def t_quantile_975(df: int) -> float:
    """The 0.975 quantile of Student's t with `df` degrees of freedom (bisection on its CDF,
    integrated with Simpson's rule: no scipy for one number)."""
    if df < 1:
        raise ValueError("a t quantile needs at least 1 degree of freedom")
    scale = math.gamma((df + 1) / 2) / (math.sqrt(df * math.pi) * math.gamma(df / 2))

    def cdf_above_half(t: float, steps: int = 2000) -> float:  # P(0 < T < t)
        h = t / steps
        total = sum(
            (1 if i in (0, steps) else 4 if i % 2 else 2) * (1 + (i * h) ** 2 / df) ** (-(df + 1) / 2)
            for i in range(steps + 1)
        )
        return scale * total * h / 3

    low, high = 0.0, 1000.0
    for _ in range(60):
        mid = (low + high) / 2
        low, high = (mid, high) if cdf_above_half(mid) < 0.475 else (low, mid)
    return (low + high) / 2


def mean_interval(
    values: list[float], lowest: float = 0.0, highest: float = 100.0
) -> tuple[float, tuple[float, float] | None]:
    """The mean and its 95% t-interval, clipped to [lowest, highest]; no interval from fewer
    than 2 values."""
    mean = statistics.fmean(values)
    if len(values) < 2:
        return mean, None
    half = t_quantile_975(len(values) - 1) * statistics.stdev(values) / math.sqrt(len(values))
    return mean, (max(lowest, mean - half), min(highest, mean + half))


def _counts(run: SeedRun, key: str, metric: str) -> tuple[int, int] | None:
    entry = run.record.get("pipelines", {}).get(key)
    if entry is None or entry[metric]["total"] == 0:
        return None
    return int(entry[metric]["count"]), int(entry[metric]["total"])


def _rates(runs: list[SeedRun], key: str, metric: str) -> dict[int, float]:
    """Percent per seed, for the seeds where the pipeline was measured."""
    return {run.seed: 100 * c[0] / c[1] for run in runs if (c := _counts(run, key, metric)) is not None}


def _interval_text(mean: float, interval: tuple[float, float] | None, sign: bool = False) -> str:
    """`12.3% [4.5, 20.1]`, or signed points `+12.3 [-4.5, +20.1]` for a difference."""
    form = "{:+.1f}" if sign else "{:.1f}"
    text = form.format(mean) + ("" if sign else "%")
    if interval is None:
        return text
    return f"{text} [{form.format(interval[0])}, {form.format(interval[1])}]"


def pipeline_summary(runs: list[SeedRun], key: str) -> dict[str, Any] | None:
    """Per metric: each seed's counts, the mean over seeds with its t-interval, and the pooled
    rollouts; None when no seed evaluated the pipeline."""
    if not any(key in run.record.get("pipelines", {}) for run in runs):
        return None
    summary: dict[str, Any] = {}
    for metric, _ in METRICS:
        per_seed = {run.seed: c for run in runs if (c := _counts(run, key, metric)) is not None}
        rates = {seed: 100 * c / t for seed, (c, t) in per_seed.items()}
        count, total = sum(c for c, _ in per_seed.values()), sum(t for _, t in per_seed.values())
        mean, interval = mean_interval(list(rates.values())) if rates else (None, None)
        summary[metric] = {
            "per_seed": {str(seed): {"count": c, "total": t} for seed, (c, t) in per_seed.items()},
            "mean_over_seeds": mean,
            "t95_over_seeds": interval,
            "pooled": {"count": count, "total": total},
        }
    return summary


def paired_difference(runs: list[SeedRun], better: str, worse: str, metric: str) -> dict[str, Any] | None:
    """better - worse in percentage points, seed by seed (where both were measured)."""
    high, low = _rates(runs, better, metric), _rates(runs, worse, metric)
    differences = {seed: high[seed] - low[seed] for seed in high if seed in low}
    if not differences:
        return None
    mean, interval = mean_interval(list(differences.values()), lowest=-100.0)
    return {"per_seed": {str(s): d for s, d in differences.items()}, "mean": mean, "t95": interval}


def ordering_over_seeds(runs: list[SeedRun], metric: str) -> dict[str, Any]:
    """Whether SAI > Partner-Conditioned > Independent holds per seed, and beyond the seed
    intervals: both paired differences' 95% t-intervals above zero."""
    independent, partner, sai = (p.key for p in PIPELINES)
    steps = {
        "sai_minus_partner": paired_difference(runs, sai, partner, metric),
        "partner_minus_independent": paired_difference(runs, partner, independent, metric),
    }
    measured, holds = [], []
    for run in runs:
        counted = [c for p in PIPELINES if (c := _counts(run, p.key, metric)) is not None]
        rates = [part / whole for part, whole in counted]
        if len(rates) == len(PIPELINES):
            measured.append(run.seed)
            if rates[0] < rates[1] < rates[2]:
                holds.append(run.seed)
    beyond = all(step is not None and step["t95"] is not None and step["t95"][0] > 0 for step in steps.values())
    return {**steps, "holds_in_seeds": holds, "measured_seeds": measured, "beyond_seed_intervals": beyond}


def _line(x1: float, y1: float, x2: float, y2: float, style: str) -> str:
    return f'<line x1="{x1:.1f}" y1="{y1:.1f}" x2="{x2:.1f}" y2="{y2:.1f}" {style}/>'


def dot_chart_svg(runs: list[SeedRun], metric: str, title: str) -> str:
    """Each seed's rate as a dot per pipeline, the mean over seeds as a bar with its t-interval."""
    width, height, left, bottom, top = 600, 300, 60, 50, 30
    plot_h = height - bottom - top
    rows = [p for p in ROWS if pipeline_summary(runs, p.key) is not None]
    slot = (width - left - 20) / max(1, len(rows))

    def y_of(value: float) -> float:
        return top + plot_h * (1 - value / 100)

    parts = [
        f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" font-family="sans-serif" '
        'font-size="12">',
        f'<text x="{width / 2}" y="18" text-anchor="middle" font-size="14">{title}</text>',
    ]
    for tick in range(0, 101, 25):
        parts.append(f'<line x1="{left}" y1="{y_of(tick):.1f}" x2="{width - 20}" y2="{y_of(tick):.1f}" stroke="#ddd"/>')
        parts.append(f'<text x="{left - 6}" y="{y_of(tick) + 4:.1f}" text-anchor="end">{tick}%</text>')
    for i, pipeline in enumerate(rows):
        cx = left + (i + 0.5) * slot
        parts.append(f'<text x="{cx:.1f}" y="{height - bottom + 16}" text-anchor="middle">{pipeline.key}</text>')
        rates = _rates(runs, pipeline.key, metric)
        if not rates:
            parts.append(f'<text x="{cx:.1f}" y="{y_of(0) - 4:.1f}" text-anchor="middle">n/a</text>')
            continue
        mean, interval = mean_interval(list(rates.values()))
        parts.append(_line(cx - 14, y_of(mean), cx + 14, y_of(mean), 'stroke="black" stroke-width="2"'))
        if interval is not None:
            parts.append(_line(cx, y_of(interval[0]), cx, y_of(interval[1]), 'stroke="black"'))
        for k, run in enumerate(runs):
            if run.seed in rates:
                x = cx - 10 + 20 * (k + 0.5) / len(runs)
                colour = SEED_COLOURS[k % len(SEED_COLOURS)]
                parts.append(f'<circle cx="{x:.1f}" cy="{y_of(rates[run.seed]):.1f}" r="4" fill="{colour}"/>')
    legend = "  ".join(f"seed {run.seed}" for run in runs)
    parts.append(
        f'<text x="{width / 2}" y="{height - 10}" text-anchor="middle">'
        f"dots: {legend} (in that order); bar: mean, 95% t over seeds</text>"
    )
    parts.append("</svg>")
    return "\n".join(parts) + "\n"


def _metric_table(runs: list[SeedRun], metric: str) -> list[str]:
    lines = [
        "| Pipeline | "
        + " | ".join(f"seed {run.seed}" for run in runs)
        + " | Mean over seeds [95% t] | Pooled [95% Wilson] |",
        "|---|" + "---|" * (len(runs) + 2),
    ]
    for pipeline in ROWS:
        summary = pipeline_summary(runs, pipeline.key)
        if summary is None:
            continue
        entry = summary[metric]
        cells = [
            f"{100 * c['count'] / c['total']:.1f}% ({c['count']}/{c['total']})"
            if (c := entry["per_seed"].get(str(run.seed)))
            else "-"
            for run in runs
        ]
        mean = entry["mean_over_seeds"]
        cells.append("-" if mean is None else _interval_text(mean, entry["t95_over_seeds"]))
        cells.append(fraction_cell(entry["pooled"]["count"], entry["pooled"]["total"]))
        lines.append(f"| {pipeline.title} | " + " | ".join(cells) + " |")
    return lines


def _difference_cell(step: dict[str, Any] | None) -> str:
    if step is None:
        return "-"
    seeds = ", ".join(f"{d:+.1f}" for d in step["per_seed"].values())
    return f"{seeds}; mean {_interval_text(step['mean'], step['t95'], sign=True)}"


def write_seed_report(out: Path, task: str, runs: list[SeedRun], header: list[str]) -> dict[str, object]:
    """report.md, report.json and one SVG per metric under `out`; returns the JSON."""
    lines = [*header, ""]
    lines += ["Runs: " + ", ".join(f"[seed {run.seed}]({run.folder.relative_to(out)}/report.md)" for run in runs), ""]
    for metric, name in METRICS:
        lines += [f"## {name}", "", *_metric_table(runs, metric), ""]
    lines += [
        "Cells: each seed's percent (count/total); the mean of the seeds' percentages with its 95% t-interval"
        " over seeds (training noise and rollout noise); the rollouts of every seed pooled, with a 95%"
        " Wilson interval (rollout noise only).",
        "",
        "## The paper's ordering over training seeds",
        "",
        "| Metric | SAI > PC > Independent in | SAI − PC, points: per seed; mean [95% t] |"
        " PC − Independent, points: per seed; mean [95% t] | Beyond the seed intervals |",
        "|---|---|---|---|---|",
    ]
    orderings = {metric: ordering_over_seeds(runs, metric) for metric, _ in METRICS}
    for metric, name in METRICS:
        o = orderings[metric]
        lines.append(
            f"| {name} | {len(o['holds_in_seeds'])} of {len(o['measured_seeds'])} seeds | "
            f"{_difference_cell(o['sai_minus_partner'])} | {_difference_cell(o['partner_minus_independent'])} | "
            f"{'yes' if o['beyond_seed_intervals'] else 'no'} |"
        )
    lines += [
        "",
        "Differences pair the pipelines of one seed (they share its pi_B(2), and SAI and PC its Stage-2"
        " data). Beyond the seed intervals: both differences' 95% t-intervals lie above zero.",
        "",
    ]
    for metric, name in METRICS:
        svg = out / f"{metric}.svg"
        svg.write_text(dot_chart_svg(runs, metric, f"{task}: {name} over training seeds"))
        lines.append(f"![{name}]({svg.name})")
    (out / "report.md").write_text("\n".join(lines) + "\n")
    record: dict[str, object] = {
        "task": task,
        "train_seeds": [run.seed for run in runs],
        "runs": {str(run.seed): str(run.folder.relative_to(out)) for run in runs},
        "pipelines": {p.key: s for p in ROWS if (s := pipeline_summary(runs, p.key)) is not None},
        "ordering": orderings,
    }
    (out / "report.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
