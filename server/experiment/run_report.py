"""An experiment's report.md: its header (command, machine, code, settings), the pipelines'
metrics with intervals, each Stage-1 policy alone, the ablations, where rollouts stopped, the data
collected and the training, from the run's state and its dataset."""

from __future__ import annotations

import json
import os
import platform
import shlex
from dataclasses import asdict, fields
from pathlib import Path
from typing import TYPE_CHECKING

from datastore.catalog import DatasetError, EpisodeInfo
from datastore.episode_arrays import load_events
from datastore.labels import EpisodeLabels
from server.eval.checkpoints import checkpoints
from server.eval.config import MetricsConfig
from server.eval.execution_failures import ExecutionFailures, execution_failures
from server.eval.metrics import DECIDED, MetricRow, compute
from server.eval.metrics_cli import dataset_episodes
from server.eval.proposals import method_of
from server.protocol.bus_config import BusConfig

from .config import ExperimentConfig
from .curriculum import MODELS, SEED_OFFSET
from .report import ABLATED, ABLATIONS, PIPELINES, SOLO, Pipeline, by_pipeline, cell, fraction_cell, write_report

if TYPE_CHECKING:
    from .run import Experiment


class RunReport:
    def __init__(self, run: Experiment) -> None:
        self.run = run

    def write(self) -> dict[str, object]:
        # Nothing evaluated yet (--only without an eval): the report says so in its cells.
        try:
            episodes = dataset_episodes(MetricsConfig(self.run.dataset), self.run.out, required=False)
        except DatasetError:  # nothing recorded yet
            episodes = []
        rows = compute(episodes)
        sections = self._sections(rows, episodes)
        record = write_report(self.run.root, rows, self.run.config.task, self.run.evaluated(), self.header(), sections)
        self.run.out.print(f"experiment: wrote {self.run.root / 'report.md'}")
        return record

    def header(self) -> list[str]:
        c, s = self.run.config, self.run.settings
        return [
            f"# SAI curriculum: {c.task}, {c.backbone}, preset {c.preset}",
            "",
            f"- Command: `{command_line(self.run.resuming_config())}`",
            f"- Machine: {machine()}",
            f"- Wall time: {self.run.state.get('wall_s', 0.0) / 60:.1f} min over all sessions of this run",
            "- Code: " + self._code_summary(),
            *(
                f"- Redone: {', '.join(r['steps'])} (asked: {', '.join(r['asked'])}) at {r['at']} with code "
                f"{r['code']}; the earlier results are in {r['superseded']}/"
                for r in self.run.state.get("redone", [])
            ),
            f"- Settings: {json.dumps(asdict(s))}",
            "- Observation: state" + (f" and cameras {', '.join(c.cameras)}" if c.cameras else " only"),
            f"- Training: seed {self.run.train_seed}; " + self._training_summary(),
            "- Pacing: "
            + ("lockstep (simulated time; every tick waits for every node)" if c.lockstep else "real time"),
            f"- Eval: {s.rollouts} rollouts per pipeline, seeds {c.eval_seed}..{c.eval_seed + s.rollouts - 1}, "
            f"perturbation {c.perturbation:g}, pauses {', '.join(c.eval_pauses())}, each policy's speed "
            f"1 +- {self.run.variation.speed_spread:g}, start 0..{self.run.variation.max_delay_ticks} ticks late, "
            f"noise {self.run.variation.noise_std:g} (drawn per seed: the same for every pipeline)",
        ]

    def _code_summary(self) -> str:
        """Each commit the steps ran with, and which steps."""
        by_code: dict[str, list[str]] = {}
        for name, step in self.run.state["steps"].items():
            by_code.setdefault(step.get("code", "not recorded"), []).append(name)
        return "; ".join(f"{code} ({', '.join(names)})" for code, names in by_code.items()) or "no step yet"

    def _training_summary(self) -> str:
        """Per model: steps run of those asked and the step whose weights were kept."""
        parts = []
        for model in [*MODELS, *ABLATIONS]:
            step = self.run.state["steps"].get(f"train {model}", {})
            if step.get("done"):
                ran = step.get("steps_run", step["steps"])  # runs from before early stopping ran all
                parts.append(f"{model} {ran}/{step['steps']} steps (kept {step.get('best_step', ran)})")
        return ", ".join(parts) or "none yet"

    def solo_table(self, rows: list[MetricRow]) -> list[str]:
        """Each Stage-1 policy with the compliant partner next to its demonstrator's success."""
        keyed = by_pipeline(rows, self.run.config.task, list(SOLO))
        lines = [
            "| Policy | Success | Its demonstrator in Stage 1 | Ratio | At least 90% of it |",
            "|---|---|---|---|---|",
        ]
        for pipeline, key in zip(SOLO, ("stage1-A", "stage1-B"), strict=True):
            row = keyed.get(pipeline.key)
            demos = self.run.finished(key)
            demo_rate = sum(i.outcome == "success" for i in demos) / len(demos) if demos else 0.0
            demo_cell = f"{100 * demo_rate:.1f}% ({sum(i.outcome == 'success' for i in demos)}/{len(demos)})"
            if not demos:  # not collected in this run (`--only` without it): no rate, not 0%
                demo_cell = "-"
            if row is None or row.rollouts == 0 or demo_rate == 0:
                lines.append(f"| {pipeline.title} | {cell(row, 'success')} | {demo_cell} | - | - |")
                continue
            ratio = row.successes / row.rollouts / demo_rate
            planned = self.run.settings.rollouts
            verdict = "yes" if ratio >= 0.9 else "no"
            if row.rollouts < planned:  # a stopped eval: the verdict waits for every rollout
                verdict = f"not yet: {row.rollouts} of {planned} rollouts"
            lines.append(f"| {pipeline.title} | {cell(row, 'success')} | {demo_cell} | {ratio:.2f} | {verdict} |")
        return lines

    def _sections(
        self, rows: list[MetricRow], episodes: list[tuple[EpisodeInfo, EpisodeLabels, str]]
    ) -> list[tuple[str, list[str]]]:
        steps = self.run.state["steps"]
        data = ["| Stage | Episodes | Successful | Interventions | Minutes |", "|---|---|---|---|---|"]
        for key in SEED_OFFSET:
            kept = self.run.finished(key)
            interventions = str(sum(interventions_in(i.path) for i in kept)) if key == "stage3" else "-"
            minutes = steps.get(key, {}).get("seconds", 0.0) / 60
            data.append(
                f"| {key} | {len(kept)} | {sum(i.outcome == 'success' for i in kept)} | {interventions} "
                f"| {minutes:.1f} |"
            )
        training = [
            "| Policy | Trained on | Samples | Steps | Loss | Held-out loss | Minutes |",
            "|---|---|---|---|---|---|---|",
        ]
        for model in [*MODELS, *ABLATIONS]:
            robot, stages, _, init = MODELS["pi_A1" if model in ABLATIONS else model]
            step = steps.get(f"train {model}", {})
            if not step:
                continue
            held = step.get("heldout_loss")
            source = f"{robot}: {' + '.join(stages)}" + (f" (from {init})" if init else "")
            source += "".join(f", {key} off" for key in ABLATIONS.get(model, {}))
            training.append(
                f"| {model} | {source} | {step['samples']} | {step['steps']} | {step['loss']:.4f} "
                f"| {'-' if held is None else f'{held:.4f}'} | {step['seconds'] / 60:.1f} |"
            )
        ablations = [("Policy ablations (the paper's Table 2)", self._ablation_table(rows, episodes))]
        return [
            ("Each Stage-1 policy alone, with the compliant partner", self.solo_table(rows)),
            *(ablations if self.run.config.ablations else []),
            ("Where the rollouts stopped", self._phase_table(episodes)),
            ("Data collected through the console", data),
            ("Training", training),
        ]

    def _ablation_table(
        self, rows: list[MetricRow], episodes: list[tuple[EpisodeInfo, EpisodeLabels, str]]
    ) -> list[str]:
        """pi_A(1) and its ablations, alone with the compliant partner and with pi_B(2) and the
        eval's pauses: the paper's metrics, and each execution failure over the rollouts whose
        phase occurred (premature release: robot A's)."""
        partner = next(p for p in PIPELINES if p.key == "partner")  # pi_A(1) + pi_B(2)
        alone = [SOLO[0], *(p for p in ABLATED if p.partner_for)]
        compared = [*alone, partner, *(p for p in ABLATED if not p.partner_for)]
        keyed = by_pipeline(rows, self.run.config.task, compared)
        lines = [
            "| Pipeline | Policies | Success | Phase Sync. | Yield/Wait | Premature release | Premature lowering |",
            "|---|---|---|---|---|---|---|",
        ]
        for pipeline in compared:
            found = self._execution_failures(pipeline, episodes)
            released = sum("A" in f.premature_release for f in found), sum("A" in f.held_lifted for f in found)
            lowered = sum(f.premature_lowering for f in found), sum(f.lifted for f in found)
            row = keyed.get(pipeline.key)
            metrics = " | ".join(cell(row, metric) for metric in ("success", "phase_sync", "yield_wait"))
            lines.append(
                f"| {pipeline.title} | {pipeline.method} | {metrics} | {fraction_cell(*released)} "
                f"| {fraction_cell(*lowered)} |"
            )
        return lines

    def _execution_failures(
        self, pipeline: Pipeline, episodes: list[tuple[EpisodeInfo, EpisodeLabels, str]]
    ) -> list[ExecutionFailures]:
        """Each finished eval rollout of `pipeline`, judged for premature release and lowering."""
        return [
            execution_failures(info.path, self.run.config.task)
            for info, _, _ in episodes
            if info.stage == "eval" and info.outcome in DECIDED and method_of(info) == pipeline.method
        ]

    def _phase_table(self, episodes: list[tuple[EpisodeInfo, EpisodeLabels, str]]) -> list[str]:
        """Per pipeline, how many rollouts reached each phase checkpoint (in the task's order),
        from the labels the metrics were computed with."""
        names = [c.name for c in checkpoints(self.run.config.task)]
        reached: dict[str, list[int]] = {}
        rollouts: dict[str, int] = {}
        for info, labels, _ in episodes:
            if info.outcome not in DECIDED:
                continue
            method = method_of(info)
            counts = reached.setdefault(method, [0] * len(names))
            rollouts[method] = rollouts.get(method, 0) + 1
            for label in labels.checkpoints:
                counts[label.index - 1] += label.reached
        lines = ["| Pipeline | Rollouts | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
        for pipeline in self.run.evaluated():
            if pipeline.method in reached:
                cells = " | ".join(str(n) for n in reached[pipeline.method])
                lines.append(f"| {pipeline.title} | {rollouts[pipeline.method]} | {cells} |")
        return lines


def interventions_in(path: Path) -> int:
    """How many times a person (here: the corrector) took over during a recorded episode."""
    return sum(event.kind == "intervention_started" for event in load_events(path))


def command_line(config: ExperimentConfig) -> str:
    """The command that makes (and resumes) this run: every option that is not its default."""
    argv = ["sai-console", "experiment", "--out", str(config.out)]
    defaults = ExperimentConfig(out=config.out)
    for f in fields(config):
        value, default = getattr(config, f.name), getattr(defaults, f.name)
        if f.name in ("out", "redo") or value == default:  # a redo acts once: resuming does not repeat it
            continue
        flag = "--" + f.name.replace("_", "-")
        if isinstance(value, bool) and isinstance(default, bool):  # a flag pair; a bool | None takes a value
            argv.append(flag if value else f"--no-{f.name.replace('_', '-')}")
        elif isinstance(value, BusConfig):
            argv += value.cli_options()
        elif isinstance(value, list | tuple):
            argv += [flag, *map(str, value)]
        else:
            argv += [flag, str(value)]
    return shlex.join(argv)


def machine() -> str:
    return (
        f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.system()} {platform.release()}, "
        f"Python {platform.python_version()}"
    )
