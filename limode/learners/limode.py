"""LiMoDE stage 2: LiMoEAM on the frozen DyMoES backbone, with coefficient replay.

Per task: every adapted linear gets a new expert and router query (earlier experts frozen, router
queries trainable unless `frozen_router`); the loss is L_BC + w * sum_layers L_RS. After the task
(best checkpoint restored) a sample of router inputs per layer is stored with its coefficients,
then `replay_epochs` router-only passes minimise L_RS over the whole memory.
"""
from __future__ import annotations

import torch

from limode.learners import register
from limode.learners.base import Learner
from limode.moe import LiMoEAM, attach_adapters


@register("limode")
class LiMoDE(Learner):
    name = "limode"
    backbone = "dymoes"

    def __init__(self, policy, cfg):
        super().__init__(policy, cfg)
        e = cfg.experts
        for p in policy.parameters():
            p.requires_grad_(False)  # all stage-1 weights, DyMoES included, stay frozen
        self.banks: list[LiMoEAM] = attach_adapters(policy, "limoeam", e)

    def start_task(self, k, data=None):
        for b in self.banks:
            b.add_expert()
        self.task = k
        if data is not None and self.cfg.experts.query_init == "task" and self.banks[0].n_experts > 1:
            # the new experts are zero maps, so this forward sees exactly the router inputs of the old model
            for b, e in zip(self.banks, self._capture(data)):
                b.init_query_from(e)
        super().start_task(k, data)

    def replay_loss(self) -> torch.Tensor:
        return torch.stack([b.replay_loss() for b in self.banks]).sum()

    def loss(self, batch):
        loss, info = self.policy(batch)
        if self.cfg.experts.replay and self.banks[0].memory:
            rs = self.replay_loss()
            info["l_rs"] = float(rs.detach())
            loss = loss + self.cfg.experts.replay_weight * rs
        return loss, info

    @torch.no_grad()
    def _capture(self, data) -> list[torch.Tensor]:
        """Router inputs (m, C_in) of every layer, sampled from a batch of this task's windows."""
        m = self.cfg.experts.replay_tokens
        rng = torch.Generator().manual_seed(1000 + self.task)
        idx = torch.randperm(len(data), generator=rng)[: max(1, min(len(data), 4 * m // self.policy.cfg.history + 1))]
        for b in self.banks:
            b._capture = m
        self.policy.eval()
        self.policy(data.batch(idx.numpy()))
        out = []
        for b in self.banks:
            b._capture = None
            out.append(b.captured)
            b.captured = None
        return out

    def end_task(self, k, data):
        e = self.cfg.experts
        if not e.replay or e.shared_expert:
            return
        for b, inputs in zip(self.banks, self._capture(data)):
            b.remember(inputs)
        routers = [b.router for b in self.banks if b.router is not None and b.router.requires_grad]
        if not routers or e.replay_epochs <= 0:
            return
        opt = torch.optim.AdamW(routers, lr=self.train_cfg.lr, weight_decay=0.0)
        for _ in range(e.replay_epochs):  # one replay epoch = one full pass (one batch) over the memory
            loss = self.replay_loss()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()

    def trainable_params(self):
        """All lifelong experts (every task's) and the router queries."""
        per_expert = sum(b.A_new.numel() + b.B_new.numel() for b in self.banks)
        return per_expert * self.banks[0].n_experts + sum(b.router.numel() for b in self.banks if b.router is not None)

    def replay_bytes_per_task(self):
        per_layer = [b.memory_bytes() for b in self.banks]
        return [sum(layer[j] for layer in per_layer) for j in range(len(per_layer[0]))] if per_layer else []

    def adapter_spec(self):
        e = self.cfg.experts
        return {"kind": "limoeam", "n_experts": self.banks[0].n_experts, "rank": e.rank, "top_k": e.top_k,
                "shared_expert": e.shared_expert, "scopes": list(e.scopes), "targets": list(e.targets)}
