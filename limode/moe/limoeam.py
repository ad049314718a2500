"""Lifelong low-rank experts on a frozen linear layer.

`ExpertBank` holds the growing set of low-rank experts dE_j(x) = B_j A_j x of one linear layer
and computes W_pre x + sum_j C_j(x) dE_j(x) in two matmuls. Experts of finished tasks live in one
frozen buffer pair `A_old (C_in, (n-1) r)`, `B_old ((n-1) r, C_out)`; the current task's expert is
the only trainable pair `A_new`, `B_new`. No Python loop over experts anywhere. Subclasses only
decide the coefficients C(x):

* `LiMoEAM` (paper Sec. III-B, Eq. 5): the router W = [q_1 ... q_n] (C_in, n) grows by one query
  per task and stays trainable; C(x) = softmax(TopK(W^T x)). "TopK retains the top-k values,
  setting all others to zero": a zero logit would still receive softmax mass, so, as in standard
  top-k MoE, the others are set to -inf (weight exactly 0). With fewer than k experts, all are
  used. Coefficient replay (Eq. 6) keeps (router input, coefficients) samples per task and
  penalises the router's drift on them.
  `routing="top_any"` (beyond the paper; its future work): in the temporal transformer and the
  head, the experts of a token are those whose sigma(W^T x) exceeds 1 - sigma(M), M = a learned
  linear map of the token's visual dynamics f_o - f_{o-T} (DyMoES's threshold, Sec. III-A), with
  the straight-through sign of DyMoES; C(x) is the softmax over the active experts (all zero
  when none is: the pre-trained layer alone). The dynamics come with the call,
  `layer(x, RoutingInputs(dyn=...))`; a call without them (the observation encoders, which encode
  a frame before its window exists) routes top-k.
  `context_dim` (beyond the paper; LiMoDE+'s `router_context="instruction"`): the router also
  reads the sample's instruction embedding l, logits W^T x + V^T l, V (D, n) growing by one zero
  column per task; l comes with the call, `RoutingInputs(lang=...)`. A layer whose tokens of
  two tasks look alike (the proprio encoder, the action-query token) can then still tell them
  apart. It is the instruction every method's policy is conditioned on, not a task id.
* `TaskLoRA` (TAIL): one adapter per task, selected by the oracle task id `active`; only that
  expert's rank slice is computed.
"""
from __future__ import annotations

import contextlib
import math
from typing import NamedTuple

import torch
import torch.nn as nn

from limode.moe.dymoes import grouped_lowrank_mix, grouped_pairs_mix, lowrank_mix, softmax_rows
from limode.moe.routing import RoutingInputs
from limode.registry import Registry

# the stage-2 adapter kinds by name (a checkpoint's adapter spec names its kind)
ADAPTERS = Registry("adapter kind")

# From this many experts on, and where the dense path's work N n r (C_in + C_out) reaches
# GROUPED_MIN_WORK, LiMoEAM computes each token's selected experts only (grouped_pairs_mix), so
# its cost stays flat in the number of tasks learned; below, computing every expert's slice is
# cheaper than sorting tokens by expert (README, Efficiency: `limode bench` scaling).
GROUPED_MIN_EXPERTS = 16
GROUPED_MIN_WORK = 2 ** 23
TOP_ROWS_MIN = 2 ** 13  # logits from which top_rows' max passes beat topk (docs/speed.md)


def top_rows(logits: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """logits.topk(k, dim=-1) for logits (N, n): (values (N, k), indices (N, k)), largest first.
    From GROUPED_MIN_EXPERTS experts and TOP_ROWS_MIN logits on and for k <= 2, by k max passes
    (torch's CPU topk is several times slower there, faster on a control step's few tokens); the
    same values and gradient, and the same indices unless two logits of a row are equal (then
    another of the equal ones may be picked; never one twice)."""
    if k > 2 or logits.shape[1] < GROUPED_MIN_EXPERTS or logits.numel() < TOP_ROWS_MIN:
        return logits.topk(k, dim=-1)
    vals, ids = logits.max(-1, keepdim=True)  # (N, 1)
    if k == 2:
        v2, i2 = logits.scatter(-1, ids, float("-inf")).max(-1, keepdim=True)
        # a row with one finite logit (expert_limit = 1): its second pick is any other expert
        i2 = torch.where(i2 == ids, (ids + 1) % logits.shape[1], i2)
        vals, ids = torch.cat([vals, v2], -1), torch.cat([ids, i2], -1)
    return vals, ids


@contextlib.contextmanager
def memory_left_out(module: nn.Module):
    """Inside, the LiMoEAM layers under `module` hold no replay memory (what is pickled then is a
    policy for acting: rollout workers get the weights, not every stored router input); restored
    on exit, the same objects."""
    layers = [m for m in module.modules() if isinstance(m, LiMoEAM)]
    saved = [(m.memory, m.memory_instruction, getattr(m, "_replay_cat", None)) for m in layers]
    for m in layers:
        m.memory, m.memory_instruction, m._replay_cat = [], [], None
    try:
        yield
    finally:
        for m, (mem, langs, cat) in zip(layers, saved):
            m.memory, m.memory_instruction, m._replay_cat = mem, langs, cat


class ExpertBank(nn.Module):
    takes_routing = True  # forward(x, routing): see limode.moe.routing.routed
    reads_routing = False  # whether its router reads them (LiMoEAM: top-any dynamics, instructions)

    def __init__(self, base: nn.Linear, rank: int = 8):
        super().__init__()
        self.base = base
        for p in self.base.parameters():
            p.requires_grad_(False)  # W_pre is frozen in stage 2
        self.rank = rank
        d_in, d_out = base.in_features, base.out_features
        w = base.weight
        self.register_buffer("A_old", w.new_zeros(d_in, 0))
        self.register_buffer("B_old", w.new_zeros(0, d_out))
        self.register_parameter("A_new", None)
        self.register_parameter("B_new", None)
        self.n_experts = 0
        self._cache: tuple | None = None  # LiMoEAM's fused inference weights, rebuilt when a weight changes

    def add_expert(self) -> None:
        """Freeze the experts learned so far and start a new trainable one."""
        self._cache = None
        if self.A_new is not None:
            self.A_old = torch.cat([self.A_old, self.A_new.detach()], dim=1)
            self.B_old = torch.cat([self.B_old, self.B_new.detach()], dim=0)
        d_in, d_out = self.base.in_features, self.base.out_features
        w = self.base.weight
        A = w.new_empty(d_in, self.rank)
        nn.init.kaiming_uniform_(A.T, a=math.sqrt(5))
        self.A_new = nn.Parameter(A)
        self.B_new = nn.Parameter(w.new_zeros(self.rank, d_out))  # a new expert starts as the zero map
        self.n_experts += 1

    def expert(self, j: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(A_j, B_j) of expert j (the last one is the trainable pair)."""
        if j == self.n_experts - 1:
            return self.A_new, self.B_new
        s = slice(j * self.rank, (j + 1) * self.rank)
        return self.A_old[:, s], self.B_old[s]

    def train(self, mode: bool = True):
        # the fused inference weights are rebuilt after any training: a fused optimiser step
        # (AdamW(fused=True)) updates the weights in place without bumping their version counters
        if mode:
            self._cache = None
            self._all_grouped_cache = None  # LiMoEAM's gathered-inference copy holds the trainable expert too
        return super().train(mode)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        self._cache = None
        # the frozen buffers grow with the number of experts: take their saved shapes
        for name in ("A_old", "B_old"):
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def coefficients(self, x: torch.Tensor) -> torch.Tensor:  # (N, C_in) -> (N, n_experts)
        raise NotImplementedError

    def __getstate__(self):
        state = super().__getstate__().copy()
        state["_cache"] = None  # derived: not shipped to rollout workers
        state.pop("_grouped_cache", None)
        state.pop("_replay_cat", None)
        state.pop("_all_grouped_cache", None)
        return state

    def _stacked(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """All experts as one A (C_in, n r), B (n r, C_out) and the expert id of each rank column.
        (Inference does not come here every call: LiMoEAM caches its fused weights, `_fused`.)"""
        A = torch.cat([self.A_old, self.A_new], dim=1)
        B = torch.cat([self.B_old, self.B_new], dim=0)
        return A, B, self._slice_index(self.n_experts, A.device)

    def _slice_index(self, n: int, device) -> torch.Tensor:
        idx = getattr(self, "_idx", None)
        if idx is None or idx.numel() != n * self.rank or idx.device != device:
            idx = self._idx = torch.arange(n, device=device).repeat_interleave(self.rank)  # (n*r,)
        return idx

    def forward(self, x: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        """x (..., C_in) -> (..., C_out); `routing`: what the router reads besides x (LiMoEAM)."""
        if self.n_experts == 0:
            return self.base(x)
        shape = x.shape
        xf = x.reshape(-1, shape[-1])  # (N, C_in)
        return self.mix(xf, self.base(xf), routing).reshape(*shape[:-1], -1)

    def mix(self, xf: torch.Tensor, y: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        """y + sum_j C_j(x) dE_j(x) for x (N, C_in), y (N, C_out) the frozen layer's output."""
        if self.n_experts == 1 or getattr(self, "shared_expert", False):
            return torch.addmm(y, xf @ self.A_new, self.B_new)  # a single expert has coefficient 1
        C = self.coefficients(xf)  # (N, n)
        A, B, idx = self._stacked()  # (C_in, n*r), (n*r, C_out), (n*r,)
        return lowrank_mix(xf, A, B, C, idx, add=y)


@ADAPTERS.register("limoeam")
class LiMoEAM(ExpertBank):
    """Mixture of lifelong experts with a growing router and coefficient replay."""

    def __init__(self, base: nn.Linear, rank: int = 8, top_k: int = 2, frozen_router: bool = False,
                 shared_expert: bool = False, routing: str = "top_k", dyn_dim: int | None = None,
                 context_dim: int | None = None):
        super().__init__(base, rank)
        self.top_k = top_k
        self.frozen_router = frozen_router
        self.shared_expert = shared_expert
        if routing not in ("top_k", "top_any"):
            raise ValueError(f"LiMoEAM routing must be 'top_k' or 'top_any', got {routing!r}")
        self.routing = routing
        self.register_parameter("router", None)  # W (C_in, n): column j is the query q_j
        self.context_dim = context_dim
        self.register_parameter("context_router", None)  # V (D, n): the instruction's part of each logit
        self.expert_limit: int | None = None  # diagnostics only: route among the first experts alone
        self.threshold = None
        if routing == "top_any":
            if dyn_dim is None:
                raise ValueError("LiMoEAM routing='top_any' needs dyn_dim (the width of the dynamics features)")
            # M = w . (f_o - f_{o-T}) + b; starts at 0: an expert is active where its logit is > 0
            self.threshold = nn.Linear(dyn_dim, 1, device=base.weight.device)  # beside the layer (a GPU policy's)
            nn.init.zeros_(self.threshold.weight)
            nn.init.zeros_(self.threshold.bias)
            self.threshold.requires_grad_(not frozen_router)
        # replay memory M: per task j, router inputs e (m, C_in), their dynamics d (m, C) with top-any
        # routing (else None) and coefficients C_j(e) (m, j), fp16
        self.memory: list[tuple[torch.Tensor, torch.Tensor | None, torch.Tensor]] = []
        self.memory_instruction: list[torch.Tensor | None] = []  # per task: its instruction (D,) with context_dim

    def add_expert(self) -> None:
        if self.shared_expert and self.n_experts == 1:
            return  # ablation: one expert keeps training across all tasks
        super().add_expert()
        d_in = self.base.in_features
        q = self.base.weight.new_empty(d_in, 1).normal_(0, 1 / math.sqrt(d_in))
        W = q if self.router is None else torch.cat([self.router.detach(), q], dim=1)
        self.router = nn.Parameter(W, requires_grad=not self.frozen_router)
        if self.context_dim:
            v = self.base.weight.new_zeros(self.context_dim, 1)  # the instruction starts with no say
            V = v if self.context_router is None else torch.cat([self.context_router.detach(), v], dim=1)
            self.context_router = nn.Parameter(V, requires_grad=not self.frozen_router)

    @property
    def reads_routing(self) -> bool:
        return (self.routing == "top_any" and not self.shared_expert) or self.context_router is not None

    def __getstate__(self):
        state = super().__getstate__()
        # entries may be views of the concatenated copy; pickled as views, each would carry all of
        # that copy (a plain pickle: once per entry): as their own tensors they carry the memory once
        state["memory"] = [tuple(None if t is None else t.clone() for t in entry) for entry in self.memory]
        return state

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("router", "context_router"):
            if prefix + name in state_dict and getattr(self, name) is not None:
                setattr(self, name, nn.Parameter(torch.empty_like(state_dict[prefix + name]),
                                                 requires_grad=getattr(self, name).requires_grad))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    @torch.no_grad()
    def init_query_from(self, x: torch.Tensor, quantile: float = 0.9, centre: torch.Tensor | None = None,
                        ctx: torch.Tensor | None = None, margin: float = 0.0) -> None:
        """Point the newest query at the new task's router inputs x (m, C_in), recorded from the
        model learned so far (before this task's expert and query existed), with a norm such that
        on a token of median projection its logit tops the `quantile` of the old experts' best
        logits. The top-2 mixture then starts as "new expert + the best old one" (the paper's
        Fig. 5c), instead of the new expert losing the top-k to older, longer-trained queries and
        learning from a small share. (The scale is set from the median projection, not from the
        per-token ratio best_old / projection, which explodes on tokens nearly orthogonal to the
        mean direction and then gives q_n a norm that saturates every softmax it enters.)
        With `centre` (C_in,), the earlier tasks' mean stored input, the direction is where the
        new task's mean differs from it. With `context_dim`, ctx (m, D) are the inputs' instructions
        (the old experts' logits include their instruction part; the new one's starts at 0).
        `margin` raises the new logit on the token of median projection by that much more (on
        another token by margin x its projection / the median's), which multiplies the new
        expert's odds against the best old one there by exp(margin)."""
        n = self.n_experts
        if n < 2 or self.shared_expert:
            return
        x = x.float()
        mu = x.mean(0)
        if centre is not None:
            d = mu - centre.float()
            d = d / d.norm().clamp(min=1e-8)
            # logits have no bias: a difference the new task's tokens mostly project negatively
            # on cannot make its query win; then the plain task-mean direction is used
            if (x @ d > 1e-6).float().mean() >= 0.5:
                mu = d
        mu = mu / mu.norm().clamp(min=1e-8)
        proj = x @ mu  # (m,)
        old = x @ self.router[:, : n - 1]  # (m, n-1)
        if self.context_router is not None and ctx is not None:
            old = old + ctx.float() @ self.context_router[:, : n - 1]
        best_old = old.max(-1).values  # (m,)
        pos = proj[proj > 1e-6]
        if pos.numel() == 0:
            return
        target = torch.quantile(best_old, quantile).clamp(min=0.0)
        scale = (target / pos.median()).clamp(min=1e-3)
        # the margin as a separate term: at 0 the query is LiMoDE's bit for bit
        self.router[:, n - 1] = mu * scale * 1.05 + mu * (margin / pos.median())

    def router_logits(self, x: torch.Tensor, ctx: torch.Tensor | None = None) -> torch.Tensor:
        """(N, n) logits for router inputs x (N, C_in) and, with `context_dim`, their instructions
        ctx (N, D)."""
        logits = x @ self.router
        if self.context_router is None:
            return logits
        if ctx is None:
            raise RuntimeError("a LiMoEAM layer routes on the instruction, but none was given (ctx / RoutingInputs.lang)")
        return logits + ctx @ self.context_router

    def routing_rows(self, n_rows: int, routing: RoutingInputs | None) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """(dyn (n_rows, C) or None, ctx (n_rows, D) or None): what this layer's router reads from `routing`."""
        dyn = routing.dynamics_rows(n_rows) if routing is not None and self.routing == "top_any" else None
        ctx = None
        if self.context_router is not None:
            ctx = (routing or RoutingInputs()).instruction_rows(n_rows).to(self.context_router.dtype)
        return dyn, ctx

    def _topk_softmax(self, logits: torch.Tensor) -> torch.Tensor:
        k = min(self.top_k, logits.shape[1])
        if k == logits.shape[1]:
            return softmax_rows(logits)
        vals, ids = top_rows(logits, k)  # (N, k)
        # softmax over the kept logits, scattered into place: the others get exactly 0
        return torch.zeros_like(logits).scatter_(-1, ids, softmax_rows(vals))

    def _top_any(self, logits: torch.Tensor, dyn: torch.Tensor) -> torch.Tensor:
        """Softmax over the experts with sigma(logit) > 1 - sigma(M(dyn)); logits (N, n), dyn (N, C)."""
        M = self.threshold(dyn)  # (N, 1)
        h = torch.sigmoid(logits) - (1.0 - torch.sigmoid(M))  # (N, n) pre-sign score
        a = (h > 0).to(logits.dtype).detach()  # (N, n) the active set
        m = a + (h - h.detach()) / 2.0  # 0/1 forward, straight-through backward (as DyMoES's (1 + g) / 2)
        self.last_K = a.sum(-1)  # (N,) active experts per token
        e = torch.exp(logits - logits.max(-1, keepdim=True).values.detach())  # (N, n), the largest is 1
        # q_j: softmax weight of j over the active set, or, for an inactive j, the weight it would
        # get if it joined: so the straight-through gradient to M says what activating it would do.
        # (The best-scoring expert is active whenever any is, so active denominators are >= 1.)
        S = (a * e).sum(-1, keepdim=True)  # (N, 1)
        q = e / (S + (1.0 - a) * e).clamp(min=1e-30)
        return m * q

    def _limited(self, logits: torch.Tensor) -> torch.Tensor:
        """logits (N, n) with the experts from `expert_limit` on left out (-inf), as before they
        existed (diagnostics); unchanged without a limit."""
        limit = getattr(self, "expert_limit", None)  # absent on layers pickled before it existed
        if limit is None or limit >= logits.shape[1]:
            return logits
        return logits.masked_fill(torch.arange(logits.shape[1], device=logits.device) >= limit, float("-inf"))

    def _coefs(self, logits: torch.Tensor, dyn: torch.Tensor | None) -> torch.Tensor:
        logits = self._limited(logits)
        if self.routing == "top_any" and dyn is not None:
            return self._top_any(logits, dyn)
        return self._topk_softmax(logits)

    def coefficients(self, x: torch.Tensor, dyn: torch.Tensor | None = None,
                     ctx: torch.Tensor | None = None) -> torch.Tensor:
        """C(x) (N, n) for router inputs x (N, C_in), with top-any routing their dynamics dyn (N, C),
        with `context_dim` their instructions ctx (N, D)."""
        if self.shared_expert:
            return x.new_ones(x.shape[0], 1)
        return self._coefs(self.router_logits(x, ctx), dyn)

    def grouped(self, n_rows: int) -> bool:
        """Whether a call on n_rows tokens takes the grouped path (see GROUPED_MIN_EXPERTS). Not
        while top-any routing trains: its straight-through gradient reaches inactive experts too."""
        n, w = self.n_experts, self.base.weight
        dev = w.device.type
        autocast = torch.is_autocast_enabled(dev)
        dt = torch.get_autocast_dtype(dev) if autocast else w.dtype
        per16 = 16 // dt.itemsize
        # on a GPU only bf16 has a grouped kernel (fp32 falls back to a loop over experts)
        kernel = dev == "cpu" or dt == torch.bfloat16
        return (n >= GROUPED_MIN_EXPERTS and not self.shared_expert and kernel
                # grouped matmuls need 16-byte aligned rows: narrow input layers stay dense
                and all(d % per16 == 0 for d in (self.base.in_features, self.base.out_features, self.rank))
                and (self.routing == "top_k" or not torch.is_grad_enabled())
                and n_rows * n * self.rank * (self.base.in_features + self.base.out_features) >= GROUPED_MIN_WORK)

    def mix(self, xf: torch.Tensor, y: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        # top-any gates even a single expert (what `remember` stores for the first task is gated too)
        top_any = self.routing == "top_any" and not self.shared_expert
        if not top_any and (self.n_experts == 1 or self.shared_expert):
            return super().mix(xf, y)
        dyn, ctx = self.routing_rows(xf.shape[0], routing)
        if self.grouped(xf.shape[0]):
            # the frozen experts grouped (their weights need no gradient), the trainable one as a LoRA
            A3, B3 = self._old_grouped()
            if top_any:
                C = self.coefficients(xf, dyn, ctx)  # (N, n)
                y, c_new = grouped_lowrank_mix(xf, A3, B3, C[:, :-1], add=y), C[:, -1:]
            else:  # top-k: the picks themselves as pairs, expert-major (a zero-weight pick adds 0)
                ids, w = self._selected(xf, ctx)  # (N, k) each
                old = ids < self.n_experts - 1
                pick = old.reshape(-1).nonzero().squeeze(1)  # (M,) the frozen experts' picks, token-major
                e = ids.reshape(-1).index_select(0, pick)
                order = e.argsort(stable=True)  # expert-major, tokens ascending
                pick = pick.index_select(0, order)
                y = grouped_pairs_mix(xf, A3, B3, pick // ids.shape[1], e.index_select(0, order),
                                      w.reshape(-1).index_select(0, pick), add=y)
                c_new = torch.where(old, 0.0, w).sum(-1, keepdim=True)  # (N, 1) the trainable expert's
            return torch.addmm(y, (xf @ self.A_new) * c_new, self.B_new)
        C = self.coefficients(xf, dyn, ctx)  # (N, n)
        A, B, idx = self._stacked()
        return lowrank_mix(xf, A, B, C, idx, add=y)

    def _old_grouped(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The frozen experts as A3 (n-1, C_in, r), B3 (n-1, r, C_out), cached until they change."""
        key = (self.n_experts, self.A_old.data_ptr(), self.A_old._version, self.B_old.data_ptr(), self.B_old._version)
        return self._per_expert("_grouped_cache", key, self.n_experts - 1, lambda: (self.A_old, self.B_old))

    def _per_expert(self, attr: str, key: tuple, n: int, weights) -> tuple[torch.Tensor, torch.Tensor]:
        """weights() -> A (C_in, n r), B (n r, C_out) laid out per expert as A3 (n, C_in, r),
        B3 (n, r, C_out), kept in `attr` until `key` (what the copy was made from) changes."""
        cached = getattr(self, attr, None)
        if cached is None or cached[0] != key:
            with torch.no_grad():
                A, B = weights()
                cached = (key, A.reshape(-1, n, self.rank).transpose(0, 1).contiguous(),
                          B.reshape(n, self.rank, -1).contiguous())
            setattr(self, attr, cached)
        return cached[1], cached[2]

    def forward(self, x: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        """x (..., C_in) -> (..., C_out); `routing` (RoutingInputs): the tokens' dynamics for top-any
        routing, the samples' instructions with `context_dim`."""
        if (self.training or torch.is_grad_enabled() or self.n_experts < 2 or self.shared_expert
                or self.grouped(x.numel() // x.shape[-1])):
            return super().forward(x, routing)
        if self.n_experts >= GROUPED_MIN_EXPERTS and self.routing == "top_k" and not torch.compiler.is_compiling():
            return self._gathered(x, routing)
        # inference: W_pre, all experts' A and the router in ONE matmul (weights fused and cached),
        # so a LiMoEAM layer issues as many matmuls as a LoRA layer does
        W, b, B = self._fused()
        shape = x.shape
        n, r, d_out = self.n_experts, self.rank, self.base.out_features
        h = torch.addmm(b, x.reshape(-1, shape[-1]), W)  # (N, C_out + n r + n)
        dyn, ctx = self.routing_rows(h.shape[0], routing)
        logits = h[:, d_out + n * r:]  # (N, n)
        if ctx is not None:
            logits = logits + ctx @ self.context_router
        C = self._coefs(logits, dyn)  # (N, n)
        z = h[:, d_out:d_out + n * r].reshape(-1, n, r) * C.unsqueeze(-1)  # (N, n, r)
        y = torch.addmm(h[:, :d_out], z.reshape(-1, n * r), B)
        return y.reshape(*shape[:-1], d_out)

    def _gathered(self, x: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        """Top-k inference with many experts on a call too small for the grouped path (a control
        step): route first, then compute each token's k selected experts only, instead of every
        expert's rank slice for every token (the fused path's work grows with the experts)."""
        shape = x.shape
        xf = x.reshape(-1, shape[-1])  # (N, C_in)
        ids, w = self._selected(xf, self.routing_rows(xf.shape[0], routing)[1])  # (N, k)
        A3, B3 = self._all_grouped()  # (n, C_in, r), (n, r, C_out)
        z = torch.bmm(xf.unsqueeze(1).expand(-1, ids.shape[1], -1).reshape(-1, 1, xf.shape[1]),
                      A3.index_select(0, ids.reshape(-1))).reshape(ids.shape[0], -1) * w.repeat_interleave(self.rank, dim=1)  # (N, k r)
        Bs = B3.index_select(0, ids.reshape(-1)).reshape(ids.shape[0], -1, B3.shape[2])  # (N, k r, C_out)
        y = torch.baddbmm(self.base(xf).unsqueeze(1), z.unsqueeze(1), Bs).squeeze(1)
        return y.reshape(*shape[:-1], -1)

    def _selected(self, xf: torch.Tensor, ctx: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-k routing of xf (N, C_in) (with `context_dim`, their instructions ctx (N, D)): each
        token's experts (N, k) and their coefficients (N, k), the non-zero entries of
        `_topk_softmax`'s, exactly."""
        vals, ids = top_rows(self._limited(self.router_logits(xf, ctx)), min(self.top_k, self.n_experts))
        return ids, softmax_rows(vals)

    def _all_grouped(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Every expert (the trainable one last) as A3 (n, C_in, r), B3 (n, r, C_out), cached until
        a weight changes."""
        key = (self.n_experts, self.A_old.data_ptr(), self.A_old._version, self.A_new.data_ptr(), self.A_new._version,
               self.B_old.data_ptr(), self.B_old._version, self.B_new.data_ptr(), self.B_new._version)
        return self._per_expert("_all_grouped_cache", key, self.n_experts, lambda: self._stacked()[:2])

    def _fused_weights(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        A, B, _ = self._stacked()
        W = torch.cat([self.base.weight.T, A, self.router], dim=1)  # (C_in, C_out + n r + n)
        bias = self.base.bias if self.base.bias is not None else W.new_zeros(self.base.out_features)
        return W, torch.cat([bias, W.new_zeros(W.shape[1] - bias.shape[0])]), B

    def _fused(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if torch.compiler.is_compiling():
            return self._fused_weights()  # inductor's freezing folds the concatenation into a constant
        key = (self.n_experts, self.A_old.data_ptr(), self.A_old._version, self.B_old.data_ptr(), self.B_old._version,
               self.A_new.data_ptr(), self.A_new._version, self.B_new._version, self.router.data_ptr(),
               self.router._version, self.base.weight._version)
        if self._cache is None or self._cache[0] != key:
            with torch.no_grad():
                W, b, B = self._fused_weights()
            self._cache = (key, W.contiguous(), b, B.contiguous())
        return self._cache[1], self._cache[2], self._cache[3]

    # ------------------------------------------------------------ coefficient replay
    @torch.no_grad()
    def remember(self, e: torch.Tensor, d: torch.Tensor | None = None, ctx: torch.Tensor | None = None) -> None:
        """Store router inputs e (m, C_in) of the task just learned (with their dynamics d (m, C)
        under top-any routing, their instructions ctx (m, D) with `context_dim`: one task, one
        instruction, stored once) and their coefficients."""
        d = d if self.routing == "top_any" else None
        lang = None
        if self.context_router is not None:
            if ctx is None:
                raise ValueError("LiMoEAM.remember: this layer routes on the instruction; give the rows' ctx")
            lang = ctx[0]
            if not torch.equal(ctx, lang.expand_as(ctx)):
                raise ValueError("LiMoEAM.remember: the stored inputs of one task must share one instruction")
            lang = lang.half()
        c = self.coefficients(e.float(), _f32(d), None if lang is None else lang.float().expand(e.shape[0], -1))
        self.memory.append((e.half(), None if d is None else d.half(), c.half()))
        self.memory_instruction.append(lang)

    def _memory_ctx(self, t: int, m: int) -> torch.Tensor | None:
        """The instruction rows (m, D) of stored task t (None without `context_dim`)."""
        lang = self.memory_instruction[t] if t < len(self.memory_instruction) else None
        return None if lang is None else lang.float().expand(m, -1)

    def replay_rows(self, picks: list[torch.Tensor | None] | None = None,
                    task_weights: list[float] | None = None) -> "ReplayRows":
        """The rows of one L_RS mini-batch in the concatenated memory, with their bookkeeping:
        `picks` per stored task the rows of its memory (empty: the task is left out), None for
        all of them; `task_weights` per stored task its weight in the loss (None: tasks weigh the
        same; the weights of the tasks present are normalised to sum to 1). Every layer of a
        policy stores the same number of rows per task (a row is one token of one window), so one
        ReplayRows serves all of them."""
        x_all, _, _, widths, _, offsets = self._memory_cat()
        sizes = [b - a for a, b in zip(offsets, offsets[1:])]
        dev = x_all.device
        local = None if picks is None else [torch.arange(m) if p is None else p.cpu() for p, m in zip(picks, sizes)]
        counts = sizes if local is None else [len(p) for p in local]
        # per-row bookkeeping built on the CPU from Python ints, moved once (no device sync)
        reps = torch.tensor(counts)
        rows = None
        if local is not None:  # the picked rows as indices into the concatenated memory: one gather per field
            local = torch.cat(local)
            limit = torch.tensor(sizes).repeat_interleave(reps)
            if local.numel() and (local.min() < 0 or (local >= limit).any()):
                raise IndexError(f"L_RS picks: a row outside its task's memory (task sizes {sizes})")
            rows = (local + torch.tensor(offsets[:-1]).repeat_interleave(reps)).to(dev)
        present = sum(1 for n in counts if n)  # a task given no rows is left out
        tw = [1.0] * len(sizes) if task_weights is None else [float(w) for w in task_weights]
        if len(tw) != len(sizes) or any(w < 0 for w in tw):
            raise ValueError(f"L_RS task weights: expected {len(sizes)} non-negative weights, got {task_weights}")
        total = sum(w for w, n in zip(tw, counts) if n) or 1.0
        return ReplayRows(
            sizes=tuple(sizes), rows=rows, present=present,
            J=max((w for w, n in zip(widths, counts) if n), default=0),
            tasks=torch.arange(len(sizes)).repeat_interleave(reps).to(dev),
            width=torch.tensor(widths).repeat_interleave(reps).to(dev),
            weight=torch.tensor([w / (n * total) if n else 0.0 for w, n in zip(tw, counts)]).repeat_interleave(reps).to(dev))

    def replay_loss(self, picks: "list[torch.Tensor | None] | ReplayRows | None" = None,
                    kind: str = "mse") -> torch.Tensor:
        """L_RS = E_(e, C_j) 1/2 ||C_n(e)_{1:j} - C_j(e)||^2 (kind "mse", the paper's), tasks
        weighted equally; `picks`: per stored task the rows of its memory to use (a mini-batch;
        empty: the task is left out), None for all of them, or those rows as `replay_rows` made
        them (once for every layer). Every stored task's rows go through the router in one call:
        the targets C_j are padded to the widest j and masked. kind "ce" (beyond the paper): the
        cross-entropy -sum_t C_j(e)_t log p(e)_t with p the dense softmax over every expert's
        logit, whose gradient (p - C_j) neither saturates nor skips experts outside the top-k."""
        if not self.memory or self.shared_expert:
            return self.base.weight.new_zeros(())
        x_all, d_all, t_all, _, ctx_all, _ = self._memory_cat()
        plan = picks if isinstance(picks, ReplayRows) else self.replay_rows(picks)
        if plan.sizes != tuple(self.memory_sizes()):
            raise ValueError(f"L_RS rows made for memories of {list(plan.sizes)} rows per task; "
                             f"this layer stores {self.memory_sizes()}")
        if not plan.present:
            return self.base.weight.new_zeros(())
        J, rows, dev = plan.J, plan.rows, x_all.device

        def take(t):
            return t if rows is None else t.index_select(0, rows)

        x, dyn = take(x_all).float(), None if d_all is None else take(d_all).float()  # (M, C_in), (M, C)
        ctx = None if ctx_all is None else ctx_all.index_select(0, plan.tasks).float()  # (M, D)
        target = take(t_all)[:, :J].float()  # (M, J), zero-padded past each row's j
        mask = torch.arange(J, device=dev)[None, :] < plan.width[:, None]  # (M, J): columns 1..j of a task-j row
        w = plan.weight  # (M,)
        zero = torch.zeros((), dtype=x.dtype, device=dev)
        if kind == "ce":
            logp = torch.log_softmax(self.router_logits(x, ctx), dim=-1)[:, :J]  # (M, J) of the dense softmax
            return (-torch.where(mask, target * logp, zero).sum(-1) * w).sum()
        if kind != "mse":
            raise ValueError(f"replay loss kind must be 'mse' or 'ce', got {kind!r}")
        c_now = self.coefficients(x, dyn, ctx)[:, :J]  # (M, J)
        err = torch.where(mask, c_now - target, zero)
        return (0.5 * (err ** 2).sum(-1) * w).sum()

    def _memory_cat(self) -> tuple:
        """The memory as one tensor per field, every task's rows in order: inputs (M, C_in),
        dynamics (M, C) or None, coefficients (M, J) zero-padded to the widest j, each task's j
        (list), its instruction (T, D) or None, and the tasks' row offsets (T + 1 ints). Rebuilt
        whenever an entry of `memory` or `memory_instruction` is not the one it was built from;
        then `memory`'s entries become views of it, so between rebuilds the memory is held once in
        RAM (during one, this layer's old copy and its new one)."""
        entries, langs = list(self.memory), list(self.memory_instruction)
        cached = getattr(self, "_replay_cat", None)
        if (cached is not None and len(cached[0]) == len(entries) and len(cached[1]) == len(langs)
                and all(a is b for a, b in zip(cached[0], entries)) and all(a is b for a, b in zip(cached[1], langs))):
            return cached[2]
        self._replay_cat = None  # (the old copy stays while the entries view it: this layer's ~2x at a rebuild)
        es, ds, cs = zip(*entries)
        J = max(c.shape[1] for c in cs)
        x = torch.cat(es)
        d = None if ds[0] is None else torch.cat(ds)
        t = torch.cat([torch.nn.functional.pad(c, (0, J - c.shape[1])) for c in cs])
        lang = [langs[i] if i < len(langs) else None for i in range(len(cs))]
        ctx = None if lang[0] is None else torch.stack(lang)
        offsets = [0]
        for e in es:
            offsets.append(offsets[-1] + e.shape[0])
        out = (x, d, t, [c.shape[1] for c in cs], ctx, offsets)
        # the same values as views (the entries' own tensors are then freed); the list is mutated
        # in place, so a caller holding `memory` sees the views too
        self.memory[:] = [(x[a:b], None if d is None else d[a:b], t[a:b, :c.shape[1]])
                          for a, b, c in zip(offsets, offsets[1:], cs)]
        self._replay_cat = (list(self.memory), langs, out)
        return out

    def clear_memory(self) -> None:
        """Forget every stored task's replay memory (and its concatenated copy)."""
        self.memory, self.memory_instruction, self._replay_cat = [], [], None

    def memory_mean(self) -> torch.Tensor | None:
        """The mean of the stored tasks' mean router inputs (C_in,), tasks weighted equally; or None."""
        if not self.memory:
            return None
        return torch.stack([e.float().mean(0) for e, _, _ in self.memory]).mean(0)

    def memory_sizes(self) -> list[int]:
        """Stored router inputs per task."""
        return [e.shape[0] for e, _, _ in self.memory]

    def router_parameters(self) -> list[nn.Parameter]:
        """What coefficient replay trains: the queries and, with top-any routing, the threshold."""
        ps = [p for p in (self.router, self.context_router) if p is not None]
        return ps + (list(self.threshold.parameters()) if self.threshold is not None else [])

    @torch.no_grad()
    def drift(self) -> list[tuple[float, float]]:
        """Per stored task j: the mean L2 distance between the router's current coefficients
        C(e)_{1:j} and the stored C_j(e) on its stored inputs e, and the fraction of those tokens
        whose own expert j is still among the active experts."""
        out = []
        for t, (e, d, c_old) in enumerate(self.memory):
            j = c_old.shape[1]
            c_now = self.coefficients(e.float(), _f32(d), self._memory_ctx(t, e.shape[0]))
            dist = (c_now[:, :j] - c_old.float()).norm(dim=-1).mean()
            out.append((float(dist), float((c_now[:, j - 1] > 0).float().mean())))
        return out

    @torch.no_grad()
    def routing_agreement(self) -> list[float]:
        """Per stored task: the fraction of its stored inputs whose set of active experts (top-k, or
        top-any's) is the stored one, with every expert learned since competing: what the policy
        executes depends on that set."""
        out = []
        for t, (e, d, c_old) in enumerate(self.memory):
            j = c_old.shape[1]
            now = self.coefficients(e.float(), _f32(d), self._memory_ctx(t, e.shape[0])).half() > 0  # (m, n), as stored (fp16)
            same = (now[:, :j] == (c_old > 0)).all(-1) & ~now[:, j:].any(-1)
            out.append(float(same.float().mean()))
        return out

    def memory_bytes(self) -> list[int]:
        """Per stored task: the bytes of its entries (inputs, dynamics, coefficients, instruction);
        the concatenated copy's zero padding of the coefficients is not counted."""
        lang = self.memory_instruction + [None] * (len(self.memory) - len(self.memory_instruction))
        return [sum(t.numel() * t.element_size() for t in (*entry, c) if t is not None)
                for entry, c in zip(self.memory, lang)]


class ReplayRows(NamedTuple):
    """One L_RS mini-batch (`LiMoEAM.replay_rows`): indices into the concatenated memory."""
    sizes: tuple  # rows stored per task, as the rows were made for
    rows: torch.Tensor | None  # (M,) the picked rows; None: every row
    present: int  # tasks with at least one row (each weighted 1 / present unless task weights say otherwise)
    J: int  # the widest stored coefficient vector among them
    tasks: torch.Tensor  # (M,) each row's stored task
    width: torch.Tensor  # (M,) each row's j (its task's number of experts when stored)
    weight: torch.Tensor  # (M,) its task's weight / (rows of its task x the present tasks' weights)


def _f32(t: torch.Tensor | None) -> torch.Tensor | None:
    return None if t is None else t.float()


@ADAPTERS.register("tasklora")
class TaskLoRA(ExpertBank):
    """TAIL: a task-specific LoRA per task, selected by the oracle task id `active`."""

    def __init__(self, base: nn.Linear, rank: int = 8):
        super().__init__(base, rank)
        self.active = 0

    def mix(self, xf: torch.Tensor, y: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        if not 0 <= self.active < self.n_experts:
            raise IndexError(f"TaskLoRA: task id {self.active} has no adapter ({self.n_experts} learned)")
        A, B = self.expert(self.active)
        return torch.addmm(y, xf @ A, B)
