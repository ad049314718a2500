"""Lifelong low-rank experts on a frozen linear layer.

`ExpertBank` holds the growing list of low-rank experts dE_j(x) = B_j A_j x of one linear layer
and computes W_pre x + sum_j C_j(x) dE_j(x) in two matmuls over the concatenated experts.
Subclasses only decide the coefficients C(x):

* `LiMoEAM` (paper Sec. III-B, Eq. 5): a router W = [q_1 ... q_n] grows by one query per task;
  C(x) = softmax(TopK(W^T x)). "TopK retains the top-k values, setting all others to zero": a
  zero logit would still receive softmax mass, so, as in standard top-k MoE, the others are set
  to -inf (weight exactly 0). With fewer than k experts, all are used. Coefficient replay (Eq. 6)
  keeps (router input, coefficients) samples per task and penalises the router's drift on them.
* `TaskLoRA` (TAIL): one adapter per task, C = one-hot of the task id given by an oracle.
"""
from __future__ import annotations

import math

import torch
import torch.nn as nn

from limode.moe.dymoes import lowrank_mix


class ExpertBank(nn.Module):
    def __init__(self, base: nn.Linear, rank: int = 8):
        super().__init__()
        self.base = base
        for p in self.base.parameters():
            p.requires_grad_(False)  # W_pre is frozen in stage 2
        self.rank = rank
        self.A = nn.ParameterList()
        self.B = nn.ParameterList()
        self._capture: int | None = None  # number of router inputs to sample on the next forward
        self.captured: torch.Tensor | None = None

    @property
    def n_experts(self) -> int:
        return len(self.A)

    def add_expert(self) -> None:
        """Freeze the experts learned so far and start a new trainable one."""
        for p in list(self.A) + list(self.B):
            p.requires_grad_(False)
        d_in, d_out = self.base.in_features, self.base.out_features
        ref = self.base.weight
        A = torch.empty(d_in, self.rank, device=ref.device, dtype=ref.dtype)
        nn.init.kaiming_uniform_(A.T, a=math.sqrt(5))
        self.A.append(nn.Parameter(A))
        self.B.append(nn.Parameter(torch.zeros(self.rank, d_out, device=ref.device, dtype=ref.dtype)))

    def coefficients(self, x: torch.Tensor) -> torch.Tensor:  # (N, C_in) -> (N, n_experts)
        raise NotImplementedError

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.base(x)
        if self.n_experts == 0:
            return y
        shape = x.shape
        xf = x.reshape(-1, shape[-1])  # (N, C_in)
        if self._capture:
            idx = torch.randperm(xf.shape[0], device=xf.device)[: self._capture]
            self.captured = xf[idx].detach()
        C = self.coefficients(xf)  # (N, n)
        A = torch.cat(list(self.A), dim=1)  # (C_in, n*r)
        B = torch.cat(list(self.B), dim=0)  # (n*r, C_out)
        idx = torch.arange(C.shape[1], device=x.device).repeat_interleave(self.rank)
        delta = lowrank_mix(xf, A, B, C, idx)
        return y + delta.reshape(*shape[:-1], -1)


class LiMoEAM(ExpertBank):
    """Mixture of lifelong experts with a growing router and coefficient replay."""

    def __init__(self, base: nn.Linear, rank: int = 8, top_k: int = 2, frozen_router: bool = False,
                 shared_expert: bool = False):
        super().__init__(base, rank)
        self.top_k = top_k
        self.frozen_router = frozen_router
        self.shared_expert = shared_expert
        self.queries = nn.ParameterList()  # q_j, each (C_in,)
        # replay memory M: per task j, router inputs e (m, C_in) and coefficients C_j(e) (m, j), fp16
        self.memory: list[tuple[torch.Tensor, torch.Tensor]] = []

    def add_expert(self) -> None:
        if self.shared_expert and self.n_experts == 1:
            return  # ablation: one expert keeps training across all tasks
        super().add_expert()
        q = torch.randn(self.base.in_features, device=self.base.weight.device) / math.sqrt(self.base.in_features)
        self.queries.append(nn.Parameter(q, requires_grad=not self.frozen_router))

    def router_logits(self, x: torch.Tensor) -> torch.Tensor:
        W = torch.stack(list(self.queries), dim=1)  # (C_in, n)
        return x @ W  # (N, n)

    def coefficients(self, x: torch.Tensor) -> torch.Tensor:
        if self.shared_expert:
            return x.new_ones(x.shape[0], 1)
        logits = self.router_logits(x)  # (N, n)
        k = min(self.top_k, logits.shape[1])
        if k < logits.shape[1]:
            kth = logits.topk(k, dim=-1).values[:, -1:]  # (N, 1)
            logits = logits.masked_fill(logits < kth, float("-inf"))
        return torch.softmax(logits, dim=-1)

    # ------------------------------------------------------------ coefficient replay
    @torch.no_grad()
    def remember(self, e: torch.Tensor) -> None:
        """Store router inputs e (m, C_in) of the task just learned with their coefficients."""
        self.memory.append((e.half(), self.coefficients(e.float()).half()))

    def replay_loss(self) -> torch.Tensor:
        """L_RS = E_(e, C_j) 1/2 ||C_n(e)_{1:j} - C_j(e)||^2, tasks weighted equally."""
        if not self.memory or self.shared_expert:
            return self.base.weight.new_zeros(())
        losses = []
        for e, c_old in self.memory:
            j = c_old.shape[1]
            c_now = self.coefficients(e.float())[:, :j]  # (m, j)
            losses.append(0.5 * ((c_now - c_old.float()) ** 2).sum(-1).mean())
        return torch.stack(losses).mean()

    def memory_bytes(self) -> list[int]:
        return [e.numel() * e.element_size() + c.numel() * c.element_size() for e, c in self.memory]


class TaskLoRA(ExpertBank):
    """TAIL: a task-specific LoRA per task, selected by the oracle task id `active`."""

    def __init__(self, base: nn.Linear, rank: int = 8):
        super().__init__(base, rank)
        self.active = 0

    def coefficients(self, x: torch.Tensor) -> torch.Tensor:
        if not 0 <= self.active < self.n_experts:
            raise IndexError(f"TaskLoRA: task id {self.active} has no adapter ({self.n_experts} learned)")
        c = x.new_zeros(x.shape[0], self.n_experts)
        c[:, self.active] = 1.0
        return c
