"""The learner protocol (LIBERO's lifelong loop): start_task / observe / end_task.

A learner owns a policy and its optimiser. LIBERO's loop (`limode.engine.lifelong`) calls:
    data = learner.training_data(k, demos, lang, ...)   which demonstrations task k trains on
    learner.start_task(k, data)                           grow/freeze parameters, new optimiser
    learner.start_epoch(e)                                before each training epoch e = 1, 2, ...
    learner.observe(batch)                                one optimisation step
    learner.end_task(k, data)                             memories, replay
    learner.policy_for_task(j)                            the policy to evaluate on task j
    learner.state_dict() / load_state_dict(state)         between tasks: a saved job's state (resume)
A checkpoint written by a learner is rebuilt and run by the learner's class, without an instance
(`limode eval`, `limode serve`): `rebuild(policy, spec)` re-attaches its adapters or structures,
`select_task(policy, j)` gives the network task j runs, `needs_task_id()` / `per_instruction`
say what a caller must supply (`for_checkpoint` finds the class from a checkpoint's spec).
The base class is sequential full fine-tuning; other learners override only what differs.
Diagnostics are optional protocols a learner implements when it has them (`ReplayMemory`: ER,
LiMoDE; `RoutingDiagnostics`: LiMoDE); the loop records them for the learners that do.

A learner with settings of its own declares them as a typed dataclass `Config` in its file; the
run config holds one section per such learner, named after it (`--set er.memories_per_task=500`,
`--set limode.top_k=1`), and the learner receives only that section and the lifelong TrainConfig.
"""
from __future__ import annotations

import copy
from typing import Callable, Protocol, runtime_checkable

import numpy as np
import torch

from limode.sections import TrainConfig
from limode.data.dataset import WindowDataset
from limode.utils import optimizer_step, to_device


class Learner:
    name = "base"
    backbone = "dense"  # which pre-trained backbone the learner starts from: "dense" or "dymoes"
    Config: type | None = None  # the learner's own settings (a typed dataclass), if it has any
    # what the policy is told at evaluation besides the observation and instruction: "nothing",
    # "instruction lookup" (a per-task module picked by matching the instruction), "task id"
    # (the oracle task id picks per-task weights) or "all data" (joint training: an upper bound)
    told = "nothing"
    # a job's run time relative to SeqFT's: parallel runs start the longest jobs first, so no core
    # idles at the end waiting for one (a scheduling hint; results do not depend on it)
    cost = 1.0
    # the checkpoint adapter kinds this learner writes (its `adapter_spec()["kind"]`)
    adapter_kinds: tuple[str, ...] = ()
    # whether a batch must hold one instruction (a per-batch choice by instruction, L2M's keys)
    per_instruction = False

    def __init__(self, policy, train: TrainConfig | None = None, config=None):
        self.policy = policy
        self.train_cfg = train if train is not None else TrainConfig()
        self.config = config if config is not None or self.Config is None else self.Config()
        if not isinstance(self.train_cfg, TrainConfig) or (self.Config and not isinstance(self.config, self.Config)):
            raise TypeError(f"{type(self).__name__}(policy, train: TrainConfig, config: {getattr(self.Config, '__name__', None)}); "
                            f"from a RunConfig use limode.learners.make_learner(name, policy, cfg)")
        self.opt: torch.optim.Optimizer | None = None
        self.task = -1
        # check(j, episodes) -> task j's success on `episodes` layouts neither demonstrated nor
        # evaluated, set by the lifelong job: for a learner that chooses among its own states by
        # behaviour (LiMoDE+'s replay_keep="rollout"); None where nothing can roll out
        self.check: Callable[[int, int], float] | None = None

    # ---------------------------------------------------------------- hooks
    def training_data(self, k: int, demos: list, lang: np.ndarray, history: int, keys: list[str]) -> WindowDataset:
        return WindowDataset([demos[k]], lang[k:k + 1], history, keys)

    def start_task(self, k: int, data: WindowDataset | None = None) -> None:
        self.task = k
        self.opt = self.make_optimizer()

    def start_epoch(self, epoch: int) -> None:
        pass

    def make_optimizer(self):
        params = [p for p in self.policy.parameters() if p.requires_grad]
        return torch.optim.AdamW(params, lr=self.train_cfg.lr, weight_decay=self.train_cfg.weight_decay, fused=True)

    @property
    def device(self) -> torch.device:
        """The policy's device (RunConfig.device): where the learner keeps its own tensors too."""
        return next(self.policy.parameters()).device

    def loss(self, batch) -> tuple[torch.Tensor, dict]:
        return self.policy(batch)

    def observe(self, batch) -> dict:
        """One optimisation step on `batch` (a WindowDataset batch, moved to the policy's device here)."""
        self.policy.train()
        batch = to_device(batch, self.device)
        loss, info = self.loss(batch)
        info["loss"] = optimizer_step(self.opt, loss, self.train_cfg.grad_clip)
        return info

    def end_task(self, k: int, data: WindowDataset) -> None:
        pass

    def policy_for_task(self, j: int):
        return self.policy

    # ---------------------------------------------------------------- bookkeeping
    def snapshot(self):
        return copy.deepcopy(self.policy.state_dict())

    def restore(self, snap) -> None:
        self.policy.load_state_dict(snap)

    def same_as(self, snap) -> bool:
        """Whether the learner's weights are still those of `snap` (tensor by tensor)."""
        state = self.policy.state_dict()
        return state.keys() == snap.keys() and all(torch.equal(state[n], snap[n]) for n in state)

    def trainable_params(self) -> int:
        """Parameters trained during the lifelong stage (all tasks together; a frozen image tower not)."""
        frozen = sum(p.numel() for m in self.policy.frozen_towers() for p in m.parameters())
        return sum(p.numel() for p in self.policy.parameters()) - frozen

    def total_params(self) -> int:
        return sum(p.numel() for p in self.policy.parameters())

    def adapter_spec(self) -> dict | None:
        """How to rebuild the adapted policy from a checkpoint (None: plain policy)."""
        from limode.policy.adapters import adapter_spec

        return adapter_spec(self.policy)

    # ---------------------------------------------------------------- state (resume)
    def state_dict(self) -> dict:
        """Everything the next task depends on, taken between tasks (after end_task: start_task
        makes the optimiser anew, so it is not part of it), as nested values: tensors, numbers,
        strings, lists, tuples, dicts (`limode.utils.pack` stores them as safetensors + JSON, no
        pickled object). "adapters" is the checkpoint's adapter spec (the structure to rebuild
        before the weights load), "policy" the policy's state dict (PackNet's masks, L2M's keys
        and every expert included); a learner holding more (memories, Fisher, RNGs) extends it."""
        root = self.policy.training
        return {"task": self.task, "adapters": self.adapter_spec(), "training": root,
                "other_mode": [n for n, m in self.policy.named_modules() if m.training != root],
                "policy": dict(self.policy.state_dict())}

    def load_state_dict(self, state: dict) -> None:
        """`state_dict()`'s state into a learner made as the job made it (the same pre-trained
        policy and config): the structure first (`grow` to the saved adapter spec, the path a
        checkpoint is rebuilt by), then the weights, then the learner's own state."""
        import json

        self.task = state["task"]
        self.grow(state["adapters"])
        have, want = (json.loads(json.dumps(s)) for s in (self.adapter_spec(), state["adapters"]))
        if have != want:
            raise ValueError(f"{self.name}: the saved state's adapters {want} do not match this learner's {have} "
                             f"(made with other settings?)")
        self.policy.load_state_dict(state["policy"])
        self.policy.train(state["training"])
        modules = dict(self.policy.named_modules())
        for n in state["other_mode"]:
            modules[n].training = not state["training"]

    def grow(self, spec: dict | None) -> None:
        """Give the policy the structure `spec` (an `adapter_spec()`) describes, weights still to
        load: nothing for a learner whose structure does not change with the tasks."""

    # ---------------------------------------------------------------- checkpoints (no instance)
    @classmethod
    def needs_task_id(cls) -> bool:
        """Whether the network of task j is picked by the oracle task id."""
        return cls.told == "task id"

    @classmethod
    def rebuild(cls, policy, spec: dict) -> None:
        """Re-attach what `adapter_spec` described to a fresh policy (weights load next)."""
        from limode.policy.adapters import rebuild_adapters

        rebuild_adapters(policy, spec)

    @classmethod
    def select_task(cls, policy, j: int):
        """The network task j runs, of a policy this learner's checkpoint rebuilt."""
        return policy


class AdapterLearner(Learner):
    """A learner that freezes the whole pre-trained policy and trains stage-2 adapters of
    `adapter_kind` (a key of limode.moe.ADAPTERS) at its config's placement: `scopes`, `targets`,
    `rank`, plus `adapter_options(policy)` (TAIL, L2M, LiMoDE)."""

    adapter_kind = "tasklora"

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)
        from limode.policy.adapters import attach_adapters

        for p in policy.parameters():
            p.requires_grad_(False)  # every pre-trained weight stays as stage 1 left it
        e = self.config
        self.banks = attach_adapters(policy, self.adapter_kind, e.scopes, e.targets, rank=e.rank,
                                     **self.adapter_options(policy))

    def adapter_options(self, policy) -> dict:
        """Options of the adapter layers beyond their rank."""
        return {}

    def grow(self, spec):
        """Each bank's experts up to the spec's number (as `rebuild_adapters` does for a checkpoint)."""
        if spec is not None:
            for b in self.banks:
                for _ in range(spec["n_experts"] - b.n_experts):
                    b.add_expert()

    def state_dict(self):
        return {**super().state_dict(), "active": [getattr(b, "active", None) for b in self.banks]}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        for b, a in zip(self.banks, state["active"]):
            if a is not None:
                b.active = a  # TaskLoRA's selected task

    def trainable_params(self):
        """Every task's adapter (one expert per task and adapted layer)."""
        return sum(b.A_new.numel() + b.B_new.numel() for b in self.banks) * self.banks[0].n_experts


@runtime_checkable
class ReplayMemory(Protocol):
    """A learner that stores data of past tasks (ER's windows, LiMoDE's router inputs)."""

    def replay_bytes_per_task(self) -> list[int]:
        """The bytes stored for each task learned so far."""


@runtime_checkable
class RoutingDiagnostics(Protocol):
    """A learner with a router over per-task experts (LiMoDE): how its routing of old tasks moves."""

    def router_drift(self) -> dict | None:
        """How far the routing of earlier tasks has moved (None: nothing stored yet)."""

    def probe(self, k: int, evaluate, data_of) -> dict | None:
        """Diagnostics after task k's row (None: none); evaluate(j) rolls out task j on the current
        policy, data_of(j) gives task j's training windows."""


def replay_bytes(learner) -> list[int]:
    """The learner's replay memory per task ([] for a learner that stores nothing)."""
    return learner.replay_bytes_per_task() if isinstance(learner, ReplayMemory) else []
