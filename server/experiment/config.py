"""`sai-console experiment` options and its presets, from a tiny one (minutes, for tests) to the
paper's protocol (30 rollouts per pipeline). Light: the CLI imports this on every start."""

from __future__ import annotations

import math
import socket
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

from server.eval.checkpoints import checkpoints
from server.eval.config import PausePlan
from server.protocol.bus_config import DEFAULT_ENDPOINT, BusConfig
from server.protocol.checks import NAME, as_name


@dataclass(frozen=True)
class Preset:
    stage1_episodes: int  # demonstrations per robot, with the compliant partner
    stage2_episodes: int  # B teleoperated against the deployed pi_A(1)
    stage3_episodes: int  # joint rollouts of pi_A(1) + pi_B(2) watched by the corrector
    train_steps: int  # pi_A(1), pi_B(1), pi_B(2)
    finetune_steps: int  # pi_A(3), fine-tuned from pi_A(1)
    chunk: int  # action horizon K
    d_model: int | None  # transformer width (None: the backbone's cpu preset)
    rollouts: int  # per pipeline
    timeout_s: float  # per rollout and per collected episode
    patience: int  # early stop after this many reports without a better held-out loss; 0: off
    intervention_weight: float = 5.0  # pi_A(3)'s loss weight of a Stage-3 tick a person corrected
    # > 0: a longer intervention shares weight x this many ticks; 0: per tick. 50 and 1e-5 placed
    # the painting 72/90 over three ACT training seeds, against 10/90 with 0 and 1e-4, and the
    # tablecloth 30/30 against 0/30 (docs/experiments/): a hold of hundreds of ticks no longer
    # outweighs the demonstrations, and the fine-tune stays near pi_A(1).
    intervention_ticks: int = 50
    finetune_lr: float = 1e-5  # pi_A(3)'s learning rate, from pi_A(1)'s weights (training's own is 1e-4)
    lead_in: bool = True  # pi_A(3) also learns an intervention from the policy's ticks just before it
    stage3_pause_known: bool = True  # the Stage-3 corrector is told B is paused (a person who pressed Pause knows)
    stage3_reaction_s: float = 0.0  # ... and steps in on the pause this long after it began
    stage3_pause_while_moving: bool = False  # B is paused after its checkpoint only once A's base moves
    approved_weight: float = 0.0  # pi_A(3) also learns Stage 3's policy ticks a person let run, at this weight


# Stage 3 collects about 30% as many episodes as Stage 1 gave robot A (the paper's ratio).
PRESETS: dict[str, Preset] = {
    "tiny": Preset(2, 2, 1, 30, 20, 20, 32, 2, 16.0, 0),
    "small": Preset(10, 10, 3, 3000, 1500, 100, None, 10, 30.0, 0),
    "paper": Preset(20, 20, 6, 8000, 4000, 100, None, 30, 30.0, 4),
}

# Eval: partner pauses at fixed checkpoints (the Yield/Wait opportunities), the same in every
# rollout of every pipeline.
EVAL_PAUSES = {"painting": ("enter_path:B:1.0",), "tablecloth": ("grasp:B:1.0",)}
# The simulator's cameras a policy can learn from: the shared top view and each robot's wrists.
CAMERAS = ("top", "left_wrist", "right_wrist")


@dataclass
class HostConfig:
    """`sai-console host`: runs simulator stacks on this machine for experiments on others."""

    name: str = field(default_factory=lambda: as_name(socket.gethostname()))
    """This host's name on the bus (an experiment's --hosts names it); default: the machine's."""
    bus: BusConfig = field(default_factory=lambda: BusConfig(connect=[DEFAULT_ENDPOINT], mode="client"))
    """The Zenoh router the experiments are on."""
    workdir: Path = Path("sai-host")
    """Where the checkpoints sent here (under their sha256) and the logs of the stacks' nodes go."""
    max_stacks: int = 4
    """Stacks run at once; a request for one more is refused as busy."""
    owner_wait_s: float = 10.0
    """A stack whose experiment's liveliness token this host has not seen within this long of
    the stack's start is stopped: the experiment died while its start was on the way."""

    def __post_init__(self) -> None:
        if not NAME.fullmatch(self.name):
            raise ValueError(f"host name {self.name!r} must match {NAME.pattern}")
        if self.max_stacks < 1:
            raise ValueError("max_stacks must be at least 1")
        if not (math.isfinite(self.owner_wait_s) and self.owner_wait_s > 0):
            raise ValueError("owner_wait_s must be a positive number of seconds")


@dataclass(frozen=True)
class Variation:
    """A deployed policy's variation, drawn per episode from its seed: Stage 2 varies pi_A(1),
    Stage 3 both policies, eval both robots of every pipeline alike (within the console's Stage-2
    bounds)."""

    speed_spread: float = 0.15
    """Each policy plays at a speed uniform in 1 +- this."""
    max_delay_ticks: int = 15
    """Each policy starts 0..this many control ticks late."""
    noise_std: float = 0.0
    """Gaussian action noise per dim and tick. Off by default: white noise of 0.005 already
    trips the scripted pair's torque-based partner-lag check, and the reference row then
    waits forever."""


@dataclass
class ExperimentConfig:
    out: Path
    """Folder for everything: dataset/, checkpoints/, logs/, report.md, experiment.json. Run
    the same command again to resume: finished steps are reused, not redone."""
    task: Literal["painting", "tablecloth"] = "painting"
    backbone: Literal["act", "diffusion"] = "act"
    preset: Literal["tiny", "small", "paper"] = "small"
    stage1_episodes: int | None = None
    """Override the preset's demonstrations per robot. Each stage's episodes may grow on a
    finished run: the stage goes on from its episodes, and what was built on it is done again."""
    stage2_episodes: int | None = None
    stage3_episodes: int | None = None
    train_steps: int | None = None
    finetune_steps: int | None = None
    patience: int | None = None
    """Override the preset's early stop: reports (every 5% of the steps) without a better
    held-out loss before a training step ends, keeping its best weights; 0 trains every step."""
    rollouts: int | None = None
    """Override the preset's rollouts per pipeline."""
    intervention_weight: float | None = None
    """Override the preset's weight (5) of a corrected Stage-3 tick in pi_A(3)'s loss, against 1
    for a demonstration's tick. Changed on a finished run, pi_A(3) is trained again and SAI
    evaluated again (the earlier ones moved aside, as by --redo). Not given, a run folder keeps
    the value it has (this and the next two)."""
    intervention_ticks: int | None = None
    """Override the preset's sharing of the weight (50): an intervention longer than N ticks
    shares the weight of N among its ticks, so a long hold weighs no more than a short
    correction; 0 weighs every corrected tick alike. Changed on a finished run, pi_A(3) is
    trained again and SAI evaluated again."""
    finetune_lr: float | None = None
    """Override the preset's learning rate of pi_A(3)'s fine-tuning from pi_A(1) (1e-5; every other
    policy trains at 1e-4). Changed on a finished run, pi_A(3) is trained again and SAI evaluated
    again."""
    lead_in: bool | None = None
    """Override the preset's Stage-3 lead-in (on): pi_A(3) also learns each intervention's labels
    from the policy's own ticks just before it, whose chunks reach into it; --lead-in False: only
    from the ticks the corrector drove (datastore/reader.py). Changed on a finished run, pi_A(3) is
    trained again and SAI evaluated again."""
    stage3_pause_known: bool | None = None
    """Override the preset's telling the Stage-3 corrector that B is paused (on: a person who
    pressed Pause knows at once); --stage3-pause-known False: to it B has stalled by itself, seen
    once B's base and arms have been still for STALL_S (0.3 s); in the painting's carry, where A
    drags B's arms, never. Changed on a finished run, Stage 3 is collected again (and pi_A(3)
    trained and SAI evaluated again)."""
    stage3_reaction_s: float | None = None
    """Override the preset's reaction time of the Stage-3 corrector to a pause it is told of (0 s:
    it stops A at the pause's first tick, before anything of the pause reaches A's own state);
    with 0.3, A carries on for 0.3 s, dragging B, and its corrections begin at states whose arm
    torques show the stopped partner. Below 1 s. Changed on a finished run, Stage 3 is collected
    again (and pi_A(3) trained and SAI evaluated again)."""
    stage3_pause_while_moving: bool | None = None
    """Override the preset's (off): Stage 3 pauses B after its checkpoint only once A's base is
    under way (moving over 0.03 m/s for 0.1 s), as a person testing whether A yields presses Pause
    while A carries on; a pause after the grasp or the lift then comes as A sets off with the
    board. Off, B is paused on the checkpoint's tick, where A may stand or still lift (a painting
    lifted inside the path reaches `enter_path` at the lift). Changed on a finished run, Stage 3
    is collected again (and pi_A(3) trained and SAI evaluated again)."""
    approved_weight: float | None = None
    """Override the preset's (0, off): pi_A(3) also learns, at this loss weight, the policy's own
    ticks of each successful Stage-3 episode, every dim, as the watching person's implicit approval
    (they let it run), except in the second before each intervention: a contrast for the
    corrections, what A did where nobody had to step in. Changed on a finished run, pi_A(3) is
    trained again and SAI evaluated again."""
    collect_seed: int = 0
    """Episode i of a stage resets the scene with collect_seed + i + the stage's offset
    (stage 1 A 0, stage 1 B 100, stage 2 200, stage 3 300)."""
    eval_seed: int = 1000
    """Rollout i of every pipeline resets with eval_seed + i: scenes no collection saw."""
    train_seeds: list[int] = field(default_factory=lambda: [0])
    """Seeds of the policies' training (initial weights, batches, dropout, held-out episodes).
    One seed: OUT is the run. Several: the whole curriculum runs once per seed in
    OUT/train-seed-K/ (its Stage 2 and 3 collected against that seed's policies, on the same
    scenes), and OUT/report.md compares the pipelines over the seeds, with intervals that count
    the spread between trainings, not only between rollouts."""
    perturbation: float = 1.0
    """Scale of the seeded object-pose perturbation at every reset."""
    pause: list[str] = field(default_factory=list)
    """Eval partner pauses CHECKPOINT:ROBOT:SECONDS; default: the task's (painting enter_path:B:1.0,
    tablecloth grasp:B:1.0)."""
    stage3_pause_s: tuple[float, float] = (0.6, 1.3)
    """Stage 3: B is paused once per episode, for a duration drawn from this range, after the
    checkpoints in turn (stage3_pause_checkpoints)."""
    variation: Variation = field(default_factory=Variation)
    cameras: list[str] = field(default_factory=list)
    """Cameras every policy learns from, besides its state (the simulator's: top, left_wrist,
    right_wrist): the simulator renders them in every step, the trainer reads their frames and
    each policy node subscribes to them; none (the default): state only."""
    scripted_reference: bool = True
    """Also evaluate the scripted pair (the demonstrators' policies) as a reference row."""
    ablations: bool = False
    """Also the paper's policy ablations (its Table 2): pi_A(1) trained again without the history
    token and with a flat head, each evaluated on the eval seeds alone with the compliant partner
    and with pi_B(2) and the eval's pauses, with premature release and premature lowering judged
    from the simulator's state."""
    redo: list[str] = field(default_factory=list)
    """Steps to do again, as the progress and experiment.json name them ("stage3", "train pi_A3",
    "eval sai"), after a fix to the code they ran: each is forgotten with every step built on it
    (redo stage3 also redoes train pi_A3 and eval sai), their episodes and checkpoints move to
    OUT/superseded/TIME/, and the run goes on as usual. It acts once: resume without it."""
    only: list[str] = field(default_factory=list)
    """Run only these steps and the steps they need, by the names the progress and
    experiment.json use: `--only "eval solo-A" "eval solo-B"` collects Stage 1 of both robots,
    trains pi_A1 and pi_B1 and evaluates each alone with the compliant partner. The report shows
    what has been evaluated; the same command without it goes on with the rest."""
    backends: int = 1
    """Simulator stacks (a simulator, a console and the step's policy nodes each, on this machine)
    that every collection and eval step shares its episodes among, round-robin by seed, in
    parallel. In lockstep each episode is the one a single stack records for its seed; only the
    wall time and the episodes' numbers (the order they finish in) change. Training picks its
    held-out episodes and batches by episode number, so a policy trained on a fanned-out
    collection is an equally good draw, not the same weights."""
    hosts: list[str] = field(default_factory=list)
    """`sai-console host` names to run stacks on as well, one stack per name (repeat a name for
    more), beside the --backends stacks here: the simulator and the step's policy nodes run on
    the host (checkpoints are sent to it over the bus), the stack's console here. Reached through
    the Zenoh router given by --bus (docs/protocol.md section 11)."""
    bus: BusConfig = field(default_factory=lambda: BusConfig(connect=[DEFAULT_ENDPOINT], mode="client"))
    """The Zenoh router the --hosts are on (used only with --hosts)."""
    lockstep: bool = False
    """Run every step in lockstep (docs/protocol.md section 10): the simulator advances tick by
    tick once the console, policy nodes and scripted operators have all answered, on simulated
    time; as fast as they allow, and each step repeats exactly for its seeds."""

    def __post_init__(self) -> None:
        for f in fields(self):
            if f.name.endswith(("_episodes", "_steps")) or f.name == "rollouts":
                value = getattr(self, f.name)
                if value is not None and value < 1:
                    raise ValueError(f"{f.name} must be at least 1")
        if not 0 <= self.backends <= 16 or not 1 <= self.backends + len(self.hosts) <= 64:
            raise ValueError("backends must be 0 to 16 (0 only with --hosts)")
        for host in self.hosts:
            if not NAME.fullmatch(host):
                raise ValueError(f"host name {host!r} must match {NAME.pattern}")
        if self.intervention_weight is not None and not (
            math.isfinite(self.intervention_weight) and 0 < self.intervention_weight <= 100
        ):
            raise ValueError("intervention_weight must be in (0, 100]")
        if self.intervention_ticks is not None and not 0 <= self.intervention_ticks <= 100_000:
            raise ValueError("intervention_ticks must be 0 (every corrected tick weighs alike) to 100000")
        if self.finetune_lr is not None and not (math.isfinite(self.finetune_lr) and 0 < self.finetune_lr <= 1):
            raise ValueError("finetune_lr must be in (0, 1]")
        if self.patience is not None and self.patience < 0:
            raise ValueError("patience must be 0 (off) or more")
        if self.approved_weight is not None and not (math.isfinite(self.approved_weight) and self.approved_weight >= 0):
            raise ValueError("approved_weight must be 0 (off) or more")
        if self.stage3_reaction_s is not None and not (
            math.isfinite(self.stage3_reaction_s) and 0 <= self.stage3_reaction_s < 1.0  # the corrector's GIVE_UP_S
        ):
            raise ValueError("stage3_reaction_s must be in [0, 1) s")
        low, high = self.stage3_pause_s
        if not (math.isfinite(low) and math.isfinite(high) and 0 < low <= high <= 60):
            raise ValueError("stage3_pause_s must be two seconds 0 < low <= high <= 60")
        for text in self.eval_pauses():
            PausePlan.parse(text, self.task)  # a clear error now rather than at the eval step
        if not self.train_seeds or len(set(self.train_seeds)) != len(self.train_seeds):
            raise ValueError("train_seeds must be one or more distinct seeds")
        if any(not 0 <= seed < 2**31 for seed in self.train_seeds):
            raise ValueError("train_seeds must be in [0, 2**31)")
        unknown = sorted(set(self.cameras) - set(CAMERAS))
        if unknown or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be distinct names from {', '.join(CAMERAS)}; got {' '.join(self.cameras)}")

    def settings(self) -> Preset:
        """The preset with this run's overrides."""
        overrides = {
            name: getattr(self, name)
            for name in ("stage1_episodes", "stage2_episodes", "stage3_episodes", "train_steps", "finetune_steps")
            if getattr(self, name) is not None
        }
        if self.rollouts is not None:
            overrides["rollouts"] = self.rollouts
        if self.patience is not None:
            overrides["patience"] = self.patience
        if self.intervention_weight is not None:
            overrides["intervention_weight"] = self.intervention_weight
        if self.intervention_ticks is not None:
            overrides["intervention_ticks"] = self.intervention_ticks
        if self.finetune_lr is not None:
            overrides["finetune_lr"] = self.finetune_lr
        if self.lead_in is not None:
            overrides["lead_in"] = self.lead_in
        if self.stage3_pause_known is not None:
            overrides["stage3_pause_known"] = self.stage3_pause_known
        if self.stage3_reaction_s is not None:
            overrides["stage3_reaction_s"] = self.stage3_reaction_s
        if self.stage3_pause_while_moving is not None:
            overrides["stage3_pause_while_moving"] = self.stage3_pause_while_moving
        if self.approved_weight is not None:
            overrides["approved_weight"] = self.approved_weight
        return replace(PRESETS[self.preset], **overrides)

    @property
    def over_seeds(self) -> bool:
        """Several training seeds: one run per seed under OUT, and a report over them."""
        return len(self.train_seeds) > 1

    def replicate(self, seed: int) -> ExperimentConfig:
        """The run of one training seed of an experiment over several: OUT/train-seed-K."""
        return replace(self, out=self.out / f"train-seed-{seed}", train_seeds=[seed])

    def eval_seeds(self, rollouts: int) -> list[int]:
        """Rollout i of every pipeline resets with eval_seed + i."""
        return [self.eval_seed + i for i in range(rollouts)]

    def eval_pauses(self) -> list[str]:
        return list(self.pause) or list(EVAL_PAUSES[self.task])

    def stage3_pause_checkpoints(self) -> list[str]:
        """Where Stage 3 pauses B, episode i after the i-th of these (cycling): every checkpoint
        but the last (a pause after it tests nothing), starting with the first eval pause of B,
        so that even a short Stage 3 has the operator's answer to the pause the eval tests."""
        names = [c.name for c in checkpoints(self.task)][:-1]
        plans = [PausePlan.parse(text, self.task) for text in self.eval_pauses()]
        on_b = [plan.checkpoint for plan in plans if plan.robot == "B" and plan.checkpoint in names]
        first = names.index(on_b[0]) if on_b else 0
        return names[first:] + names[:first]
