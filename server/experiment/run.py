"""`sai-console experiment`: the SAI curriculum end to end, through the real simulator, console,
recorder, reader, trainer and policy nodes over Zenoh.

    stage 1 A, stage 1 B  -> train pi_A(1), pi_B(1)
    stage 2 (B against pi_A(1))  -> train pi_B(2)
    stage 3 (corrector on A, pi_A(1) + pi_B(2))  -> fine-tune pi_A(3) from pi_A(1)
    eval: Independent (pi_A1 + pi_B1), Partner-Conditioned (pi_A1 + pi_B2), SAI (pi_A3 + pi_B2)
          and the scripted pair, the same seeds, variations and pauses for each; then pi_A1 and
          pi_B1 each alone with the compliant partner -> report

Everything lands under --out. experiment.json records each finished step, so the same command
resumes: finished steps are reused, an interrupted collection or eval goes on from the episodes
the dataset holds, and a killed training step starts again.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from dataclasses import asdict, fields, replace
from pathlib import Path
from typing import Any

from rich.console import Console

from datastore.catalog import DatasetError, EpisodeInfo, list_episodes
from datastore.episode_arrays import load_events
from datastore.labels import EpisodeLabels
from server.eval.checkpoints import checkpoints
from server.eval.config import EvalConfig, MetricsConfig
from server.eval.execution_failures import ExecutionFailures, execution_failures
from server.eval.metrics import DECIDED, MetricRow, compute
from server.eval.metrics_cli import dataset_episodes
from server.eval.proposals import method_of
from server.eval.runner import EvalError, EvalRunner
from server.eval.variation import draw_variation
from server.protocol.bus import Bus, BusError
from server.protocol.bus_config import BusConfig
from server.protocol.messages import as_name
from server.teleop.scripted_operator import OperatorError

from .code_version import code_version
from .collect import CollectedEpisode, Collector, Stage3Pause
from .config import PRESETS, ExperimentConfig, Preset
from .processes import ProcessError, SimArgs
from .redo import supersede
from .report import (
    ABLATED,
    ABLATIONS,
    PIPELINES,
    SCRIPTED,
    SOLO,
    Pipeline,
    by_pipeline,
    cell,
    fraction_cell,
    write_report,
)
from .stacks import HostError, HostLink, PolicySpec, Stack, hosted_stack, local_stack
from .step_graph import built_on, needed_for

# One stack's share of a fanned-out step: (the stack, its seeds, its output, cancel).
ShareWork = Callable[[Stack, list[int], Console, threading.Event], None]
STATE_FILE = "experiment.json"
# Settings that may change on a finished run, and the steps they set: those steps and every step
# built on them are done again.
RETRAINED = {
    "intervention_weight": ("train pi_A3",),
    "intervention_ticks": ("train pi_A3",),
    "finetune_lr": ("train pi_A3",),
    "lead_in": ("train pi_A3",),
    "stage3_pause_known": ("stage3",),
    "stage3_reaction_s": ("stage3",),
    "stage3_pause_while_moving": ("stage3",),
    "approved_weight": ("train pi_A3",),
}
# The preset's episode counts that may grow on a finished run, and the collection steps they size.
GROWABLE = {"stage1_episodes": ("stage1-A", "stage1-B"), "stage2_episodes": ("stage2",), "stage3_episodes": ("stage3",)}
SEED_OFFSET = {"stage1-A": 0, "stage1-B": 100, "stage2": 200, "stage3": 300}
# checkpoint -> (robot, stages, outcomes, fine-tuned from). Stage-1 demonstrations that failed are
# the demonstrator's own mistakes and are left out of pi_A1 and pi_B1; in Stage 2 and 3 the pair
# may fail through the deployed partner, and what the operator did against it is still the label
# to learn. The reader's outcome filter spans all stages, so pi_A3 would also read a failed
# Stage-1 demonstration (the committed run had none).
MODELS = {
    "pi_A1": ("A", ("stage1",), ("success",), None),
    "pi_B1": ("B", ("stage1",), ("success",), None),
    "pi_B2": ("B", ("stage2",), ("success", "failure"), None),
    "pi_A3": ("A", ("stage1", "stage3"), ("success", "failure"), "pi_A1"),
}
# The policies each later collection stage deploys, per robot.
DEPLOYED = {"stage2": {"A": "pi_A1"}, "stage3": {"A": "pi_A1", "B": "pi_B2"}}


def shown(setting: float) -> str:
    """A training setting as the redo record and errors name it: 5, 1e-05, True."""
    return str(setting) if isinstance(setting, bool) else f"{setting:g}"


def node_name(model: str) -> str:
    """The bus name of the policy node that serves a model's checkpoint (pi_A1: pi-A1)."""
    return model.replace("_", "-")


class Experiment:
    def __init__(self, config: ExperimentConfig, out: Console | None = None) -> None:
        if config.over_seeds:
            raise ValueError("an Experiment is one training seed's run: give it config.replicate(seed)")
        self.config = config
        self.train_seed = config.train_seeds[0]
        self.settings: Preset = config.settings()
        self.root = config.out
        self.dataset = self.root / "dataset"
        self.checkpoints = self.root / "checkpoints"
        self.out = out or Console(stderr=True)
        self.variation = config.variation
        if not (self.root / STATE_FILE).exists() and any(self.root.glob("train-seed-*")):
            raise ValueError(f"{self.root} holds an experiment over training seeds; give its --train-seeds")
        self.root.mkdir(parents=True, exist_ok=True)
        self._grown: dict[str, int] = {}  # preset field -> the episodes this folder's stages had
        self._changed: dict[str, float] = {}  # preset field (RETRAINED) -> the value its steps had
        self.state = self._load_state()
        # Wall time: what earlier sessions counted, plus this one's so far at every save, so a
        # session that is killed keeps the time it ran up to its last finished step.
        self._wall_before_s = float(self.state.get("wall_s", 0.0))
        self._session_started = time.monotonic()
        self._hosts: HostLink | None = None  # on the router while a run uses --hosts

    # ------------------------------------------------------------------ state (resume)
    def _load_state(self) -> dict[str, Any]:
        path = self.root / STATE_FILE
        record = {
            "task": self.config.task,
            "backbone": self.config.backbone,
            "preset": asdict(self.settings),
            "variation": asdict(self.config.variation),
            "lockstep": self.config.lockstep,
            "cameras": list(self.config.cameras),
            "train_seed": self.train_seed,
        }
        if not path.exists():
            return {**record, "steps": {}}
        state = json.loads(path.read_text())
        state.setdefault("lockstep", False)  # written before lockstep existed
        state.setdefault("cameras", [])  # before cameras: state only
        state.setdefault("train_seed", 0)  # before it could be set: TrainConfig's default
        state.get("preset", {}).setdefault("patience", 0)  # before early stopping: every step trained
        state.get("preset", {}).setdefault("intervention_weight", 5.0)  # before it could be set: the default
        state.get("preset", {}).setdefault("intervention_ticks", 0)  # before it could be set: per tick
        state.get("preset", {}).setdefault("finetune_lr", 1e-4)  # before it could be set: the trainer's
        state.get("preset", {}).setdefault("lead_in", True)  # before it could be set: always
        state.get("preset", {}).setdefault("stage3_pause_known", True)  # likewise
        state.get("preset", {}).setdefault("stage3_reaction_s", 0.0)  # likewise: at the pause's first tick
        state.get("preset", {}).setdefault("stage3_pause_while_moving", False)  # likewise: at the checkpoint
        state.get("preset", {}).setdefault("approved_weight", 0.0)  # likewise: no policy tick a label
        for name in RETRAINED:
            had, now = state.get("preset", {})[name], getattr(self.settings, name)
            if getattr(self.config, name) is None:
                # Not asked for: the folder keeps what it was trained with, whatever the preset's
                # default is today, so resuming an older run never retrains it behind one's back.
                self.settings = replace(self.settings, **{name: had})
                record["preset"][name] = had
            elif now != had:
                self._changed[name] = had
                state["preset"][name] = now
        # More rollouts extend the evals of a finished run, more episodes a collection stage (and
        # what was built on it is done again, run()); fewer would not undo the recorded ones.
        for name in ("rollouts", *GROWABLE):
            had, now = state.get("preset", {}).get(name, getattr(self.settings, name)), getattr(self.settings, name)
            if now < had:
                what = "rollouts per pipeline" if name == "rollouts" else name.replace("_", " ")
                raise ValueError(f"{self.root} holds {had} {what}; --{name.replace('_', '-')} may grow, not shrink")
            if now > had and name in GROWABLE:
                self._grown[name] = had
            state.get("preset", {})[name] = now
        mismatched = [key for key, value in record.items() if json.loads(json.dumps(value)) != state.get(key)]
        if mismatched:
            raise ValueError(
                f"{self.root} holds an experiment with other {', '.join(mismatched)}: {state.get(mismatched[0])};"
                " give another --out or the same options"
            )
        return state

    def resuming_config(self) -> ExperimentConfig:
        """This run's options with the training settings it keeps from its folder (RETRAINED, not
        given this time) written out where they are not the preset's default: its command line then
        makes the same run in a new folder too."""
        default = PRESETS[self.config.preset]
        kept = {
            name: getattr(self.settings, name)
            for name in RETRAINED
            if getattr(self.config, name) is None and getattr(self.settings, name) != getattr(default, name)
        }
        return replace(self.config, **kept)

    def _save(self) -> None:
        self.state["wall_s"] = round(self._wall_before_s + time.monotonic() - self._session_started, 1)
        path = self.root / STATE_FILE
        partial = path.with_suffix(".partial")
        partial.write_text(json.dumps(self.state, indent=2) + "\n")
        os.replace(partial, path)

    def _step(self, name: str, run: Callable[[], dict[str, Any] | None]) -> None:
        step = self.state["steps"].get(name, {})
        if step.get("done") and step.get("rollouts", self.settings.rollouts) >= self.settings.rollouts:
            self.out.print(f"[dim]{name}: done before, reused[/dim]")
            return
        self.out.rule(name)
        started, code = time.monotonic(), code_version()  # as the step's processes start
        result = run() or {}
        seconds = round(time.monotonic() - started, 1)
        if step.get("grown"):  # a grown stage: its earlier episodes' code and time count too
            earlier = step.get("code", "not recorded")
            code = code if earlier == code else f"{earlier}, then {code}"
            seconds = round(seconds + step.get("seconds", 0.0), 1)
        self.state["steps"][name] = {"done": True, "seconds": seconds, "code": code, **result}
        self._save()

    # ------------------------------------------------------------------ the whole run
    def plan(
        self, ablations: bool | None = None
    ) -> list[tuple[str, tuple[str, ...], Callable[[], dict[str, Any] | None]]]:
        """Every step of this run in its order (with the ablations' steps if `ablations`, by
        default as configured): its name, the steps whose results it uses, and what it does."""
        ablations = self.config.ablations if ablations is None else ablations
        s = self.settings
        steps: list[tuple[str, tuple[str, ...], Callable[[], dict[str, Any] | None]]] = []
        for robot in ("A", "B"):
            steps.append((f"stage1-{robot}", (), lambda r=robot: self._collect_stage1(r, s.stage1_episodes)))

        def train(model: str, total: int) -> None:
            robot, stages, _, init = MODELS["pi_A1" if model in ABLATIONS else model]
            needs = tuple(f"stage1-{robot}" if stage == "stage1" else stage for stage in stages)
            needs += (f"train {init}",) if init else ()
            steps.append((f"train {model}", needs, lambda: self._train(model, total)))

        def collect(stage: str, total: int) -> None:
            needs = tuple(f"train {model}" for model in DEPLOYED[stage].values())
            steps.append((stage, needs, lambda: self._collect_policy_stage(stage, total)))

        train("pi_A1", s.train_steps)
        train("pi_B1", s.train_steps)
        collect("stage2", s.stage2_episodes)
        train("pi_B2", s.train_steps)
        collect("stage3", s.stage3_episodes)
        train("pi_A3", s.finetune_steps)
        for model in ABLATIONS if ablations else ():
            train(model, s.train_steps)
        for pipeline in self.evaluated(ablations):
            needs = tuple(f"train {part.removesuffix('.pt')}" for part in pipeline.parts if part.endswith(".pt"))
            steps.append((f"eval {pipeline.key}", needs, lambda p=pipeline: self._evaluate(p)))
        return steps

    def run(self) -> dict[str, object]:
        every_step = {name: needs for name, needs, _ in self.plan(ablations=True)}  # all this folder may hold
        if self.config.redo:
            self._redo(list(self.config.redo), built_on(list(self.config.redo), every_step))
        if self._grown:  # a grown stage goes on from its episodes; what was built on it is redone
            grown = [step for name in self._grown for step in GROWABLE[name]]
            asked = [f"{name} {had} -> {getattr(self.settings, name)}" for name, had in self._grown.items()]
            self._redo(asked, [step for step in built_on(grown, every_step) if step not in grown])
            for step in grown:  # done again: it goes on from its episodes
                if step in self.state["steps"]:
                    self.state["steps"][step] |= {"done": False, "grown": True}
            self._grown = {}
            self._save()
        if self._changed:  # a training setting changed: its steps and what was built on them redone
            retrained = [step for name in self._changed for step in RETRAINED[name]]
            asked = [
                f"{name} {shown(had)} -> {shown(getattr(self.settings, name))}" for name, had in self._changed.items()
            ]
            self._redo(asked, built_on(retrained, every_step))  # saves the state
            self._changed = {}
        plan = self.plan()
        if self.config.only:
            wanted = set(needed_for(list(self.config.only), {name: needs for name, needs, _ in plan}))
            plan = [step for step in plan if step[0] in wanted]
        if self.config.hosts:
            self._hosts = HostLink(self.config.bus, experiment_name())
        try:
            if self._hosts is not None:
                self._hosts.wait_hosts(self.config.hosts)
            for name, _, action in plan:
                self._step(name, action)
        finally:
            if self._hosts is not None:
                self._hosts.close()
                self._hosts = None
        self._save()
        return self.report()

    def _redo(self, asked: list[str], stale: list[str]) -> None:
        """Forget the `stale` steps (asked for as `asked`); their files move aside (redo.py)."""
        evals = {pipeline.method: f"eval {pipeline.key}" for pipeline in self.evaluated(ablations=True)}

        def belongs_to(info: EpisodeInfo) -> str | None:
            if info.stage == "stage1":
                return f"stage1-{info.teleoperated}"
            return evals.get(method_of(info)) if info.stage == "eval" else info.stage

        def checkpoint_of(step: str) -> Path | None:
            return self._checkpoint(step.removeprefix("train ")) if step.startswith("train ") else None

        moved = supersede(self.root, stale, self.state, self._episodes(), belongs_to, checkpoint_of)
        self.state.setdefault("redone", []).append(
            {
                "asked": asked,
                "steps": moved.steps,
                "at": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
                "code": code_version(),
                "superseded": str(moved.folder.relative_to(self.root)),
            }
        )
        self._save()
        self.out.print(
            f"redo: {', '.join(moved.steps)} forgotten; {moved.episodes} episodes and {moved.checkpoints} "
            f"checkpoints moved to {moved.folder}"
        )

    def evaluated(self, ablations: bool | None = None) -> list[Pipeline]:
        """The three pipelines, the scripted pair (unless turned off), each Stage-1 policy alone and
        the ablations (if `ablations`, by default as configured)."""
        ablations = self.config.ablations if ablations is None else ablations
        return [
            *PIPELINES,
            *([SCRIPTED] if self.config.scripted_reference else []),
            *SOLO,
            *(ABLATED if ablations else ()),
        ]

    # ------------------------------------------------------------------ processes
    def _stack(self, name: str, human_for: str, host: str = "") -> AbstractContextManager[Stack]:
        """A stack for `name` (the compliant partner replacing `human_for`): here, or on `host`."""
        c = self.config
        sim = SimArgs(c.task, human_for, cameras=bool(c.cameras), lockstep=c.lockstep)
        logs = self.root / "logs"
        if not host:
            return local_stack(name, sim, self.dataset, logs, self.out.print)
        assert self._hosts is not None, "hosts are reached only while run() holds the link"
        return hosted_stack(name, host, self._hosts, sim, self.dataset, logs, self.out.print)

    def _fan_out(self, name: str, human_for: str, seeds: list[int], work: ShareWork) -> None:
        """`work` over `seeds`, shared round-robin among the --backends stacks here and the --hosts
        stacks (each a simulator, a console recording into the one dataset, and the policy nodes
        `work` starts), each stack in its own thread. Ctrl-C (or SIGTERM) cancels every share: the
        rollout under way in each ends as aborted, a collected episode is finished first."""
        places = [""] * self.config.backends + list(self.config.hosts)
        shares = [(place, share) for k, place in enumerate(places) if (share := seeds[k :: len(places)])]
        cancel = threading.Event()
        if len(places) == 1:
            with self._stack(name, human_for, places[0]) as stack:
                work(stack, seeds, self.out, cancel)
            return
        errors: list[BaseException] = []

        def run_share(k: int, place: str, share: list[int]) -> None:
            try:
                with self._stack(f"{name}-{k + 1}", human_for, place) as stack:
                    work(stack, share, Console(stderr=True, quiet=self.out.quiet), cancel)  # one live display each
            except BaseException as error:  # the others stop too; the first error is raised
                errors.append(error)
                cancel.set()

        threads = [
            threading.Thread(target=run_share, args=(k, place, share), name=f"{name}-{k + 1}", daemon=True)
            for k, (place, share) in enumerate(shares)
        ]
        for thread in threads:
            thread.start()
        try:
            for thread in threads:
                while thread.is_alive():
                    thread.join(0.2)
        except KeyboardInterrupt:
            cancel.set()
            for thread in threads:
                thread.join(timeout=120)
            raise
        if errors:
            raise errors[0]

    def _checkpoint(self, model: str) -> Path:
        return self.checkpoints / f"{model}.pt"

    def _start_policies(self, stack: Stack, nodes: dict[str, tuple[str, str]]) -> None:
        """robot -> (node name, model); no model: the task's scripted policy."""
        stack.start_policies(
            [
                PolicySpec(robot, name, self._checkpoint(model) if model else None, "" if model else self.config.task)
                for robot, (name, model) in nodes.items()
            ]
        )

    # ------------------------------------------------------------------ collection
    def _episodes(self) -> list[EpisodeInfo]:
        return list_episodes(self.dataset)[0] if self.dataset.exists() else []

    def _finished(self, key: str) -> list[EpisodeInfo]:
        """The dataset's finished episodes of a collection step (the recordings are the truth: an
        episode recorded just before a kill counts even if experiment.json missed it)."""
        infos = self._episodes()
        stage, _, robot = key.partition("-")
        return [
            info
            for info in infos
            if info.stage == stage
            and info.task == self.config.task
            and info.outcome in DECIDED
            and (not robot or info.teleoperated == robot)
        ]

    def _collect(
        self,
        key: str,
        total: int,
        human_for: str,
        models: dict[str, str],
        collect: Callable[[Collector, dict[str, str], int], CollectedEpisode],
    ) -> dict[str, Any]:
        """Episodes of a collection step for the seeds it has not recorded yet: its policy nodes
        (robot -> model) and a collector on each stack, `collect(collector, nodes, seed)` each."""
        base = self.config.collect_seed + SEED_OFFSET[key]
        done = {int(info.meta["seed"]) for info in self._finished(key) if "seed" in info.meta}
        pending = [base + i for i in range(total) if base + i not in done]

        def share(stack: Stack, seeds: list[int], out: Console, cancel: threading.Event) -> None:
            nodes = {robot: node_name(model) for robot, model in models.items()}
            self._start_policies(stack, {robot: (nodes[robot], model) for robot, model in models.items()})
            collector = self._collector(
                stack.bus, ("A", "B") if models else (key.removeprefix("stage1-"),), tuple(nodes.values())
            )
            try:
                for seed in seeds:
                    if cancel.is_set():
                        return
                    started = time.monotonic()
                    episode = collect(collector, nodes, seed)
                    extra = f", corrections: {', '.join(episode.corrections) or 'none'}" if key == "stage3" else ""
                    out.print(
                        f"{key}: episode {seed - base + 1}/{total} (#{episode.index}, seed {seed}) {episode.outcome}, "
                        f"{len(episode.reached)} checkpoints{extra}, {time.monotonic() - started:.1f} s"
                    )
            finally:
                collector.close()

        if pending:
            self._fan_out(key, human_for, pending, share)
        kept = self._finished(key)
        return {"episodes": len(kept), "successes": sum(i.outcome == "success" for i in kept)}

    def _collector(self, bus: Bus, robots: tuple[str, ...], policies: tuple[str, ...] = ()) -> Collector:
        c = self.config
        collector = Collector(bus, c.task, self.settings.timeout_s, c.perturbation, lockstep=c.lockstep)
        collector.wait_console(robots, policies)
        return collector

    def _collect_stage1(self, robot: str, total: int) -> dict[str, Any]:
        other = "B" if robot == "A" else "A"
        return self._collect(f"stage1-{robot}", total, other, {}, lambda c, _nodes, seed: c.stage1(robot, seed))

    def _collect_policy_stage(self, stage: str, total: int) -> dict[str, Any]:
        v = self.variation

        def collect(collector: Collector, nodes: dict[str, str], seed: int) -> CollectedEpisode:
            vary_a = draw_variation(seed, "A", v.speed_spread, v.max_delay_ticks, v.noise_std)
            if stage == "stage2":
                return collector.stage2(seed, nodes["A"], vary_a)
            vary_b = draw_variation(seed, "B", v.speed_spread, v.max_delay_ticks, v.noise_std)
            schedule = self.config.stage3_pause_checkpoints()
            pause_at = schedule[(seed - self.config.collect_seed - SEED_OFFSET[stage]) % len(schedule)]
            policies, variations = (nodes["A"], nodes["B"]), (vary_a, vary_b)
            settings = self.settings
            pause = Stage3Pause(
                pause_at,
                self.config.stage3_pause_s,
                settings.stage3_pause_known,
                settings.stage3_reaction_s,
                settings.stage3_pause_while_moving,
            )
            return collector.stage3(seed, policies, variations, pause)

        return self._collect(stage, total, "", DEPLOYED[stage], collect)

    # ------------------------------------------------------------------ training
    def _train(self, model: str, steps: int) -> dict[str, Any]:
        from policies.train_config import TrainConfig
        from policies.training import train

        robot, stages, outcomes, init = MODELS["pi_A1" if model in ABLATIONS else model]
        ablation = ABLATIONS.get(model, {})
        out = self._checkpoint(model)
        config = TrainConfig(
            dataset=self.dataset,
            out=out,
            robot=robot,
            stages=stages,
            tasks=(self.config.task,),
            outcomes=outcomes,
            backbone=self.config.backbone,
            cameras=tuple(self.config.cameras),
            chunk=self.settings.chunk,
            steps=steps,
            patience=self.settings.patience,
            d_model=self.settings.d_model,
            intervention_weight=self.settings.intervention_weight,
            intervention_ticks=self.settings.intervention_ticks,
            lead_in=self.settings.lead_in,
            approved_weight=self.settings.approved_weight,
            history_token=ablation.get("history_token", True),
            cascaded_head=ablation.get("cascaded_head", True),
            init=None if init is None else self._checkpoint(init),
            lr=TrainConfig.lr if init is None else self.settings.finetune_lr,  # the class default: training's
            seed=self.train_seed,
        )
        started = time.monotonic()
        result = train(config)
        last = result.history[-1]
        self.out.print(
            f"{model}: {result.samples} samples, {result.steps_run}/{steps} steps (kept {result.best_step}), "
            f"loss {last['loss']:.4f}, held-out {last['heldout_loss']:.4f}, {time.monotonic() - started:.0f} s"
        )
        return {
            "checkpoint": str(out),
            "samples": result.samples,
            "steps": steps,
            "steps_run": result.steps_run,
            "best_step": result.best_step,
            "loss": last["loss"],
            "heldout_loss": None if last["heldout_loss"] != last["heldout_loss"] else last["heldout_loss"],
            "heldout_episodes": result.heldout_episodes,
        }

    # ------------------------------------------------------------------ evaluation
    def _eval_seeds_done(self, pipeline: Pipeline) -> set[int]:
        """The seeds of the pipeline's finished rollouts (an aborted one is run again)."""
        infos = self._episodes()
        return {
            int(i.meta["seed"])
            for i in infos
            if i.stage == "eval" and i.outcome in DECIDED and method_of(i) == pipeline.method and "seed" in i.meta
        }

    def _evaluate(self, pipeline: Pipeline) -> dict[str, Any]:
        done = self._eval_seeds_done(pipeline)
        pending = [seed for seed in self.config.eval_seeds(self.settings.rollouts) if seed not in done]
        if pending:
            self._fan_out(
                f"eval-{pipeline.key}",
                pipeline.partner_for,
                pending,
                lambda stack, seeds, out, cancel: self._eval_share(pipeline, stack, seeds, out, cancel),
            )
        return {"rollouts": len(self._eval_seeds_done(pipeline))}

    def _eval_share(
        self,
        pipeline: Pipeline,
        stack: Stack,
        seeds: list[int],
        out: Console,
        cancel: threading.Event,
    ) -> None:
        """The rollouts of `seeds` on one stack: the pipeline's policy nodes, then the eval runner."""
        v = self.variation
        names = []
        nodes: dict[str, tuple[str, str]] = {}
        for robot, part in (("A", pipeline.policy_a), ("B", pipeline.policy_b)):
            model = part.removesuffix(".pt") if part.endswith(".pt") else ""  # else a scripted policy's name
            name = node_name(model) if model else part
            if part:
                nodes[robot] = (name, model)
            names.append(name)
        self._start_policies(stack, nodes)
        config = EvalConfig(
            policy_a=names[0],
            policy_b=names[1],
            seeds=seeds,
            perturbation=self.config.perturbation,
            pause=[] if pipeline.partner_for else self.config.eval_pauses(),  # the partner cannot be paused
            speed_spread=v.speed_spread,
            max_delay_ticks=v.max_delay_ticks,
            noise_std=v.noise_std,
            timeout_s=self.settings.timeout_s,
            lockstep=self.config.lockstep,
        )
        runner = EvalRunner(config, stack.bus, out, cancel=cancel)
        try:
            runner.run()
        finally:
            runner.close()

    # ------------------------------------------------------------------ report
    def report(self) -> dict[str, object]:
        # Nothing evaluated yet (--only without an eval): the report says so in its cells.
        try:
            episodes = dataset_episodes(MetricsConfig(self.dataset), self.out, required=False)
        except DatasetError:  # nothing recorded yet
            episodes = []
        rows = compute(episodes)
        sections = self._sections(rows, episodes)
        record = write_report(self.root, rows, self.config.task, self.evaluated(), self._header(), sections)
        self.out.print(f"experiment: wrote {self.root / 'report.md'}")
        return record

    def _header(self) -> list[str]:
        c, s = self.config, self.settings
        return [
            f"# SAI curriculum: {c.task}, {c.backbone}, preset {c.preset}",
            "",
            f"- Command: `{command_line(self.resuming_config())}`",
            f"- Machine: {machine()}",
            f"- Wall time: {self.state.get('wall_s', 0.0) / 60:.1f} min over all sessions of this run",
            "- Code: " + self._code_summary(),
            *(
                f"- Redone: {', '.join(r['steps'])} (asked: {', '.join(r['asked'])}) at {r['at']} with code "
                f"{r['code']}; the earlier results are in {r['superseded']}/"
                for r in self.state.get("redone", [])
            ),
            f"- Settings: {json.dumps(asdict(s))}",
            "- Observation: state" + (f" and cameras {', '.join(c.cameras)}" if c.cameras else " only"),
            f"- Training: seed {self.train_seed}; " + self._training_summary(),
            "- Pacing: "
            + ("lockstep (simulated time; every tick waits for every node)" if c.lockstep else "real time"),
            f"- Eval: {s.rollouts} rollouts per pipeline, seeds {c.eval_seed}..{c.eval_seed + s.rollouts - 1}, "
            f"perturbation {c.perturbation:g}, pauses {', '.join(c.eval_pauses())}, each policy's speed "
            f"1 +- {self.variation.speed_spread:g}, start 0..{self.variation.max_delay_ticks} ticks late, "
            f"noise {self.variation.noise_std:g} (drawn per seed: the same for every pipeline)",
        ]

    def _code_summary(self) -> str:
        """Each commit the steps ran with, and which steps."""
        by_code: dict[str, list[str]] = {}
        for name, step in self.state["steps"].items():
            by_code.setdefault(step.get("code", "not recorded"), []).append(name)
        return "; ".join(f"{code} ({', '.join(names)})" for code, names in by_code.items()) or "no step yet"

    def _training_summary(self) -> str:
        """Per model: steps run of those asked and the step whose weights were kept."""
        parts = []
        for model in [*MODELS, *ABLATIONS]:
            step = self.state["steps"].get(f"train {model}", {})
            if step.get("done"):
                ran = step.get("steps_run", step["steps"])  # runs from before early stopping ran all
                parts.append(f"{model} {ran}/{step['steps']} steps (kept {step.get('best_step', ran)})")
        return ", ".join(parts) or "none yet"

    def _solo_table(self, rows: list[MetricRow]) -> list[str]:
        """Each Stage-1 policy with the compliant partner next to its demonstrator's success."""
        keyed = by_pipeline(rows, self.config.task, list(SOLO))
        lines = [
            "| Policy | Success | Its demonstrator in Stage 1 | Ratio | At least 90% of it |",
            "|---|---|---|---|---|",
        ]
        for pipeline, key in zip(SOLO, ("stage1-A", "stage1-B"), strict=True):
            row = keyed.get(pipeline.key)
            demos = self._finished(key)
            demo_rate = sum(i.outcome == "success" for i in demos) / len(demos) if demos else 0.0
            demo_cell = f"{100 * demo_rate:.1f}% ({sum(i.outcome == 'success' for i in demos)}/{len(demos)})"
            if not demos:  # not collected in this run (`--only` without it): no rate, not 0%
                demo_cell = "-"
            if row is None or row.rollouts == 0 or demo_rate == 0:
                lines.append(f"| {pipeline.title} | {cell(row, 'success')} | {demo_cell} | - | - |")
                continue
            ratio = row.successes / row.rollouts / demo_rate
            planned = self.settings.rollouts
            verdict = "yes" if ratio >= 0.9 else "no"
            if row.rollouts < planned:  # a stopped eval: the verdict waits for every rollout
                verdict = f"not yet: {row.rollouts} of {planned} rollouts"
            lines.append(f"| {pipeline.title} | {cell(row, 'success')} | {demo_cell} | {ratio:.2f} | {verdict} |")
        return lines

    def _sections(
        self, rows: list[MetricRow], episodes: list[tuple[EpisodeInfo, EpisodeLabels, str]]
    ) -> list[tuple[str, list[str]]]:
        steps = self.state["steps"]
        data = ["| Stage | Episodes | Successful | Interventions | Minutes |", "|---|---|---|---|---|"]
        for key in SEED_OFFSET:
            kept = self._finished(key)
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
            ("Each Stage-1 policy alone, with the compliant partner", self._solo_table(rows)),
            *(ablations if self.config.ablations else []),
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
        keyed = by_pipeline(rows, self.config.task, compared)
        lines = [
            "| Pipeline | Policies | Success | Phase Sync. | Yield/Wait | Premature release | Premature lowering |",
            "|---|---|---|---|---|---|---|",
        ]
        for pipeline in compared:
            found = self.execution_failures(pipeline, episodes)
            released = sum("A" in f.premature_release for f in found), sum("A" in f.held_lifted for f in found)
            lowered = sum(f.premature_lowering for f in found), sum(f.lifted for f in found)
            row = keyed.get(pipeline.key)
            metrics = " | ".join(cell(row, metric) for metric in ("success", "phase_sync", "yield_wait"))
            lines.append(
                f"| {pipeline.title} | {pipeline.method} | {metrics} | {fraction_cell(*released)} "
                f"| {fraction_cell(*lowered)} |"
            )
        return lines

    def execution_failures(
        self, pipeline: Pipeline, episodes: list[tuple[EpisodeInfo, EpisodeLabels, str]]
    ) -> list[ExecutionFailures]:
        """Each finished eval rollout of `pipeline`, judged for premature release and lowering."""
        return [
            execution_failures(info.path, self.config.task)
            for info, _, _ in episodes
            if info.stage == "eval" and info.outcome in DECIDED and method_of(info) == pipeline.method
        ]

    def _phase_table(self, episodes: list[tuple[EpisodeInfo, EpisodeLabels, str]]) -> list[str]:
        """Per pipeline, how many rollouts reached each phase checkpoint (in the task's order),
        from the labels the metrics were computed with."""
        names = [c.name for c in checkpoints(self.config.task)]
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
        for pipeline in self.evaluated():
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


def experiment_name() -> str:
    """This experiment on a router, as its hosts know it: machine and process."""
    return f"exp-{as_name(socket.gethostname())}-{os.getpid()}"


def _interrupt(*_: object) -> None:
    raise KeyboardInterrupt  # SIGTERM stops like Ctrl-C: the episode under way ends as aborted


def run_experiment(config: ExperimentConfig) -> None:
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        if config.over_seeds:
            from .over_seeds import run_over_seeds

            run_over_seeds(config)
            return
        record = Experiment(config).run()
    except (OperatorError, EvalError, ProcessError, BusError, HostError) as error:
        raise SystemExit(f"sai-console experiment: {error}\n(the same command resumes from here)") from None
    except KeyboardInterrupt:  # Ctrl-C or SIGTERM: a stop asked for, not a crash to trace
        print("sai-console experiment: stopped (the same command resumes from here)", file=sys.stderr, flush=True)
        raise SystemExit(130) from None
    for key, row in record["pipelines"].items():  # type: ignore[union-attr]
        success = row["success"]
        print(f"experiment: {key}: success {success['count']}/{success['total']}", flush=True)
