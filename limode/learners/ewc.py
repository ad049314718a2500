"""EWC (Kirkpatrick et al., 2017) in its online form (Schwarz et al., 2018), LIBERO's baseline.

After each task the diagonal empirical Fisher of the BC loss is estimated on that task's windows
(mean over batches of the squared batch gradient) and folded into a running importance,
F <- gamma * F + F_task, and the weights are kept as the anchor theta*. Every later step adds
lambda * sum_i F_i (theta_i - theta*_i)^2 to the loss (LIBERO's form: the 1/2 of the paper folds
into lambda). Defaults are LIBERO's: lambda 5e4, gamma 0.9. All weights stay trainable.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from limode.learners import register
from limode.learners.base import Learner
from limode.typed import at_least, Typed
from limode.utils import to_device


@dataclass
class EWCConfig(Typed):
    """EWC's settings (run config section `ewc`).

    Fields:
        weight: lambda, the strength of the quadratic penalty (LIBERO: 5e4).
        gamma: decay of the earlier tasks' importance in the running Fisher (LIBERO: 0.9).
        fisher_batches: batches of the finished task the Fisher is estimated on (at most one epoch).
    """

    weight: float = 5e4
    gamma: float = 0.9
    fisher_batches: int = 50

    def validate(self):
        at_least(self, "weight", 0)
        at_least(self, "fisher_batches", 1)
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"EWCConfig.gamma must be in [0, 1], got {self.gamma}")


@register("ewc")
class EWC(Learner):
    name = "ewc"
    Config = EWCConfig

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)
        self.fisher: dict[str, torch.Tensor] = {}  # running importance F per parameter
        self.anchor: dict[str, torch.Tensor] = {}  # theta* after the last finished task

    def penalty(self) -> torch.Tensor:
        """lambda * sum F (theta - theta*)^2 over every parameter (0 before the first task ends)."""
        total = torch.zeros(())
        for n, p in self.policy.named_parameters():
            if n in self.fisher:
                total = total + (self.fisher[n] * (p - self.anchor[n]) ** 2).sum()
        return self.config.weight * total

    def loss(self, batch):
        loss, info = self.policy(batch)
        if self.fisher:
            pen = self.penalty()
            info["ewc"] = float(pen.detach())
            loss = loss + pen
        return loss, info

    def estimate_fisher(self, data) -> dict[str, torch.Tensor]:
        """Diagonal empirical Fisher of the BC loss on `data`: the mean squared batch gradient."""
        params = {n: p for n, p in self.policy.named_parameters() if p.requires_grad}
        fisher = {n: torch.zeros_like(p) for n, p in params.items()}
        rng = np.random.default_rng(2000 + self.task)  # its own stream: the run's batches are not consumed
        was_training = self.policy.training
        self.policy.train()
        n = 0
        for batch in data.epoch(self.train_cfg.batch_size, rng, self.config.fisher_batches):
            self.policy.zero_grad(set_to_none=True)
            nll, _ = self.policy(to_device(batch, self.device))
            nll.backward()
            for name, p in params.items():
                if p.grad is not None:
                    fisher[name] += p.grad.detach() ** 2
            n += 1
        self.policy.zero_grad(set_to_none=True)
        self.policy.train(was_training)
        return {name: f / max(1, n) for name, f in fisher.items()}

    def end_task(self, k, data):
        new = self.estimate_fisher(data)
        g = self.config.gamma
        self.fisher = {n: (g * self.fisher[n] + f) if n in self.fisher else f for n, f in new.items()}
        self.anchor = {n: p.detach().clone() for n, p in self.policy.named_parameters() if n in self.fisher}

    def state_dict(self):
        return {**super().state_dict(), "fisher": dict(self.fisher), "anchor": dict(self.anchor)}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.fisher, self.anchor = dict(state["fisher"]), dict(state["anchor"])
