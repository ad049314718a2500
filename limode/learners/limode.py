"""LiMoDE stage 2: LiMoEAM on the frozen DyMoES backbone, with coefficient replay.

Per task: every adapted linear gets a new expert and router query (earlier experts frozen, router
queries trainable unless `frozen_router`); the loss is L_BC + w * sum_layers L_RS. After the task
(best checkpoint restored) a sample of router inputs per layer is stored with its coefficients.

How the coefficient replay is scheduled (our reading of the paper). Sec. III-B: "We store their
coefficients for supervision during learning the n-th new task", and the replay strategy avoids
"replay-time forward passes through the full policy": L_RS is a term of the adaptation loss,
computed on the stored router inputs. Implementation details: "We perform expert coefficient
replay for 10 epochs after each task", with 10 training epochs per task; Tab. 5 reports the
replay epochs as 0 %, 10 % and 100 %, and its 100 % column is the main result. So the replay
epochs are the epochs of the following tasks' training that carry L_RS (10 of 10 = 100 %), not a
separate router-only phase: `replay_epochs` = how many of each task's first epochs include L_RS
(capped at the epochs per task). An earlier version of this file ran router-only replay steps
after each task instead; they moved the router that the task had just been selected with, and
changed its success after selection (measured: the closing note of issue 9).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from limode.learners import register
from limode.learners.base import Learner
from limode.moe import LiMoEAM, attach_adapters, check_placement
from limode.moe.limoeam import dynamics_rows
from limode.typed import _at_least, _check_choice, _Typed


@dataclass
class LiMoDEConfig(_Typed):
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
            the top-k on most of its tokens; see LiMoEAM.init_query_from) or "random" (the paper
            does not say how q_n is initialised).
        replay: coefficient replay (L_RS) on or off.
        replay_tokens: router inputs stored per layer per task for coefficient replay.
        replay_weight: weight of L_RS.
        replay_epochs: how many of each task's first training epochs carry L_RS on the stored
            coefficients of the earlier tasks (paper: "replay for 10 epochs after each task" with
            10 epochs per task, Tab. 5's 100 %; capped at the epochs per task; 0 = no replay).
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
    replay_tokens: int = 256
    replay_weight: float = 1.0
    replay_epochs: int = 10
    scopes: tuple[str, ...] = ("encoders", "transformer", "head")
    targets: tuple[str, ...] = ("qkv", "proj", "fc1", "fc2", "out")

    def validate(self):
        for name in ("rank", "top_k", "replay_tokens"):
            _at_least(self, name, 1)
        _at_least(self, "replay_weight", 0)
        _at_least(self, "replay_epochs", 0)
        _check_choice("LiMoDEConfig.query_init", self.query_init, ("task", "random"))
        _check_choice("LiMoDEConfig.routing", self.routing, ("top_k", "top_any"))
        check_placement(type(self).__name__, self.scopes, self.targets)


@register("limode")
class LiMoDE(Learner):
    name = "limode"
    backbone = "dymoes"
    Config = LiMoDEConfig

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)
        e = self.config
        for p in policy.parameters():
            p.requires_grad_(False)  # all stage-1 weights, DyMoES included, stay frozen
        self.banks: list[LiMoEAM] = attach_adapters(policy, "limoeam", e.scopes, e.targets, rank=e.rank,
                                                    top_k=e.top_k, frozen_router=e.frozen_router,
                                                    shared_expert=e.shared_expert, routing=e.routing,
                                                    dyn_dim=policy.cfg.embed_dim)
        self.epoch = 0

    def start_task(self, k, data=None):
        self.task, self.epoch = k, 0
        init = data is not None and self.config.query_init == "task" and self.banks[0].n_experts > 0
        # the new task's router inputs under the model learned so far, before its query exists
        inputs = self.router_inputs(data) if init else None
        for b in self.banks:
            b.add_expert()
        if inputs is not None:
            for b, (x, _) in zip(self.banks, inputs):
                b.init_query_from(x)
        super().start_task(k, data)

    def start_epoch(self, epoch):
        self.epoch = epoch

    def replay_active(self) -> bool:
        e = self.config
        return e.replay and bool(self.banks[0].memory) and self.epoch <= e.replay_epochs

    def replay_loss(self) -> torch.Tensor:
        return torch.stack([b.replay_loss() for b in self.banks]).sum()

    def loss(self, batch):
        loss, info = self.policy(batch)
        if self.replay_active():
            rs = self.replay_loss()
            info["l_rs"] = float(rs.detach())
            loss = loss + self.config.replay_weight * rs
        return loss, info

    @torch.no_grad()
    def router_inputs(self, data) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
        """Router inputs (m, C_in) of every layer, sampled from a batch of this task's windows, with
        their tokens' dynamics (m, C) for top-any layers that route on them (else None)."""
        m = self.config.replay_tokens
        rng = torch.Generator().manual_seed(1000 + self.task)
        idx = torch.randperm(len(data), generator=rng)[: max(1, min(len(data), 4 * m // self.policy.cfg.history + 1))]
        seen: dict[int, tuple] = {}  # keyed by layer: forward order need not be module order

        def keep(mod, args):
            if id(mod) in seen:
                raise RuntimeError("a LiMoEAM layer ran twice in one forward: its router inputs are ambiguous")
            x = args[0].reshape(-1, args[0].shape[-1])
            seen[id(mod)] = (x, dynamics_rows(x.shape[0]) if mod.routing == "top_any" else None)

        hooks = [b.register_forward_pre_hook(keep) for b in self.banks]
        was_training = self.policy.training
        self.policy.eval()
        try:
            self.policy(data.batch(idx.numpy()), all_tokens=True)  # every token's router input
        finally:
            for h in hooks:
                h.remove()
            self.policy.train(was_training)
        if len(seen) != len(self.banks):
            raise RuntimeError(f"expected one input per LiMoEAM layer, saw {len(seen)} for {len(self.banks)}")
        out = []
        for b in self.banks:
            x, d = seen[id(b)]
            pick = torch.randperm(x.shape[0], generator=rng)[:m]
            out.append((x[pick].clone(), None if d is None else d[pick].clone()))
        return out

    def end_task(self, k, data):
        e = self.config
        if not e.replay or e.shared_expert:
            return
        for b, (inputs, dyn) in zip(self.banks, self.router_inputs(data)):
            b.remember(inputs, dyn)

    def router_drift(self):
        """Per stored task j (all tasks so far): the L2 distance between the stored coefficients and
        the router's current ones on the stored inputs, per layer and its mean over layers, and the
        fraction of those tokens whose own expert j is still in the top-k (mean over layers)."""
        per_layer = [b.drift() for b in self.banks if b.memory]  # [layer][task] -> (dist, own)
        if not per_layer:
            return None
        n = len(per_layer[0])
        return {"coef_dist": [float(np.mean([layer[j][0] for layer in per_layer])) for j in range(n)],
                "own_in_topk": [float(np.mean([layer[j][1] for layer in per_layer])) for j in range(n)],
                "coef_dist_per_layer": [[round(layer[j][0], 5) for layer in per_layer] for j in range(n)]}

    def trainable_params(self):
        """All lifelong experts (every task's) and the router queries."""
        per_expert = sum(b.A_new.numel() + b.B_new.numel() for b in self.banks)
        routers = sum(b.router.numel() for b in self.banks if b.router is not None)
        thresholds = sum(p.numel() for b in self.banks if b.threshold is not None for p in b.threshold.parameters())
        return per_expert * self.banks[0].n_experts + routers + thresholds

    def replay_bytes_per_task(self):
        per_layer = [b.memory_bytes() for b in self.banks]
        return [sum(layer[j] for layer in per_layer) for j in range(len(per_layer[0]))] if per_layer else []
