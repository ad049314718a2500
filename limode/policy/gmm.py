"""GMM action head (LIBERO/TAIL): tanh-squashed means, softplus scales, NLL training."""
from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from limode.moe.routing import RoutingInputs, routed


class GMMHead(nn.Module):
    """Maps a token (.., C) to a mixture of `modes` diagonal Gaussians over actions (.., A)."""

    def __init__(self, dim: int, action_dim: int, modes: int = 5, min_std: float = 1e-4, hidden: int = 256):
        super().__init__()
        self.modes, self.action_dim, self.min_std = modes, action_dim, min_std
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU())
        self.mean = nn.Linear(hidden, modes * action_dim)
        self.scale = nn.Linear(hidden, modes * action_dim)
        self.logit = nn.Linear(hidden, modes)

    def forward(self, h: torch.Tensor, routing: RoutingInputs | None = None):
        """Returns means, stds (.., M, A) and mixture logits (.., M); `routing` goes to adapted
        linears (LiMoEAM)."""
        z = h
        for layer in self.net:  # (Linear, ReLU) x 2, each linear perhaps adapted
            z = routed(layer, z, routing)
        shape = h.shape[:-1] + (self.modes, self.action_dim)
        means = torch.tanh(routed(self.mean, z, routing)).reshape(shape)
        stds = (F.softplus(routed(self.scale, z, routing)) + self.min_std).reshape(shape)
        return means, stds, routed(self.logit, z, routing)

    @staticmethod
    def log_prob(means, stds, logits, a: torch.Tensor) -> torch.Tensor:
        """log p(a) of the mixture; a (.., A) -> (..)."""
        a = a.unsqueeze(-2)  # (.., 1, A)
        comp = (-0.5 * ((a - means) / stds) ** 2 - stds.log() - 0.5 * math.log(2 * math.pi)).sum(-1)  # (.., M)
        return torch.logsumexp(comp + torch.log_softmax(logits, -1), dim=-1)

    @staticmethod
    def mode_action(means, stds, logits) -> torch.Tensor:
        """The mean of the component with the largest weight (executed at inference)."""
        idx = logits.argmax(-1, keepdim=True)  # (.., 1)
        return torch.gather(means, -2, idx.unsqueeze(-1).expand(*idx.shape, means.shape[-1])).squeeze(-2)
