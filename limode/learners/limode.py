"""LiMoDE stage 2: LiMoEAM on the frozen DyMoES backbone, with coefficient replay.

Per task: every adapted linear gets a new expert and router query (earlier experts frozen, router
queries trainable unless `frozen_router`); the loss is L_BC + w * sum_layers L_RS. After the task
(best checkpoint restored) the router inputs of its training windows are stored per layer with
their coefficients, and the routers alone replay the memory of every task so far.

Coefficient replay, as the paper states it, has two parts, and both are built:
* L_RS in the adaptation loss (Sec. III-B: "we store their coefficients for supervision during
  learning the n-th new task"; Implementation details: "additionally include L_RS for the
  lifelong learning stage"): during task n, each step adds L_RS on a mini-batch of every earlier
  task's memory (`replay_batch` rows per task; `replay_split`: in all), in each task's first
  `replay_epochs` epochs.
* The after-task replay ("We perform expert coefficient replay for 10 epochs after each task"):
  once task n's selected checkpoint is restored and its memory stored, `post_replay_epochs`
  router-only epochs over the memory of tasks 1..n (task n included), in mini-batches, with a
  fresh AdamW at the stage's learning rate; the epoch with the lowest L_RS over the whole memory
  is kept (as DMPEL, the closest public implementation, `moe_attn_recall_epochs`). It changes
  the weights after selection, so the trainer measures S[n][n] again by rollout.
Our reading of Tab. 5's "Replay Epochs" column (0 % / 10 % / 100 %): the share of those after-task
epochs run (0, 1 or 10 of 10, `post_replay_epochs`), with L_RS in training on throughout; the
paper does not say, and the ablation rows run both mechanisms apart (`limode.tools.ablations`).

The memory (Sec. III-B: "router input context and its output activation for each task"): by
default every training window (`replay_windows` = 1.0, DMPEL's sample ratio 1.0) contributes
`replay_tokens_per_window` router inputs per layer, drawn among the tokens that reach the loss
(in the last transformer block only the action-query tokens do). `replay_tokens` caps the rows
per layer and task (0: no cap; the memory-size ablation). Stored in fp16; its size per task is
`replay_bytes_per_task` in the run's results.
"""
from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
import torch

from limode.learners import register
from limode.learners.base import AdapterLearner
from limode.moe import LiMoEAM
from limode.policy.adapters import check_placement
from limode.moe.routing import RoutingInputs
from limode.typed import at_least, check_choice, Typed
from limode.utils import generator_from, generator_state, optimizer_step, to_device


@dataclass
class LiMoDEConfig(Typed):
    """LiMoDE's stage 2, LiMoEAM (paper Sec. III-B); run config section `limode`.

    Fields:
        rank: rank of each lifelong expert.
        top_k: k of C(x) = softmax(TopK(W^T x)) (paper: 2).
        routing: "top_k" (the paper) or "top_any" (beyond the paper, its future work: in the
            temporal transformer and the head, the active experts of a token are those with
            sigma(W^T x) > 1 - sigma(M), M a learned linear map of the token's visual dynamics,
            as DyMoES routes in stage 1; the encoders keep top-k). See limode.moe.limoeam.
        frozen_router: ablation, router queries receive no gradient.
        shared_expert: ablation, one expert shared by all tasks (coefficient 1, no router).
        query_init: "task" (the new query points at the new task's mean router input, scaled to win
            the top-k on most of its tokens; see LiMoEAM.init_query_from), "centred" (beyond the
            paper: at where the new task's mean input differs from the stored inputs of the
            earlier tasks, so the new query starts off their inputs) or "random" (the paper does
            not say how q_n is initialised).
        replay: coefficient replay on or off (L_RS in training and the after-task replay; off:
            nothing is stored).
        replay_windows: share of a task's training windows whose router inputs are stored (1.0:
            every window, as the paper implies).
        replay_tokens_per_window: router inputs stored per stored window and layer, drawn at
            random among the window's tokens that reach the loss.
        replay_tokens: cap on the stored router inputs per layer and task (0: no cap).
        replay_batch: stored rows per task in one L_RS mini-batch (training steps and after-task
            replay steps); with `replay_split`, a training step's rows in all.
        replay_split: beyond the paper (which leaves L_RS's mini-batch open): a training step's
            L_RS mini-batch holds `replay_batch` rows in all, split evenly over the stored tasks
            (each task still weighs the same), so its cost stays flat in the tasks learned, as
            ER's one replay batch does; off, every stored task gives `replay_batch` rows, a cost
            that grows with tasks x experts. The after-task replay is the same either way.
        replay_weight: weight of L_RS.
        replay_epochs: how many of each task's first training epochs carry L_RS on the stored
            coefficients of the earlier tasks (capped at the epochs per task; 0 = none).
        post_replay_epochs: router-only replay epochs after each task over the memory of every
            task so far (paper: 10; 0 = none).
        probe_forgetting: diagnostics (costs rollouts): after each task, for every earlier task j,
            its success with one layer group's routing put back to its state after task j (later
            experts left out there), with later experts left out everywhere, and how far each
            group's router inputs moved; written to the job record under "probes".
        scopes: the policy's sub-modules that get experts: "encoders" (observation encoders and
            their FiLM layers), "transformer" (the temporal decoder), "head" (every linear of the
            GMM head: without it the pre-trained head's near-deterministic mixtures (std ~1e-3)
            give a new task NLLs of ~1e5 that features alone are slow to undo).
        targets: linear-layer names adapted inside those scopes: "qkv", "proj" (attention, FiLM),
            "fc1", "fc2" (FFN / base expert, state encoders), "out" (image encoder projection).
    """

    rank: int = 8
    top_k: int = 2
    routing: str = "top_k"
    frozen_router: bool = False
    shared_expert: bool = False
    query_init: str = "task"
    replay: bool = True
    replay_windows: float = 1.0
    replay_tokens_per_window: int = 1
    replay_tokens: int = 0
    replay_batch: int = 256
    replay_split: bool = False
    replay_weight: float = 1.0
    replay_epochs: int = 10
    post_replay_epochs: int = 10
    probe_forgetting: bool = False
    scopes: tuple[str, ...] = ("encoders", "transformer", "head")
    targets: tuple[str, ...] = ("qkv", "proj", "fc1", "fc2", "out")

    def validate(self):
        for name in ("rank", "top_k", "replay_tokens_per_window", "replay_batch"):
            at_least(self, name, 1)
        for name in ("replay_weight", "replay_epochs", "post_replay_epochs", "replay_tokens"):
            at_least(self, name, 0)
        if not 0 < self.replay_windows <= 1:
            raise ValueError(f"LiMoDEConfig.replay_windows must be in (0, 1], got {self.replay_windows}")
        check_choice("LiMoDEConfig.query_init", self.query_init, ("task", "centred", "random"))
        check_choice("LiMoDEConfig.routing", self.routing, ("top_k", "top_any"))
        check_placement(type(self).__name__, self.scopes, self.targets)


def replay_picks(sizes: list[int], batch: int, split: bool, rng: np.random.Generator) -> list[torch.Tensor | None]:
    """Per stored task (memory sizes `sizes`), the rows of one L_RS mini-batch, drawn with
    replacement; None: all of that task's rows (it has no more than it would be given). Not split:
    `batch` rows from each task. Split: `batch` rows in all, batch // T per task and one more for
    batch % T tasks drawn at random (a task given none is left out of that step's L_RS)."""
    if not split:
        counts = [batch] * len(sizes)
    else:
        T = len(sizes)
        counts = np.full(T, batch // T)
        counts[rng.permutation(T)[:batch % T]] += 1
    return [torch.from_numpy(rng.integers(0, m, c)) if m > c else None for m, c in zip(sizes, counts)]


def layer_group(name: str) -> str:
    """The layer group of an adapted linear, by its module name (forgetting diagnostics)."""
    if name.startswith("encoders."):
        if ".film." in name:
            return "film"
        return "proprio encoder" if name.startswith("encoders.proprio.") else "visual encoder"
    if ".attn." in name:
        return "attention"
    if ".ffn." in name:
        return "ffn"
    return "head" if name.startswith("head.") else "other"


@register("limode")
class LiMoDE(AdapterLearner):
    name = "limode"
    cost = 2.0
    backbone = "dymoes"
    Config = LiMoDEConfig
    adapter_kinds = ("limoeam",)
    adapter_kind = "limoeam"

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)  # all stage-1 weights, DyMoES included, frozen
        self.banks: list[LiMoEAM]
        self.epoch = 0
        self.rng = np.random.default_rng(torch.initial_seed() + 2)  # the run's seed (seed_everything)
        self.post_replay_losses: list[list[float]] = []  # per task: L_RS on the memory after each replay epoch
        names = {id(m): n for n, m in policy.named_modules()}
        self.bank_groups = [layer_group(names[id(b)]) for b in self.banks]
        self.router_states: list[list[list[torch.Tensor]]] = []  # probe_forgetting: per task, per bank

    def adapter_options(self, policy) -> dict:
        e = self.config
        return {"top_k": e.top_k, "frozen_router": e.frozen_router, "shared_expert": e.shared_expert,
                "routing": e.routing, "dyn_dim": policy.cfg.embed_dim}

    def start_task(self, k, data=None):
        self.task, self.epoch = k, 0
        init = data is not None and self.needs_task_inputs() and self.banks[0].n_experts > 0
        # the new task's router inputs under the model learned so far, before its query exists
        inputs = self.router_inputs(data) if init else None
        for b in self.banks:
            b.add_expert()
        if inputs is not None:
            self.init_new_experts(inputs)
        super().start_task(k, data)

    def needs_task_inputs(self) -> bool:
        """Whether start_task reads the new task's router inputs (to initialise the new query)."""
        return self.config.query_init in ("task", "centred")

    def init_new_experts(self, inputs) -> None:
        """The new query of every layer from the new task's router inputs (x, dyn, ctx) per layer
        (`query_init`); the new expert stays the zero map."""
        if self.config.query_init in ("task", "centred"):
            centred = self.config.query_init == "centred"
            for b, (x, _, c) in zip(self.banks, inputs):
                b.init_query_from(x, centre=b.memory_mean() if centred else None, ctx=c, margin=self.query_margin())

    def query_margin(self) -> float:
        """How far above LiMoDE's init the new query's logit starts (LiMoEAM.init_query_from): 0."""
        return 0.0

    def start_epoch(self, epoch):
        self.epoch = epoch

    def replay_active(self) -> bool:
        e = self.config
        return e.replay and bool(self.banks[0].memory) and self.epoch <= e.replay_epochs

    def replay_picks(self) -> list[torch.Tensor | None]:
        """One training step's L_RS mini-batch (the same rows in every layer: a row is one stored
        token of one window); see `replay_picks`."""
        return replay_picks(self.banks[0].memory_sizes(), self.config.replay_batch, self.config.replay_split, self.rng)

    replay_kind = "mse"  # the paper's L_RS (limode_plus: a choice)

    def replay_loss(self, picks=None, task_weights=None) -> torch.Tensor:
        """L_RS summed over the layers (`task_weights`: per stored task, None: equal); the picked
        rows' bookkeeping is built once for all of them."""
        first = self.banks[0]
        rows = first.replay_rows(picks, task_weights) if first.memory and not first.shared_expert else picks
        return torch.stack([b.replay_loss(rows, self.replay_kind) for b in self.banks]).sum()

    def after_router_step(self) -> None:
        """After every optimiser step that moves the routers (training and after-task replay)."""

    def loss(self, batch):
        loss, info = self.policy(batch)
        if self.replay_active():
            rs = self.replay_loss(self.replay_picks())
            info["l_rs"] = float(rs.detach())
            loss = loss + self.config.replay_weight * rs
        return loss, info

    @torch.no_grad()
    def router_inputs(self, data, chunk: int = 256) -> list[tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]]:
        """Per layer: router inputs (m, C_in) from `replay_windows` of this task's training windows,
        `replay_tokens_per_window` per window drawn among the tokens that reach the loss (the
        policy's training forward), with their tokens' dynamics (m, C) for top-any layers that
        route on them and their instructions (m, D) for layers that route on those (else None);
        at most `replay_tokens` rows when that is set."""
        e = self.config
        rng = torch.Generator().manual_seed(1000 + self.task)
        n = len(data)
        windows = torch.randperm(n, generator=rng)[:max(1, round(e.replay_windows * n))].sort().values
        rows: dict[int, list] = {id(b): [] for b in self.banks}
        seen: set[int] = set()  # per forward, keyed by layer: forward order need not be module order
        B = 0

        def keep(mod, args, kwargs):
            if id(mod) in seen:
                raise RuntimeError("a LiMoEAM layer ran twice in one forward: its router inputs are ambiguous")
            seen.add(id(mod))
            x = args[0].reshape(-1, args[0].shape[-1])  # (B * r, C_in), window-major
            r = x.shape[0] // B
            routing = args[1] if len(args) > 1 else kwargs.get("routing")
            routing = routing if routing is not None else RoutingInputs()
            d = routing.dynamics_rows(x.shape[0]) if mod.routing == "top_any" else None
            c = routing.instruction_rows(x.shape[0]) if mod.context_router is not None else None
            pick = (torch.arange(B)[:, None] * r
                    + torch.randint(0, r, (B, e.replay_tokens_per_window), generator=rng)).reshape(-1).to(x.device)
            rows[id(mod)].append((x[pick].clone(), None if d is None else d[pick].clone(),
                                  None if c is None else c[pick].clone()))

        hooks = [b.register_forward_pre_hook(keep, with_kwargs=True) for b in self.banks]
        was_training = self.policy.training
        self.policy.eval()
        try:
            for s in range(0, len(windows), chunk):
                idx = windows[s:s + chunk].numpy()
                B = len(idx)
                seen.clear()
                self.policy(to_device(data.batch(idx), self.device))  # the training forward: the tokens the loss reads
                if len(seen) != len(self.banks):
                    raise RuntimeError(f"expected one input per LiMoEAM layer, saw {len(seen)} for {len(self.banks)}")
        finally:
            for h in hooks:
                h.remove()
            self.policy.train(was_training)
        m = len(windows) * e.replay_tokens_per_window
        cap = torch.randperm(m, generator=rng)[:e.replay_tokens].sort().values if e.replay_tokens and m > e.replay_tokens else None
        out = []
        for b in self.banks:
            parts = rows[id(b)]
            x, d, c = (None if parts[0][i] is None else torch.cat([p[i] for p in parts]) for i in range(3))
            if cap is not None:
                x, d, c = (None if t is None else t[cap.to(t.device)] for t in (x, d, c))
            out.append((x, d, c))
        return out

    def end_task(self, k, data):
        e = self.config
        if e.replay and not e.shared_expert:
            for b, (inputs, dyn, ctx) in zip(self.banks, self.router_inputs(data)):
                b.remember(inputs, dyn, ctx)
            self.post_replay()
        if e.probe_forgetting:
            self.router_states.append([[p.detach().clone() for p in b.router_parameters()] for b in self.banks])

    # ------------------------------------------------------------ forgetting diagnostics
    @contextlib.contextmanager
    def routing_as_after(self, j: int, groups=None, routers: bool = True):
        """Inside, the layers of `groups` (None: all) route among experts 0..j alone and, with
        `routers`, with their router (queries, threshold) as it was after task j: with every group
        restored the policy is the one task j ended with (experts and backbone do not change)."""
        picked = [(b, s) for b, g, s in zip(self.banks, self.bank_groups, self.router_states[j])
                  if groups is None or g in groups]
        saved = [[p.detach().clone() for p in b.router_parameters()] for b, _ in picked]
        try:
            with torch.no_grad():
                for b, state in picked:
                    b.expert_limit = j + 1
                    if routers:
                        for p, v in zip(b.router_parameters(), state):
                            p[tuple(slice(0, n) for n in v.shape)].copy_(v)  # the router's first j+1 columns
            yield
        finally:
            with torch.no_grad():
                for (b, _), old in zip(picked, saved):
                    b.expert_limit = None
                    for p, v in zip(b.router_parameters(), old):
                        p.copy_(v)

    def probe(self, k: int, evaluate, data_of) -> dict | None:
        """probe_forgetting: after task k, for each earlier task j: success as it is, with later
        experts left out everywhere (admixture), with each layer group's routing as after task j
        alone; and per group the mean relative distance between the router inputs stored for j
        and the ones the current model computes on the same windows and tokens (input drift)."""
        if not self.config.probe_forgetting or k == 0:
            return None
        groups = list(dict.fromkeys(self.bank_groups))
        out = []
        for j in range(k):
            was = self.task
            self.task = j  # router_inputs draws the same windows and tokens as when j was stored
            try:
                now = self.router_inputs(data_of(j))
            finally:
                self.task = was
            drift: dict[str, list[float]] = {g: [] for g in groups}
            for b, g, (x, _, _) in zip(self.banks, self.bank_groups, now):
                if b.memory:
                    e = b.memory[j][0].float()
                    drift[g].append(float(((x - e).norm(dim=-1) / e.norm(dim=-1).clamp(min=1e-6)).mean()))
            entry = {"task": j, "success": evaluate(j), "input_drift": {g: float(np.mean(v)) for g, v in drift.items() if v}}
            with self.routing_as_after(j, routers=False):
                entry["later_experts_out"] = evaluate(j)
            entry["group_restored"] = {}
            for g in groups:
                with self.routing_as_after(j, [g]):
                    entry["group_restored"][g] = evaluate(j)
            out.append(entry)
        return {"after_task": k, "old": out}

    def post_replay(self) -> list[float]:
        """The after-task coefficient replay: `post_replay_epochs` router-only epochs over every
        stored task's memory; keeps the epoch with the lowest L_RS on the whole memory and returns
        that loss after each epoch."""
        e = self.config
        params = self.post_replay_parameters()
        single = e.routing == "top_k" and self.banks[0].n_experts < 2  # one expert: its coefficient is 1
        if not e.post_replay_epochs or not params or single:
            return []
        opt = torch.optim.AdamW(params, lr=self.train_cfg.lr, weight_decay=self.train_cfg.weight_decay)
        sizes = self.banks[0].memory_sizes()
        bs = e.replay_batch
        steps = -(-max(sizes) // bs)  # an epoch passes once over the largest memory; smaller ones wrap
        best, kept, losses = float("inf"), None, []
        tw = self.post_replay_task_weights()
        if self.keep_replay_start:  # the routers as the task left them compete with the epochs
            with torch.no_grad():
                best, kept = self.replay_epoch_score(float(self.replay_loss(None, tw))), [p.detach().clone() for p in params]
        with torch.enable_grad():  # end_task may be called under no_grad
            for _ in range(e.post_replay_epochs):
                perms = [np.resize(self.rng.permutation(m), steps * bs) for m in sizes]
                for s in range(steps):
                    picks = [torch.from_numpy(p[s * bs:(s + 1) * bs]) for p in perms]
                    optimizer_step(opt, self.post_replay_step_loss(picks, tw), self.train_cfg.grad_clip)
                    self.after_router_step()
                with torch.no_grad():
                    losses.append(float(self.replay_loss(None, tw)))
                    score = self.replay_epoch_score(losses[-1])
                if score < best:
                    best, kept = score, [p.detach().clone() for p in params]
        with torch.no_grad():
            for p, v in zip(params, kept or []):  # no finite epoch: the routers stay as the last one left them
                p.copy_(v)
        self.post_replay_losses.append(losses)
        return losses

    keep_replay_start = False  # the paper's (DMPEL's) recipe keeps one of the replay epochs

    def post_replay_step_loss(self, picks, task_weights) -> torch.Tensor:
        """What one after-task replay step minimises: L_RS on the picked rows (the paper's)."""
        return self.replay_loss(picks, task_weights)

    def post_replay_task_weights(self) -> list[float] | None:
        """Each stored task's weight in the after-task replay's L_RS (None: the paper's, equal)."""
        return None

    def post_replay_parameters(self) -> list[torch.Tensor]:
        """What the after-task replay trains: every trainable router parameter (the paper's)."""
        return [p for b in self.banks for p in b.router_parameters() if p.requires_grad]

    def replay_epoch_score(self, loss: float) -> float:
        """What the after-task replay keeps the lowest of: L_RS on the whole memory (DMPEL)."""
        return loss

    def router_drift(self):
        """Per stored task j (all tasks so far): the L2 distance between the stored coefficients and
        the router's current ones on the stored inputs, per layer and its mean over layers, and the
        fraction of those tokens whose own expert j is still in the top-k (mean over layers); and
        the last after-task replay's L_RS on the whole memory after each of its epochs."""
        per_layer = [b.drift() for b in self.banks if b.memory]  # [layer][task] -> (dist, own)
        if not per_layer:
            return None
        n = len(per_layer[0])
        return {"post_replay_loss": self.post_replay_losses[-1] if self.post_replay_losses else None,
                "coef_dist": [float(np.mean([layer[j][0] for layer in per_layer])) for j in range(n)],
                "own_in_topk": [float(np.mean([layer[j][1] for layer in per_layer])) for j in range(n)],
                "coef_dist_per_layer": [[round(layer[j][0], 5) for layer in per_layer] for j in range(n)]}

    def trainable_params(self):
        """All lifelong experts (every task's) and the router queries."""
        routers = sum(p.numel() for b in self.banks for p in (b.router, b.context_router) if p is not None)
        thresholds = sum(p.numel() for b in self.banks if b.threshold is not None for p in b.threshold.parameters())
        return super().trainable_params() + routers + thresholds

    def state_dict(self):
        """AdapterLearner's, the replay memory of every layer (fp16 as stored), its RNG, the
        after-task replay losses and (probe_forgetting) the routers after each task."""
        return {**super().state_dict(), "epoch": self.epoch, "rng": generator_state(self.rng),
                "post_replay_losses": [list(v) for v in self.post_replay_losses],
                "router_states": [[list(s) for s in per_bank] for per_bank in self.router_states],
                "memory": [[tuple(entry) for entry in b.memory] for b in self.banks],
                "memory_instruction": [list(b.memory_instruction) for b in self.banks]}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.epoch = state["epoch"]
        self.rng = generator_from(state["rng"])
        self.post_replay_losses = [list(v) for v in state["post_replay_losses"]]
        self.router_states = [[list(s) for s in per_bank] for per_bank in state["router_states"]]
        if len(state["memory"]) != len(self.banks):
            raise ValueError(f"limode: the saved state holds the memory of {len(state['memory'])} layers, "
                             f"this policy has {len(self.banks)}")
        for b, memory, langs in zip(self.banks, state["memory"], state["memory_instruction"]):
            b.memory = [tuple(entry) for entry in memory]
            b.memory_instruction = list(langs)
            b._replay_cat = None

    def replay_bytes_per_task(self):
        per_layer = [b.memory_bytes() for b in self.banks]
        return [sum(layer[j] for layer in per_layer) for j in range(len(per_layer[0]))] if per_layer else []
