"""Typed configuration for every stage, and the named presets.

One dataclass per concern (the leaf configs live in `limode.sections`, re-exported here);
`RunConfig` composes them with the learners' own sections. Presets are functions returning a
`RunConfig`, so a preset is ordinary, inspectable Python. The CLI maps its flags onto these
fields and nothing else (see `limode.cli`).
"""
from __future__ import annotations

import dataclasses
import json
import typing
from dataclasses import dataclass, field
from typing import Any, Callable

from limode.registry import Registry
from limode.sections import DataConfig, DyMoESConfig, EvalConfig, PolicyConfig, TrainConfig
from limode.typed import at_least, check_choice, from_dict, Typed
from limode.utils import DEVICES


@dataclass
class RunConfig(Typed):
    """A whole experiment: pre-training, then the lifelong sequence for each method and seed.

    Fields:
        name: the run's name (`limode run`'s default directory is runs/<name>).
        benchmark: "metaworld" or "libero" (limode.benchmarks).
        base_tasks: the pre-training (stage 1) tasks.
        lifelong_tasks: the lifelong (stage 2) task sequence, in order.
        methods: the lifelong learners to run, each from its backbone (comma-separated on the
            command line).
        seeds: the seeds; each pre-trains its backbones and runs every method (comma-separated
            on the command line).
        policy: the policy (PolicyConfig); its `moe` is set from `dymoes` for the DyMoES backbone.
        dymoes: the DyMoES layers of LiMoDE's backbone (limode.moe.dymoes.DyMoESConfig).
        learners: one section per learner with settings of its own, named after it (its
            `Config`, in its file): `limode.rank`, `er.memories_per_task`.
        data: the demonstrations (DataConfig).
        pretrain / lifelong: optimisation of stage 1 and of each lifelong task (TrainConfig).
        eval: the rollout evaluation (EvalConfig).
        baseline_backbone: the backbone the baselines start from: "dense" (the paper's TAIL-style
            comparison), "dymoes" (every method on LiMoDE's pre-trained weights; one pre-training
            instead of two) or "scratch" (a dense policy that is not pre-trained, as LIBERO's
            published baseline rows, which the paper's SeqFT and ER rows are; only its input
            normalisation comes from the base tasks).
        threads: torch threads in the main process (a job process, with jobs > 1, uses 1).
        jobs: parallel processes for the independent (seed, backbone) pre-trainings and (seed,
            method) lifelong runs, 1 torch thread each, each evaluating in its own process;
            results do not depend on the number of jobs > 1.
        device: where both stages train (the one home of the setting): "cpu" (default; every
            reported result), "cuda" (the policy, each training batch and the learners' memories
            on the GPU, fp32; rollouts stay on CPU workers; checkpoints and resume states are
            saved as CPU tensors) or "auto" (cuda when torch sees a GPU). cuda without a GPU is
            an error when a run starts.
    """

    name: str = "custom"
    benchmark: str = "metaworld"
    base_tasks: tuple[str, ...] = ()
    lifelong_tasks: tuple[str, ...] = ()
    methods: tuple[str, ...] = ("limode", "seqft", "er", "tail")
    seeds: tuple[int, ...] = (0,)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    dymoes: DyMoESConfig = field(default_factory=DyMoESConfig)
    learners: dict = field(default_factory=dict)
    data: DataConfig = field(default_factory=DataConfig)
    pretrain: TrainConfig = field(default_factory=lambda: TrainConfig(epochs=20, lr=1e-3, eval_every=0))
    lifelong: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    baseline_backbone: str = "dense"
    threads: int = 2
    jobs: int = 1
    device: str = "cpu"

    def __post_init__(self):
        self.learners = learner_sections(self.learners)
        super().__post_init__()

    def validate(self):
        for name, low in (("jobs", 1), ("threads", 1)):
            at_least(self, name, low)
        if not self.seeds:
            raise ValueError("RunConfig.seeds must name at least one seed")
        if any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in self.seeds):
            raise ValueError(f"RunConfig.seeds must be non-negative integers, got {list(self.seeds)}")
        if not self.methods:
            raise ValueError("RunConfig.methods must name at least one method")
        for name in ("seeds", "methods"):
            values = list(getattr(self, name))
            if len(set(values)) != len(values):
                dup = sorted({str(v) for v in values if values.count(v) > 1})
                raise ValueError(f"RunConfig.{name} names {', '.join(dup)} more than once")
        check_choice("RunConfig.baseline_backbone", self.baseline_backbone, ("dense", "dymoes", "scratch"))
        check_choice("RunConfig.device", self.device, DEVICES)  # whether a GPU is there: when a run starts

    def backbone_policy(self, backbone: str) -> PolicyConfig:
        """The policy config of a backbone: "dymoes" puts this run's DyMoES section into it (the
        one home of those settings; a checkpoint then carries them), "dense" and "scratch" have no MoE."""
        check_choice("backbone", backbone, ("dense", "dymoes", "scratch"))
        # frozen_vision is a stage-2 setting (the lifelong stage applies the run's own)
        return dataclasses.replace(self.policy, moe=self.dymoes if backbone == "dymoes" else None, frozen_vision=False)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "RunConfig":
        return from_dict(cls, _migrate(d))


def learner_sections(given: dict) -> dict:
    """{learner name: its Config} for every registered learner that has one: given sections
    (a Config, or a dict of its fields) checked, the others at their defaults."""
    from limode.learners import LEARNERS, available

    if not isinstance(given, dict):
        raise ValueError(f"RunConfig.learners: expected a mapping of learner name to settings, got {given!r}")
    own = {n: LEARNERS[n].Config for n in available() if LEARNERS[n].Config is not None}
    unknown = set(given) - set(own)
    if unknown:
        raise ValueError(f"RunConfig.learners: no learner {sorted(unknown)} with settings; "
                         f"learners with settings: {', '.join(own)}")
    out = {}
    for name, cls in own.items():
        v = given.get(name)
        if v is None:
            out[name] = cls()
        elif isinstance(v, cls):
            v.__post_init__()
            out[name] = v
        elif isinstance(v, dict):
            out[name] = from_dict(cls, v)
        else:
            raise ValueError(f"RunConfig.learners.{name}: expected a {cls.__name__} mapping, got {v!r}")
    return out


def field_path(cls, name: str) -> str:
    """The `--set` path of field `name` of the config class `cls`: `field_path(LiMoDEConfig, "rank")`
    is "limode.rank", `field_path(DyMoESConfig, "routing")` "dymoes.routing", `field_path(RunConfig,
    "seeds")` "seeds". A typed reference for tools that name fields (a rename fails where the
    path is made, not silently in a run): an error when `cls` has no such field, or is not one
    section of a RunConfig (a learner's `Config`, or a RunConfig field's class; TrainConfig is
    two, `pretrain` and `lifelong`: give those as "pretrain.<field>" yourself)."""
    if not dataclasses.is_dataclass(cls) or name not in {f.name for f in dataclasses.fields(cls)}:
        raise AttributeError(f"{getattr(cls, '__name__', cls)} has no config field {name!r}")
    if cls is RunConfig:
        return name
    from limode.learners import LEARNERS, available

    hints = typing.get_type_hints(RunConfig)
    sections = [n for n in available() if LEARNERS[n].Config is cls] + \
        [f.name for f in dataclasses.fields(RunConfig) if hints[f.name] is cls]
    if len(sections) != 1:
        raise ValueError(f"{cls.__name__} is {'no' if not sections else 'more than one'} section of a RunConfig"
                         + (f" ({', '.join(sections)})" if sections else ""))
    return f"{sections[0]}.{name}"


def _migrate(d: dict) -> dict:
    """A config written before learners owned their settings (`experts`, `er_memories_per_task`),
    or before LiMoDE's after-task replay, ER's memory choice or LiMoDE+'s instruction routing,
    replay anchor and expert learning-rate ratio were defaults: those get the values of the run it describes (no after-task replay,
    ER's random memory, LiMoDE+ without either and with its new expert at the stage's rate). Its `limode.replay_tokens`
    then caps the new memory (one input per window from the tokens that reach the loss) instead
    of sampling 256 of all tokens of a few windows: such a run is reproduced at its own commit."""
    if not isinstance(d, dict):
        return d
    d = dict(d)
    learners = dict(d.get("learners") or {})
    e = d.pop("experts", None)
    if e is not None:
        learners.setdefault("limode", dict(e))
        learners.setdefault("tail", {k: e[k] for k in ("rank", "scopes", "targets") if k in e})
    if "er_memories_per_task" in d:
        learners.setdefault("er", {"memories_per_task": d.pop("er_memories_per_task")})
    if isinstance(learners.get("limode"), dict) and "post_replay_epochs" not in learners["limode"]:
        learners["limode"] = {**learners["limode"], "post_replay_epochs": 0}
    if isinstance(learners.get("er"), dict) and "memory" not in learners["er"]:
        learners["er"] = {**learners["er"], "memory": "random"}
    if isinstance(learners.get("limode_plus"), dict):  # written before these LiMoDE+ defaults changed
        learners["limode_plus"] = {"router_context": "none", "replay_anchor": 0.0, "expert_lr_ratio": 1.0,
                                   **learners["limode_plus"]}
    if learners or "learners" in d:
        d["learners"] = learners
    return d


def apply_set(cfg: "RunConfig", assignment: str) -> None:
    """Apply `section.field=value`, converted to the field's type (`true`/`false` for flags,
    `a,b` or a JSON list for tuples, `none` for optional fields); a value of the wrong type or
    range is an error naming the assignment, and leaves `cfg` unchanged."""
    if "=" not in assignment:
        raise ValueError(f"--set expects section.field=value, got {assignment!r}")
    path, raw = assignment.split("=", 1)
    obj, parts = cfg, path.split(".")
    for i, p in enumerate(parts[:-1]):
        if i == 0 and p in cfg.learners:  # a learner's own section: `limode.top_k`, `er.memories_per_task`
            obj = cfg.learners[p]
            continue
        if not dataclasses.is_dataclass(obj) or not hasattr(obj, p) or p == "learners":
            raise ValueError(f"--set {assignment}: {p!r} is not a config section (learner sections: "
                             f"{', '.join(cfg.learners)})")
        obj = getattr(obj, p)
    field = parts[-1]
    if not dataclasses.is_dataclass(obj) or field not in {f.name for f in dataclasses.fields(obj)}:
        raise ValueError(f"--set {path}: unknown field {field!r} in {type(obj).__name__}")
    hint = typing.get_type_hints(type(obj))[field]
    if hint is str or hint == (str | None):
        # text as given (a name like "1e-3" stays text); a JSON-quoted string loses its quotes
        value = json.loads(raw) if len(raw) >= 2 and raw[0] == raw[-1] == '"' else raw
    else:
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
    before = getattr(obj, field)
    setattr(obj, field, value)
    try:
        obj.__post_init__()
    except ValueError as e:
        setattr(obj, field, before)
        raise ValueError(f"--set {assignment}: {e}") from None


STAGE1_SECTIONS = ("dymoes", "pretrain", "base_tasks", "baseline_backbone")


def reject_stage1_settings(assignments) -> None:
    """`limode lifelong` takes its backbone from a checkpoint: a pre-training setting given there
    would be silently ignored, so it is an error."""
    for a in assignments:
        if a.split("=", 1)[0].split(".")[0] in STAGE1_SECTIONS:
            raise ValueError(f"--set {a}: pre-training settings do not apply to `limode lifelong`; the backbone "
                             f"comes from --checkpoint (its config.json); set them on `limode pretrain` / `run`")


# --------------------------------------------------------------------------- presets

# GMM std floor for scripted demonstrations (LIBERO and Meta-World presets). The scripted demos
# are nearly noise-free, and with TAIL's 1e-4 the NLL is won by shrinking the stds of the easy
# dimensions while the means of the hard ones stay off (README, Measured).
SCRIPTED_MIN_STD = 0.05

# name -> a function returning the preset's RunConfig; each preset's benchmark in its info, known
# without building the preset (a LIBERO one reads LIBERO's task files)
PRESETS = Registry("preset")


def preset(fn: Callable[[], RunConfig] | None = None, *, benchmark: str = "metaworld"):
    """`@preset` (a Meta-World preset) or `@preset(benchmark="libero")`: registered under its
    function's name with dashes."""
    def register(fn: Callable[[], RunConfig]) -> Callable[[], RunConfig]:
        return PRESETS.register(fn.__name__.replace("_", "-"), benchmark=benchmark)(fn)
    return register(fn) if fn is not None else register


def get_preset(name: str) -> RunConfig:
    return PRESETS[name]()


def preset_benchmark(name: str) -> str:
    """The benchmark of preset `name`, without building it."""
    PRESETS[name]  # an unknown name: the registry's error
    return PRESETS.info[name]["benchmark"]


@preset
def smoke() -> RunConfig:
    """Tiny end-to-end check (tests, CI): 2 base tasks, 2 lifelong tasks, all methods. The
    lifelong tasks are two of Meta-World's shortest (scripted demos of ~40 steps) and the budget
    (8 epochs of 5 batches) one at which methods learn them from 0 success (the smaller ones
    tried did not), so tests on this preset compare success rates that are not all zero."""
    return RunConfig(
        name="smoke",
        base_tasks=("reach-v3", "drawer-close-v3"),
        lifelong_tasks=("handle-press-v3", "coffee-button-v3"),
        methods=("limode", "seqft", "er", "tail", "multitask"),
        policy=PolicyConfig(embed_dim=32, n_layers=2, n_heads=2, history=4, language="onehot"),
        learners={"limode": {"rank": 4, "replay_tokens": 32, "replay_epochs": 2}, "tail": {"rank": 4},
                  "er": {"memories_per_task": 64}},
        data=DataConfig(demos_per_task=10),
        pretrain=TrainConfig(epochs=2, lr=1e-3, eval_every=0, max_steps_per_epoch=10),
        lifelong=TrainConfig(epochs=8, lr=1e-3, eval_every=4, max_steps_per_epoch=5),
        eval=EvalConfig(episodes=2, max_steps=40, workers=1),
        # one thread, rollouts in this process: a policy this small is per-op-overhead bound, and
        # a second thread or rollout process only adds work (results do not depend on either)
        threads=1,
    )


@preset
def quick() -> RunConfig:
    """Default of `limode run`: 10 base tasks, the first 3 CW10 tasks, 4 methods, minutes on 2 CPU
    cores (each of the 3 learnable by some method; the first k tasks of a run are computed as a
    k-task run's, so its rows are the first 3 of the 5-task run it replaced). Reduced against the
    paper's protocol to fit: 300 optimisation steps per task (6 epochs of at most 50 batches),
    evaluation every 3 epochs with a step cap of 1.5x the mean demo length, one seed, 10 episodes.
    The paper's comparison: baselines on the dense backbone, LiMoDE on DyMoES (the two
    pre-trainings run side by side as 2 jobs)."""
    from limode.benchmarks.metaworld import BASE_TASKS, CW10

    return RunConfig(
        name="quick",
        base_tasks=BASE_TASKS[::4],
        lifelong_tasks=CW10[:3],
        methods=("limode", "seqft", "er", "tail"),
        # dropout off: its masks are a large share of a small policy's step on a CPU
        policy=PolicyConfig(embed_dim=64, n_layers=4, n_heads=4, history=10, dropout=0.0,
                            gmm_min_std=SCRIPTED_MIN_STD),
        data=DataConfig(demos_per_task=30),
        pretrain=TrainConfig(epochs=6, lr=1e-3, eval_every=0, max_steps_per_epoch=250),
        lifelong=TrainConfig(epochs=6, lr=1e-3, eval_every=3, max_steps_per_epoch=50),
        eval=EvalConfig(episodes=10, max_steps=500, max_steps_factor=1.5, workers=2),
        learners={"limode": {"replay_epochs": 10}, "er": {"memories_per_task": 1000}},
        baseline_backbone="dense",
        threads=1,
        jobs=2,
    )


@preset
def evidence() -> RunConfig:
    """A Meta-World run that can order the methods (3 seeds, 20 episodes, ~1 h on 2 CPU cores):
    pre-training on the 40 MT50 tasks outside CW10, then the first 5 CW10 tasks in order; the
    paper's comparison: the baselines (SeqFT, ER, TAIL) and the multitask upper bound on the
    dense TAIL-style backbone, LiMoDE on its DyMoES backbone. Every seed re-runs pre-training.
    All methods share data (30 demos per task, DART noise 0.1), optimiser (AdamW 1e-3), budget
    (16 epochs of 75 batches = 1,200 steps per task, evaluated every 4 epochs; at 600 steps
    stick-pull stayed below 0.8 for every method) and evaluation (20 held-out layouts, cap 1.5x
    the mean demo length). Runs as 2 parallel jobs."""
    from limode.benchmarks.metaworld import BASE_TASKS, CW10

    return RunConfig(
        name="evidence",
        base_tasks=BASE_TASKS,
        lifelong_tasks=CW10[:5],
        methods=("limode", "seqft", "er", "tail", "multitask"),
        seeds=(0, 1, 2),
        policy=PolicyConfig(embed_dim=64, n_layers=4, n_heads=4, history=10, dropout=0.0,
                            gmm_min_std=SCRIPTED_MIN_STD),
        data=DataConfig(demos_per_task=30),
        pretrain=TrainConfig(epochs=10, lr=1e-3, eval_every=0, max_steps_per_epoch=500),
        lifelong=TrainConfig(epochs=16, lr=1e-3, eval_every=4, max_steps_per_epoch=75),
        eval=EvalConfig(episodes=20, max_steps=500, max_steps_factor=1.5, workers=1),
        # L_RS in every epoch: the paper's 100 % (Tab. 5)
        learners={"limode": {"replay_epochs": 16}, "er": {"memories_per_task": 1000}},
        baseline_backbone="dense",
        threads=1,
        jobs=2,
    )


@preset
def evidence_paper_opt() -> RunConfig:
    """`evidence` with the paper's stage-2 optimiser and epoch budget for every method: AdamW 1e-4,
    batch 32, 10 full passes over the task's windows, evaluated every 2 epochs (0, 2, ..., 10),
    L_RS in every epoch. Pre-training is `evidence`'s (the paper gives no stage-1 schedule), so
    `--pretrained` reuses an `evidence` run's backbones and the two runs differ in stage 2 only."""
    cfg = evidence()
    cfg.name = "evidence-paper-opt"
    cfg.lifelong = TrainConfig(epochs=10, lr=1e-4, eval_every=2, batch_size=32)
    cfg.learners["limode"].replay_epochs = 10
    return cfg


@preset
def evidence_image() -> RunConfig:
    """`evidence-paper-opt` in the paper's observation regime: the static corner camera's image
    (as the paper uses LIBERO's static camera) plus proprio, no object-state vector, so DyMoES's
    threshold reads the visual tokens' dynamics. 32 x 32 px, the side whose stage-1 step fits this
    machine (docs/speed.md); stage 2 keeps the image tower frozen for every method and trains on
    its cached per-frame features (`policy.frozen_vision`, a departure listed in docs/method.md).
    The methods: LiMoDE, LiMoDE+, ER, TAIL, SeqFT, on the same data and optimiser."""
    cfg = evidence_paper_opt()
    cfg.name = "evidence-image"
    cfg.methods = ("limode", "limode_plus", "er", "tail", "seqft")
    cfg.policy = dataclasses.replace(cfg.policy, obs_mode="image", image_size=32, frozen_vision=True)
    return cfg


@preset
def evidence_reverse() -> RunConfig:
    """`evidence` with its five lifelong tasks in reverse order (LIBERO's task-order question):
    the same base tasks, so `--pretrained` reuses an `evidence` run's pre-trained checkpoints."""
    cfg = evidence()
    cfg.name = "evidence-reverse"
    cfg.lifelong_tasks = tuple(reversed(cfg.lifelong_tasks))
    return cfg


@preset
def cw10_evidence() -> RunConfig:
    """`evidence` on all ten CW10 tasks (the sequence the paper's Meta-World claims are about):
    the same base tasks, so `--pretrained` reuses an `evidence` run's pre-trained checkpoints."""
    from limode.benchmarks.metaworld import CW10

    cfg = evidence()
    cfg.name = "cw10-evidence"
    cfg.lifelong_tasks = CW10
    return cfg


@preset
def evidence_validation() -> RunConfig:
    """The validation sequence of the tuning protocol (docs/method.md): `evidence` with every 8th
    base task (assembly, coffee-button, door-unlock, lever-pull, peg-insert-side) held out of
    pre-training and learned as the lifelong sequence instead of CW10's. A learning-rate or budget
    choice is made here, the same grid for every method, never on the tasks it is reported on
    (CW10, `evidence` and `cw10-evidence`)."""
    from limode.benchmarks.metaworld import BASE_TASKS

    cfg = evidence()
    cfg.name = "evidence-validation"
    held_out = BASE_TASKS[::8]
    cfg.base_tasks = tuple(t for t in BASE_TASKS if t not in held_out)
    cfg.lifelong_tasks = held_out
    return cfg


@preset
def cw10() -> RunConfig:
    """The full protocol: 40 base tasks, the 10 CW10 tasks, 3 seeds, all methods."""
    from limode.benchmarks.metaworld import BASE_TASKS, CW10

    return RunConfig(
        name="cw10",
        base_tasks=BASE_TASKS,
        lifelong_tasks=CW10,
        methods=("limode", "seqft", "er", "tail", "multitask"),
        seeds=(0, 1, 2),
        policy=PolicyConfig(embed_dim=128, n_layers=4, n_heads=4, history=10, gmm_min_std=SCRIPTED_MIN_STD),
        data=DataConfig(demos_per_task=50),
        pretrain=TrainConfig(epochs=30, lr=1e-3, eval_every=0),
        lifelong=TrainConfig(epochs=10, lr=1e-3, eval_every=2),
        eval=EvalConfig(episodes=20, max_steps=500, max_steps_factor=2.0, workers=2),
    )




def _libero(name: str, suite: str) -> RunConfig:
    """The paper's LIBERO protocol: pre-train on the LIBERO-90 tasks that have demonstrations,
    then learn `suite` as a lifelong sequence (10 epochs per task, evaluation every 2, batch 32,
    AdamW 1e-4), 20 evaluation episodes per task from the suite's fixed init states, 3 seeds.
    State observations (the CPU default); `--obs-mode image` for agentview + eye-in-hand 128x128."""
    from limode.benchmarks.libero import LiberoBenchmark

    bench = LiberoBenchmark()
    return RunConfig(
        name=name,
        benchmark="libero",
        base_tasks=bench.split("libero_90"),
        lifelong_tasks=bench.split(suite),
        methods=("limode", "seqft", "er", "tail"),
        seeds=(0, 1, 2),
        policy=PolicyConfig(embed_dim=128, n_layers=4, n_heads=4, history=10, dropout=0.0, image_size=128,
                            gmm_min_std=SCRIPTED_MIN_STD),
        data=DataConfig(demos_per_task=50),
        pretrain=TrainConfig(epochs=30, lr=1e-4, eval_every=0),
        lifelong=TrainConfig(epochs=10, lr=1e-4, eval_every=2, batch_size=32),
        eval=EvalConfig(episodes=20, workers=2),
    )


@preset(benchmark="libero")
def libero_object() -> RunConfig:
    return _libero("libero-object", "libero_object")


@preset(benchmark="libero")
def libero_spatial() -> RunConfig:
    return _libero("libero-spatial", "libero_spatial")


@preset(benchmark="libero")
def libero_goal() -> RunConfig:
    return _libero("libero-goal", "libero_goal")


@preset(benchmark="libero")
def libero_long() -> RunConfig:
    return _libero("libero-long", "libero_10")


@preset(benchmark="libero")
def libero_object_image() -> RunConfig:
    """LIBERO-Object in the paper's regime: images (128 x 128, agentview and eye-in-hand, the two
    cameras LIBERO's, TAIL's and DMPEL's image policies read; the paper names the static one),
    proprio, AdamW 1e-4, batch 32, 10 epochs per task, evaluated every 2, 20 episodes, 3 seeds.
    Sized for a GPU machine (`--device cuda`; scripts/gpu_evidence.sh runs a slice of it): on 2 CPU
    cores its image pre-training alone takes days."""
    cfg = _libero("libero-object-image", "libero_object")
    cfg.policy = dataclasses.replace(cfg.policy, obs_mode="image")
    cfg.learners["limode"].replay_epochs = 10
    return cfg


@preset(benchmark="libero")
def libero_quick() -> RunConfig:
    """A short LIBERO-Object run on 2 CPU cores: 6 LIBERO-90 pick-and-place tasks for
    pre-training, the first 3 LIBERO-Object tasks, 20 demos per task, 5 evaluation episodes, a
    reduced step budget (3,000 pre-training steps, ~1,650 per lifelong task; 75 min on 2 cores);
    every method on the DyMoES backbone, one seed."""
    cfg = _libero("libero-quick", "libero_object")
    cfg.base_tasks = LIBERO_QUICK_BASE
    cfg.lifelong_tasks = cfg.lifelong_tasks[:3]
    cfg.seeds = (0,)
    cfg.policy = PolicyConfig(embed_dim=64, n_layers=4, n_heads=4, history=10, dropout=0.0, image_size=128,
                              gmm_min_std=SCRIPTED_MIN_STD)
    cfg.data = DataConfig(demos_per_task=20)
    cfg.pretrain = TrainConfig(epochs=6, lr=1e-3, eval_every=0, max_steps_per_epoch=500)
    # 20 demos are ~100 batches an epoch: 16 epochs ~ 1,650 steps, evaluated twice per task
    cfg.lifelong = TrainConfig(epochs=16, lr=1e-3, eval_every=8)
    cfg.eval = EvalConfig(episodes=5, workers=2)  # LIBERO-Object's own cap, 280 steps
    cfg.learners["limode"].replay_epochs = 10
    cfg.learners["er"].memories_per_task = 500
    cfg.baseline_backbone = "dymoes"
    return cfg


# LIBERO-90 tasks of libero_quick's pre-training: single pick-and-place goals the scripted expert solves
LIBERO_QUICK_BASE = (
    "LIVING_ROOM_SCENE1_pick_up_the_alphabet_soup_and_put_it_in_the_basket",
    "LIVING_ROOM_SCENE1_pick_up_the_cream_cheese_box_and_put_it_in_the_basket",
    "LIVING_ROOM_SCENE2_pick_up_the_butter_and_put_it_in_the_basket",
    "LIVING_ROOM_SCENE2_pick_up_the_milk_and_put_it_in_the_basket",
    "LIVING_ROOM_SCENE2_pick_up_the_orange_juice_and_put_it_in_the_basket",
    "LIVING_ROOM_SCENE1_pick_up_the_ketchup_and_put_it_in_the_basket",
)
