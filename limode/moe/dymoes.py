"""DyMoES: Dynamic Mixture of Experts Structure (paper Sec. III-A, Eq. 3).

    DyMoES(x) = E_B(x) + sum_{i: g_i(x) > 0} a_i(x) * dE_{r_i}(x)

E_B is the shared base expert (the block's FFN), dE_{r_i}(x) = B_i A_i x are low-rank experts of
heterogeneous ranks r_i. The router scores s = cos(x, W_router) and the visual-dynamics threshold
M = MLP(f_o - f_{o-T}) give the activation g = sign(sigma(s) - (1 - sigma(M))) ("top-any": any
number K in [0, N_E] of experts per token).

Our exact reading of the paper (the paper leaves three things open):
* a_i = Softmax(g_i) over the active set. g is +1 on every active expert, so in the forward pass
  a_i = 1/K for the K active experts (the softmax of equal logits). We keep this literal reading
  rather than substituting the scores s: the paper writes the softmax of g, not of s.
* The straight-through rule "copy the gradient of g to sigma(s) - (1 - sigma(M))" is applied as
  g = h + (sign(h) - h).detach() with h the pre-sign score; the expert weight is then
  w_i = (1 + g_i) / 2 / max(K, 1), which equals a_i on active experts and 0 on inactive ones in
  the forward pass, while every expert passes d(loss)/d(w_i) back to h, hence to W_router and to
  the threshold MLP. K is a count and carries no gradient. All experts are computed anyway (see
  below), so inactive experts' gradients cost nothing extra.
* M is one scalar per token (the threshold of the token's timestep, shared by its experts):
  "a larger learned temporal-difference score decreases *the* activation threshold".
* f_{o-T}: the token's timestep is compared with the oldest frame of the history window
  (window length T); for the newest step, which is the executed action, that is the full window.

Experts are evaluated without a loop over experts: one concatenated A of shape (C, sum r) and B
of shape (sum r, C); the per-expert weight is broadcast onto its rank slice. A layer therefore
costs the same two thin matmuls whatever K is.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from limode.moe.routing import routed
from limode.typed import at_least, check_choice, positive, Typed


@dataclass
class DyMoESConfig(Typed):
    """Dynamic Mixture of Experts Structure (paper Sec. III-A).

    Fields:
        ranks: ranks r_i of the low-rank experts (paper: 2^{i+1} = 4, 8, 16, 32). Homogeneous-rank
            ablations: (8, 8, 8, 8) or (16, 16, 16, 16).
        routing: "top_any" (paper: sign(sigma(s) - (1 - sigma(M))), straight-through), "top_k"
            (fixed top-k ablation) or "gumbel" (Gumbel-sigmoid ablation).
        top_k: k for routing="top_k".
        threshold: "dynamics" (M = MLP(f_o - f_{o-T}), the paper) or "shared" (one learned
            constant M, the "Shared M" ablation).
        token_wise: False routes once per sequence (mean token): the "Shared MoE" ablation.
        rdr_weight: weight of the router-decorrelation regulariser (paper: plain sum, 1.0; 0 = off).
        gumbel_tau: temperature of the Gumbel-sigmoid ablation.
    """

    ranks: tuple[int, ...] = (4, 8, 16, 32)
    routing: str = "top_any"
    top_k: int = 2
    threshold: str = "dynamics"
    token_wise: bool = True
    rdr_weight: float = 1.0
    gumbel_tau: float = 1.0

    def validate(self):
        if not self.ranks or min(self.ranks) < 1:
            raise ValueError(f"DyMoESConfig.ranks must be positive ints, got {self.ranks}")
        check_choice("DyMoESConfig.routing", self.routing, ("top_any", "top_k", "gumbel"))
        check_choice("DyMoESConfig.threshold", self.threshold, ("dynamics", "shared"))
        if not 1 <= self.top_k <= len(self.ranks):
            raise ValueError(f"DyMoESConfig.top_k must be in [1, {len(self.ranks)}], got {self.top_k}")
        at_least(self, "rdr_weight", 0)
        positive(self, "gumbel_tau")


def lowrank_mix(x: torch.Tensor, A: torch.Tensor, B: torch.Tensor, weights: torch.Tensor,
                slice_index: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """sum_i weights_i * B_i A_i x for experts stored as concatenated rank slices (+ `add`).

    x: (N, C_in); A: (C_in, R) with R = sum of ranks; B: (R, C_out);
    weights: (N, E) per-expert coefficients; slice_index: (R,) long, expert id of each rank column;
    add: (N, C_out) or None, added in the last matmul (one op fewer than a separate add).
    """
    z = x @ A  # (N, R)
    z = z * weights.index_select(-1, slice_index)  # (N, R): each rank column scaled by its expert's weight
    return z @ B if add is None else torch.addmm(add, z, B)  # (N, C_out)


def grouped_lowrank_mix(x: torch.Tensor, A3: torch.Tensor, B3: torch.Tensor, weights: torch.Tensor,
                        add: torch.Tensor | None = None) -> torch.Tensor:
    """sum_j weights_j B_j A_j x (+ `add`) computed only where a token's weight is non-zero: the
    (token, expert) pairs, sorted by expert, go through two grouped matmuls, so the cost grows with
    the pairs (N k under top-k routing), not with the experts (N n). Equal to lowrank_mix in value
    and in the gradients of x, the weights' non-zero entries and A3, B3 (a zero weight's gradient,
    <dL/dy, dE_j(x)>, is not computed: a router whose zeros pass no gradient on, as top-k's and
    inference's, is served exactly).

    x: (N, C_in); A3: (n, C_in, r), B3: (n, r, C_out) contiguous; weights: (N, n); add: (N, C_out)."""
    e, tok = weights.T.nonzero(as_tuple=True)  # (M,) each, expert-major: the grouped layout
    return grouped_pairs_mix(x, A3, B3, tok, e, weights[tok, e], add)


def grouped_pairs_mix(x: torch.Tensor, A3: torch.Tensor, B3: torch.Tensor, tok: torch.Tensor, e: torch.Tensor,
                      w: torch.Tensor, add: torch.Tensor | None = None) -> torch.Tensor:
    """`grouped_lowrank_mix` given its pairs: token tok[m] takes expert e[m] with weight w[m] (M,
    each; e sorted, ascending). A router that picks each token's experts (top-k) hands its picks
    over without a dense (N, n) weight matrix to search."""
    base = x.new_zeros(x.shape[0], B3.shape[-1]) if add is None else add
    dev = x.device.type
    if torch.is_autocast_enabled(dev):  # grouped matmuls have no autocast rule: cast by hand
        dt = torch.get_autocast_dtype(dev)
        x, A3, B3, w = x.to(dt), A3.to(dt), B3.to(dt), w.to(dt)
    if e.numel() == 0:
        return base
    counts = torch.bincount(e, minlength=A3.shape[0])  # (n,)
    used = counts.nonzero().squeeze(1)  # (g,) experts some token picked: a matmul per group is the cost
    ends = counts.index_select(0, used).cumsum(0).to(torch.int32)  # (g,) end row of each group
    A3, B3 = A3.index_select(0, used), B3.index_select(0, used)  # (g, C_in, r), (g, r, C_out)
    z = torch._grouped_mm(x.index_select(0, tok), A3, offs=ends) * w.unsqueeze(-1)  # (M, r)
    ys = torch._grouped_mm(z, B3, offs=ends)  # (M, C_out)
    return base.index_add(0, tok, ys.to(base.dtype))


def softmax_rows(x: torch.Tensor) -> torch.Tensor:
    """torch.softmax(x, -1) for x (N, k) with few columns (routing coefficients), equal up to float
    rounding. The CPU kernel vectorises along the softmax dimension, so with k of 2-10 it runs
    nearly scalar; along dim 0 of the transpose it vectorises over the N tokens instead."""
    return torch.softmax(x.T, dim=0).T


class FFN(nn.Module):
    """The dense transformer FFN; also DyMoES's shared base expert E_B."""

    def __init__(self, dim: int, hidden: int, dropout: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor, dyn: torch.Tensor | None = None, routing=None) -> torch.Tensor:
        """x (..., C); `dyn` is unused (the signature of DyMoES's); `routing` (RoutingInputs) goes
        to the linears if they were swapped for expert banks."""
        return self.drop(routed(self.fc2, F.gelu(routed(self.fc1, x, routing)), routing))


class DyMoES(nn.Module):
    """Drop-in replacement for a transformer FFN.

    forward(x, dyn): x (B, L, C) tokens, dyn (B, L, C) visual temporal difference f_o - f_{o-T} of
    each token's timestep (None: zeros, i.e. no motion). Routing statistics of the last forward
    are kept in `self.last_stats` (K per token, threshold M, pre-sign scores) for tests and plots.
    """

    def __init__(self, dim: int, hidden: int, cfg: DyMoESConfig | None = None, dropout: float = 0.0):
        super().__init__()
        self.cfg = cfg = cfg or DyMoESConfig()
        self.base = FFN(dim, hidden, dropout)  # E_B
        self.n_experts = len(cfg.ranks)
        R = sum(cfg.ranks)
        self.A = nn.Parameter(torch.empty(dim, R))
        self.B = nn.Parameter(torch.zeros(R, dim))  # LoRA-style: experts start as zero maps
        nn.init.kaiming_uniform_(self.A.T, a=5 ** 0.5)
        self.register_buffer("slice_index", torch.repeat_interleave(
            torch.arange(self.n_experts), torch.tensor(cfg.ranks)), persistent=False)
        self.router = nn.Parameter(torch.randn(dim, self.n_experts) / dim ** 0.5)  # W_router (C, N_E)
        if cfg.threshold == "dynamics":
            self.threshold = nn.Sequential(nn.Linear(dim, dim), nn.GELU(), nn.Linear(dim, 1))
        else:  # "Shared M": one learned constant
            self.threshold_const = nn.Parameter(torch.zeros(1))
        self.last_stats: dict[str, torch.Tensor] = {}

    # ------------------------------------------------------------------ routing
    def _threshold(self, dyn: torch.Tensor) -> torch.Tensor:
        if self.cfg.threshold == "dynamics":
            return self.threshold(dyn)  # (N, 1)
        return self.threshold_const.expand(dyn.shape[0], 1)

    def route(self, x: torch.Tensor, dyn: torch.Tensor) -> torch.Tensor:
        """Per-expert weights (N, E) for tokens x (N, C) with dynamics features dyn (N, C)."""
        s = F.normalize(x, dim=-1) @ F.normalize(self.router, dim=0)  # (N, E) cosine scores
        M = self._threshold(dyn)  # (N, 1)
        h = torch.sigmoid(s) - (1.0 - torch.sigmoid(M))  # (N, E) pre-sign score
        routing = self.cfg.routing
        if routing == "top_any":
            g = h + (torch.sign(h) - h).detach()  # sign forward, identity backward (paper)
            m = (1.0 + g) / 2.0  # 0/1 activation with the straight-through gradient
        elif routing == "gumbel":
            logits = h * 8.0  # h lies in (-1, 1); scale to a useful logit range
            if self.training:
                u = torch.rand_like(logits).clamp_(1e-6, 1 - 1e-6)
                logits = logits + torch.log(u) - torch.log1p(-u)  # logistic = difference of Gumbels
            soft = torch.sigmoid(logits / self.cfg.gumbel_tau)
            m = soft + ((soft > 0.5).float() - soft).detach()
        else:  # "top_k": fixed number of experts, softmax over the selected scores
            idx = h.topk(self.cfg.top_k, dim=-1).indices
            mask = torch.zeros_like(h).scatter_(-1, idx, 1.0)
            w = softmax_rows(h.masked_fill(mask == 0, float("-inf")))
            self._stats(h, M, mask)
            return w
        K = m.detach().sum(-1, keepdim=True)  # (N, 1) number of active experts
        w = m / K.clamp(min=1.0)  # a_i = 1/K on the active set (softmax of equal g's)
        self._stats(h, M, m.detach())
        return w

    def _stats(self, h, M, mask):
        self.last_stats = {"K": mask.sum(-1), "M": M.detach().squeeze(-1), "scores": h.detach(),
                           "active": mask}

    # ------------------------------------------------------------------ forward
    def forward(self, x: torch.Tensor, dyn: torch.Tensor | None = None, routing=None) -> torch.Tensor:
        """`routing` (RoutingInputs) goes to E_B's linears if they were swapped for expert banks."""
        Bsz, L, C = x.shape
        if dyn is None:
            dyn = torch.zeros_like(x)
        xf, df = x.reshape(-1, C), dyn.reshape(-1, C)  # (N, C), N = B*L
        if self.cfg.token_wise:
            w = self.route(xf, df)  # (N, E)
        else:  # "Shared MoE": one combination per sequence, from the mean token
            w = self.route(x.mean(1), dyn.mean(1))  # (B, E)
            w = w.repeat_interleave(L, dim=0)  # (N, E)
        out = lowrank_mix(xf, self.A, self.B, w, self.slice_index, add=routed(self.base.fc2, F.gelu(routed(self.base.fc1, xf, routing)), routing))
        return self.base.drop(out).reshape(Bsz, L, C)

    def rdr_loss(self) -> torch.Tensor:
        """L_RDR = 1/2 ||W^T W - I||_F^2 on the gating network (paper Eq. 4)."""
        W = self.router
        eye = torch.eye(W.shape[1], device=W.device, dtype=W.dtype)
        return 0.5 * ((W.T @ W - eye) ** 2).sum()
