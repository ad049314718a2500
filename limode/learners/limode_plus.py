"""LiMoDE+ (beyond the paper): LiMoDE with routing that old tasks can rely on, no task id.

`limode` stays the paper's method; this learner composes mechanisms aimed at the forgetting that
LiMoDE shows through its router (the README's evidence tables: its own experts stay frozen, yet
old tasks fall because the shared router that picks them keeps training). Each mechanism is a
switch, so rows can be compared one at a time (`limode ablate` rows or `--set limode_plus.X=`):

* `old_queries="frozen"`: a task's router query is frozen once the task ends (CLARE's
  principle: nothing of task j is trained after task j). Only the new task's query trains, in
  the task's epochs and in the after-task replay; coefficient replay then moves it off the old
  tasks' inputs instead of moving the old queries. The frozen columns are put back after every
  optimiser step (AdamW's moments and decay would otherwise move them), as PackNet does.
* `replay_loss="ce"`: coefficient replay by the cross-entropy between the stored coefficients
  and the router's dense softmax over every expert (`LiMoEAM.replay_loss`): the gradient
  (p - C_j) does not vanish near a stored coefficient of 0.9 as the MSE's does, and it reaches
  an expert that has left the top-k, which the paper's top-k MSE cannot pull back.

* `replay_keep="worst_task"`: the after-task replay keeps, among the routers as the task left
  them and after each replay epoch, the state whose worst task (the one just learned included)
  has the most stored inputs routed to their stored experts. On the evidence preset LiMoDE+'s
  replay, keeping the lowest loss, moved a third of the new task's own inputs off its expert
  (the last task fell from its selected success in the row after it: README, LiMoDE+).

* `router_context="instruction"` (the issue's mechanism e): every router also reads the sample's
  instruction embedding (logits W^T x + V^T l, `LiMoEAM(context_dim=)`), so layers whose tokens
  look alike across tasks (the proprio encoder, the action-query token, tasks with near-identical
  instructions) can still route them apart; V's column of a task freezes with its query. The
  instruction is what every method's policy is conditioned on (FiLM), not a task id: nothing is
  looked up, the router learns how much to follow it.

* `replay_params="context"` (with the instruction in the router): the after-task replay trains
  the new task's instruction column of V alone, not its query. That column adds to the new
  expert's logit one number per instruction, v_n . l, the same for every token of a task: the
  replay can then lower the new expert on the old tasks (their stored instructions) without
  changing how the new task routes its own tokens. Aimed at what the instruction routing left:
  with the query trainable, the after-task replay was the one step that moved the task just
  learned. It keeps that task, but the later tasks learn less after it, so it is off by default
  (docs/results.md, LiMoDE+ mechanisms).

Switches aimed at how well a new task is learned and kept (issue: LiMoDE+ II); the defaults are
the combination the validation sequence chose (docs/results.md: the instruction in the router
with the anchor, then the new expert's B at 4x the rate), the others stay off until a row
chooses them:

* `expert_init="transfer"`: in every layer the new expert starts as a copy of the old expert the
  router gives the new task's inputs the most weight (their mean coefficient under the model
  learned so far), instead of the zero map: with the new query pointed at the new task, the
  top-k mixture then starts from what the nearest old task's expert does there.
* `expert_lr_ratio` (default 4): the new expert's B matrix learns at `expert_lr_ratio` times the
  stage's learning rate (LoRA+: a zero-initialised B learns too slowly at A's rate, and a new
  expert that shares its mixture with old ones moves the output by its share of each step); 1 is
  LiMoDE's; LoRA+'s 16 breaks the mixture on the validation sequence (docs/results.md).
* `new_share`: the new query starts log(s / (1 - s)) above LiMoDE's init on the new task's token
  of median projection, which multiplies the new expert's odds against the best old expert there
  by s / (1 - s) (0.5: LiMoDE's init). Aimed at what `limode analyze` reads off LiMoDE+'s
  checkpoints (docs/results.md): later tasks route a small share to their own expert, and under
  Adam an expert's steps move the output in proportion to its coefficient.
* `replay_new_weight`: in the after-task replay the task just learned weighs that many times an
  old task in L_RS, so moving its routing off its own expert costs more than one old task's share.
* `replay_anchor`: each after-task replay step also minimises this weight times the BC loss of a
  batch of the task just learned (its training windows, the stage's batch size): the routers may
  move off the old tasks' inputs only as far as the new task's behaviour allows. Aimed at what the
  fit table measured on `evidence` (docs/results.md): LiMoDE+'s replay raised the new task's
  training NLL by up to 8.6 nats after its selection, where LiMoDE's moved it by at most 0.4.
* `replay_keep="rollout"`: the after-task replay's state is kept by behaviour, not by its loss:
  the task just learned is rolled out (a few episodes on layouts neither demonstrated nor
  evaluated, `Learner.check`) as the task left it and at every few replay epochs, and no state
  whose check succeeds less often than the start's is kept. Aimed at the replay drop that NBT
  against the post-replay entry cannot see; its rollouts are timed apart (`check_s`).

Everything else (experts, memory, after-task replay, top-k mixture, query init) is LiMoDE's.
With `limode_plus.routing=top_any` the dynamics threshold, shared by every expert of a layer,
keeps training: "nothing of task j trains after task j" then holds for the queries only.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch

from limode.learners import register
from limode.learners.limode import LiMoDE, LiMoDEConfig
from limode.typed import check_choice
from limode.utils import to_device


@dataclass
class LiMoDEPlusConfig(LiMoDEConfig):
    """LiMoDE+'s settings (run config section `limode_plus`): LiMoDE's, and

    Fields:
        old_queries: "frozen" (a task's query no longer trains once the task ends) or "train"
            (LiMoDE's: every query keeps training).
        replay_loss: "ce" (cross-entropy to the stored coefficients on the dense softmax) or
            "mse" (the paper's L_RS).
        replay_keep: which state the after-task replay ends in: "loss" (LiMoDE's: the epoch with
            the lowest replay loss), "worst_task" (the routers as the task left them and after
            each epoch compete; kept is the one whose worst task, the new one included, has the
            largest share of its stored inputs routed to their stored set of experts) or "rollout"
            (the routers as the task left them and after every `replay_check_every`-th epoch
            compete; kept is the lowest replay loss among the states whose rollouts of the task
            just learned, on `replay_check_episodes` layouts neither demonstrated nor evaluated,
            succeed at least as often as the routers as the task left them; the checks stop at
            the first state that fails).
        replay_check_episodes, replay_check_every: the rollout check's episodes per checked state
            and its cadence in replay epochs (replay_keep="rollout").
        router_context: what the routers read besides their layer's input: "instruction" (the
            sample's instruction embedding too; the default) or "none" (LiMoDE's).
        replay_params: what the after-task replay trains: "router" (LiMoDE's: the new query, its
            instruction column and a top-any threshold) or "context" (the new instruction column
            of V alone; needs router_context="instruction").
        expert_init: how a new expert starts: "zero" (LiMoDE's: the zero map) or "transfer" (a
            copy of the old expert with the largest mean coefficient on the new task's inputs).
        expert_lr_ratio: the new expert's B learns at this multiple of the learning rate (LoRA+;
            4, the default, chosen on the validation sequence; 1: LiMoDE's).
        new_share: s in (0, 1): the new query's logit starts log(s / (1 - s)) above LiMoDE's
            init on the new task's token of median projection onto it, multiplying the new
            expert's odds against the best old expert there by s / (1 - s) (0.5: LiMoDE's init;
            with top-k routing a top-2 share; needs query_init "task" or "centred", the inits
            that place the query).
        replay_new_weight: the weight of the task just learned in the after-task replay's L_RS,
            relative to one old task (1: LiMoDE's, every task the same).
        replay_anchor: the weight of the new task's BC loss (a batch of its training windows)
            added to every after-task replay step (1, the default, weighs it as L_RS; 0: LiMoDE's,
            L_RS alone).
    """

    old_queries: str = "frozen"
    replay_loss: str = "ce"
    replay_keep: str = "loss"
    router_context: str = "instruction"
    replay_params: str = "router"
    expert_init: str = "zero"
    expert_lr_ratio: float = 4.0
    new_share: float = 0.5
    replay_new_weight: float = 1.0
    replay_anchor: float = 1.0
    replay_check_episodes: int = 5
    replay_check_every: int = 4

    def validate(self):
        super().validate()
        for name in ("replay_check_episodes", "replay_check_every"):
            if not (isinstance(getattr(self, name), int) and getattr(self, name) >= 1):
                raise ValueError(f"LiMoDEPlusConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.replay_keep == "rollout" and 0 < self.post_replay_epochs < self.replay_check_every:
            raise ValueError(f"LiMoDEPlusConfig.replay_keep='rollout' checks every replay_check_every="
                             f"{self.replay_check_every} replay epochs, but post_replay_epochs is {self.post_replay_epochs}: "
                             f"no epoch would be checked and the replay would never be kept")
        check_choice("LiMoDEPlusConfig.expert_init", self.expert_init, ("zero", "transfer"))
        for name in ("expert_lr_ratio", "replay_new_weight"):
            if not getattr(self, name) > 0:
                raise ValueError(f"LiMoDEPlusConfig.{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.new_share < 1:
            raise ValueError(f"LiMoDEPlusConfig.new_share must lie in (0, 1), got {self.new_share}")
        if self.new_share != 0.5 and self.query_init not in ("task", "centred"):
            raise ValueError(f"LiMoDEPlusConfig.new_share={self.new_share} raises the new query that "
                             f"query_init places; query_init={self.query_init!r} places none")
        if not self.replay_anchor >= 0:
            raise ValueError(f"LiMoDEPlusConfig.replay_anchor must be >= 0, got {self.replay_anchor}")
        check_choice("LiMoDEPlusConfig.old_queries", self.old_queries, ("frozen", "train"))
        check_choice("LiMoDEPlusConfig.replay_loss", self.replay_loss, ("ce", "mse"))
        check_choice("LiMoDEPlusConfig.replay_keep", self.replay_keep, ("loss", "worst_task", "rollout"))
        check_choice("LiMoDEPlusConfig.router_context", self.router_context, ("none", "instruction"))
        check_choice("LiMoDEPlusConfig.replay_params", self.replay_params, ("router", "context"))
        if self.replay_params == "context" and self.router_context != "instruction":
            raise ValueError("LiMoDEPlusConfig.replay_params='context' trains the routers' instruction part: "
                             "it needs router_context='instruction'")


@dataclass
class _ReplayChecks:
    """One after-task replay's rollout checks (replay_keep="rollout")."""

    losses: list[float] = field(default_factory=list)  # L_RS after each replay epoch (0: the start)
    epochs: list[dict] = field(default_factory=list)  # the checked epochs: epoch, loss, success
    start: float | None = None  # the check's success as the task left the routers: the bar
    best: float = float("inf")  # the lowest loss kept so far
    failed: bool = False  # a check fell below the bar: later states are not rolled out


@register("limode_plus")
class LiMoDEPlus(LiMoDE):
    name = "limode_plus"
    cost = 2.0
    Config = LiMoDEPlusConfig

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)
        # per bank: (router attribute, its frozen columns); by name: restoring a checkpoint replaces the parameters
        self._fixed: list[list[tuple[str, torch.Tensor]]] = []
        self._anchor = None  # replay_anchor: the task just learned's windows, while end_task replays
        self._checks: _ReplayChecks | None = None  # replay_keep="rollout": the replay's states scored so far
        self._last_check: dict | None = None  # the last replay's check (router_drift reports it)

    def adapter_options(self, policy) -> dict:
        extra = {"context_dim": policy.lang_dim} if self.config.router_context == "instruction" else {}
        return {**super().adapter_options(policy), **extra}

    @property
    def replay_kind(self) -> str:
        return self.config.replay_loss

    @property
    def keep_replay_start(self) -> bool:
        return self.config.replay_keep in ("worst_task", "rollout")

    def post_replay_parameters(self) -> list[torch.Tensor]:
        if self.config.replay_params == "context":
            return [b.context_router for b in self.banks
                    if b.context_router is not None and b.context_router.requires_grad]
        return super().post_replay_parameters()

    def replay_epoch_score(self, loss: float) -> float:
        if self.config.replay_keep == "loss":
            return loss
        if self.config.replay_keep == "rollout":
            return self._rollout_score(loss)
        # the worst task's agreement (mean over layers), as a loss to minimise
        per_layer = [b.routing_agreement() for b in self.banks]
        return -min(float(np.mean([layer[j] for layer in per_layer])) for j in range(len(per_layer[0])))

    def _rollout_score(self, loss: float) -> float:
        """The replay loss of a state that keeps the new task's check success, inf otherwise. Not
        rolled out (inf): a state off the cadence, one that cannot beat the best kept loss, and
        every state after the first that failed (the replay moves the routers further from there)."""
        c, e = self._checks, self.config
        if c is None:
            raise RuntimeError("LiMoDE+ replay_keep='rollout' scores replay states only inside end_task")
        epoch = len(c.losses)
        c.losses.append(loss)
        if epoch == 0:  # the routers as the task left them: the bar
            c.start, c.best = self.check(self.task, e.replay_check_episodes), loss
            return loss
        if c.failed or epoch % e.replay_check_every or not loss < c.best:
            return float("inf")
        sr = self.check(self.task, e.replay_check_episodes)
        c.epochs.append({"epoch": epoch, "loss": loss, "success": sr})
        if sr < c.start:
            c.failed = True  # the replay moves on from here; its later states are not rolled out
            return float("inf")
        c.best = loss
        return loss

    def router_drift(self):
        """LiMoDE's, and with replay_keep="rollout" the last replay's check: the new task's success on
        the check layouts as the task left it ("start") and at each checked epoch."""
        out = super().router_drift()
        if out is not None and self._last_check is not None:
            out["replay_check"] = self._last_check
        return out

    def needs_task_inputs(self) -> bool:
        return super().needs_task_inputs() or self.config.expert_init == "transfer"

    @torch.no_grad()
    def init_new_experts(self, inputs) -> None:
        if self.config.expert_init == "transfer":
            for b, (x, d, c) in zip(self.banks, inputs):
                if b.shared_expert:
                    continue
                n = b.n_experts  # the new expert is n - 1; the old ones route as before it existed
                b.expert_limit = n - 1
                try:
                    j = int(b.coefficients(x.float(), None if d is None else d.float(),
                                           None if c is None else c.float())[:, :n - 1].mean(0).argmax())
                finally:
                    b.expert_limit = None
                A, B = b.expert(j)
                b.A_new.copy_(A)
                b.B_new.copy_(B)
        super().init_new_experts(inputs)  # the new query (LiMoDE's query_init)

    def query_margin(self) -> float:
        s = self.config.new_share
        return math.log(s / (1 - s))

    def make_optimizer(self):
        ratio = self.config.expert_lr_ratio
        if ratio == 1.0:
            return super().make_optimizer()
        fast = {id(b.B_new) for b in self.banks if b.B_new is not None and b.B_new.requires_grad}
        params = [p for p in self.policy.parameters() if p.requires_grad]
        lr, wd = self.train_cfg.lr, self.train_cfg.weight_decay
        groups = [{"params": [p for p in params if id(p) not in fast]},
                  {"params": [p for p in params if id(p) in fast], "lr": lr * ratio}]
        return torch.optim.AdamW(groups, lr=lr, weight_decay=wd, fused=True)

    def post_replay_task_weights(self):
        w = self.config.replay_new_weight
        if w == 1.0:
            return None
        return [1.0] * (len(self.banks[0].memory) - 1) + [w]

    def end_task(self, k, data):
        self._anchor = data if self.config.replay_anchor > 0 else None  # post_replay's BC batches
        self._last_check = None
        rollout = self.config.replay_keep == "rollout"
        if rollout and self.check is None:
            raise ValueError("LiMoDE+ replay_keep='rollout' rolls out the task just learned: its learner needs "
                             "`check` (set by the lifelong job, limode.engine.run)")
        self._checks = _ReplayChecks() if rollout else None
        try:
            super().end_task(k, data)
            c = self._checks
            self._last_check = {"start": c.start, "epochs": c.epochs} if c is not None and c.start is not None else None
        finally:
            self._anchor = self._checks = None
            self.policy.zero_grad(set_to_none=True)  # the anchor's gradients on what the replay does not train

    def post_replay_step_loss(self, picks, task_weights) -> torch.Tensor:
        loss = super().post_replay_step_loss(picks, task_weights)
        if self._anchor is None:
            return loss
        data = self._anchor
        idx = self.rng.choice(len(data), size=min(self.train_cfg.batch_size, len(data)), replace=False)
        device = next(self.policy.parameters()).device
        return loss + self.config.replay_anchor * self.policy(to_device(data.batch(idx), device))[0]

    def start_task(self, k, data=None):
        super().start_task(k, data)  # the new expert and query (LiMoDE's init from the task's inputs)
        frozen = self.config.old_queries == "frozen"
        self._fixed = [[(name, getattr(b, name).detach()[:, :-1].clone()) for name in ("router", "context_router")
                        if getattr(b, name) is not None] if frozen else [] for b in self.banks]

    def observe(self, batch):
        info = super().observe(batch)
        self.after_router_step()
        return info

    @torch.no_grad()
    def after_router_step(self) -> None:
        for b, fixed in zip(self.banks, self._fixed):
            for name, old in fixed:
                if old.shape[1]:
                    getattr(b, name)[:, :old.shape[1]] = old
