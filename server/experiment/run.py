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

import os
import signal
import socket
import sys
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Any

from rich.console import Console

from datastore.catalog import EpisodeInfo, list_episodes
from server.eval.config import EvalConfig
from server.eval.metrics import DECIDED
from server.eval.proposals import method_of
from server.eval.runner import EvalError, EvalRunner
from server.eval.variation import draw_variation
from server.protocol.bus import Bus, BusError
from server.protocol.checks import as_name
from server.teleop.scripted_operator import OperatorError

from .code_version import code_version
from .collect import CollectedEpisode, Collector, Stage3Pause
from .config import ExperimentConfig, Preset
from .curriculum import DEPLOYED, GROWABLE, MODELS, RETRAINED, SEED_OFFSET, node_name
from .processes import ProcessError, SimArgs
from .redo import supersede
from .report import (
    ABLATED,
    ABLATIONS,
    PIPELINES,
    SCRIPTED,
    SOLO,
    Pipeline,
)
from .run_report import RunReport
from .run_state import STATE_FILE, load_state, resuming_config, save_state
from .stacks import HostError, HostLink, PolicySpec, Stack, hosted_stack, local_stack
from .step_graph import built_on, needed_for
from .train_step import train_model

# One stack's share of a fanned-out step: (the stack, its seeds, its output, cancel).
ShareWork = Callable[[Stack, list[int], Console, threading.Event], None]


def shown(setting: float) -> str:
    """A training setting as the redo record and errors name it: 5, 1e-05, True."""
    return str(setting) if isinstance(setting, bool) else f"{setting:g}"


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
        loaded = load_state(self.root, config, self.settings, self.train_seed)
        self.state, self.settings = loaded.state, loaded.settings
        self._grown = loaded.grown  # preset field -> the episodes this folder's stages had
        self._changed = loaded.changed  # preset field (RETRAINED) -> the value its steps had
        # Wall time: what earlier sessions counted, plus this one's so far at every save, so a
        # session that is killed keeps the time it ran up to its last finished step.
        self._wall_before_s = float(self.state.get("wall_s", 0.0))
        self._session_started = time.monotonic()
        self._hosts: HostLink | None = None  # on the router while a run uses --hosts

    def resuming_config(self) -> ExperimentConfig:
        return resuming_config(self.config, self.settings)

    def _save(self) -> None:
        self.state["wall_s"] = round(self._wall_before_s + time.monotonic() - self._session_started, 1)
        save_state(self.root, self.state)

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
            return self.checkpoint(step.removeprefix("train ")) if step.startswith("train ") else None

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

    def report(self) -> dict[str, object]:
        return RunReport(self).write()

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

    def checkpoint(self, model: str) -> Path:
        return self.checkpoints / f"{model}.pt"

    def _start_policies(self, stack: Stack, nodes: dict[str, tuple[str, str]]) -> None:
        """robot -> (node name, model); no model: the task's scripted policy."""
        stack.start_policies(
            [
                PolicySpec(robot, name, self.checkpoint(model) if model else None, "" if model else self.config.task)
                for robot, (name, model) in nodes.items()
            ]
        )

    # ------------------------------------------------------------------ collection
    def _episodes(self) -> list[EpisodeInfo]:
        return list_episodes(self.dataset)[0] if self.dataset.exists() else []

    def finished(self, key: str) -> list[EpisodeInfo]:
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
        done = {int(info.meta["seed"]) for info in self.finished(key) if "seed" in info.meta}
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
        kept = self.finished(key)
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
        return train_model(self, model, steps)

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
