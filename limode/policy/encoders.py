"""Observation encoders to tokens, with FiLM conditioning on the language embedding."""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from limode.moe.routing import RoutingInputs, routed


class FiLM(nn.Module):
    """Feature-wise affine modulation: x * (1 + gamma(l)) + beta(l)."""

    def __init__(self, lang_dim: int, channels: int):
        super().__init__()
        self.proj = nn.Linear(lang_dim, 2 * channels)
        nn.init.zeros_(self.proj.weight)  # start as the identity map
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: torch.Tensor, lang: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        """x (N, ch, ...) channels-first, lang (N, D)."""
        gamma, beta = routed(self.proj, lang, routing).chunk(2, dim=-1)  # (N, ch) each
        view = gamma.shape + (1,) * (x.dim() - 2)
        return x * (1 + gamma.view(view)) + beta.view(view)


class StateEncoder(nn.Module):
    """MLP token for a state vector; FiLM on its hidden layer when `lang_dim` is given."""

    def __init__(self, in_dim: int, dim: int, lang_dim: int | None = None, hidden: int = 128):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.film = FiLM(lang_dim, hidden) if lang_dim else None
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor, lang: torch.Tensor | None = None,
                routing: RoutingInputs | None = None) -> torch.Tensor:
        """x (N, in_dim) -> (N, dim); `routing` goes to adapted linears (LiMoEAM)."""
        h = routed(self.fc1, x, routing)  # (N, hidden)
        if self.film is not None:
            h = self.film(h, lang, routing)
        return routed(self.fc2, F.gelu(h), routing)  # (N, dim)


class ConvEncoder(nn.Module):
    """Small CNN trained from scratch, FiLM after every conv block, spatial-softmax keypoints."""

    def __init__(self, dim: int, lang_dim: int, channels: tuple[int, ...] = (32, 64, 64, 64), keypoints: int = 32):
        super().__init__()
        convs, films, c_in = [], [], 3
        for c in channels:
            convs.append(nn.Conv2d(c_in, c, 3, stride=2, padding=1))
            films.append(FiLM(lang_dim, c))
            c_in = c
        self.convs, self.films = nn.ModuleList(convs), nn.ModuleList(films)
        self.kp = nn.Conv2d(c_in, keypoints, 1)
        self.feature_dim = 2 * keypoints  # the tower's output: keypoint coordinates
        self.out = nn.Linear(self.feature_dim, dim)

    def tower(self) -> list[nn.Module]:
        """Everything in front of the projection `out`: the convs, their FiLM layers, the keypoints."""
        return [self.convs, self.films, self.kp]

    def forward(self, img: torch.Tensor, lang: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        """img (N, H, W, 3) uint8 (robomimic/LIBERO layout), or the tower's features of those frames
        (N, feature_dim) float as `features` gives them -> (N, dim). `routing` goes to the adapted
        projection (the tower has no adapters)."""
        return routed(self.out, img if img.dim() == 2 else self.features(img, lang), routing)

    def features(self, img: torch.Tensor, lang: torch.Tensor) -> torch.Tensor:
        """The tower alone: img (N, H, W, 3) uint8, lang (N, D) -> keypoints (N, feature_dim)."""
        x = img.permute(0, 3, 1, 2).float() / 127.5 - 1.0  # (N, 3, H, W) in [-1, 1]
        for conv, film in zip(self.convs, self.films):
            x = F.gelu(film(conv(x), lang))
        k = self.kp(x)  # (N, K, h, w)
        N, K, h, w = k.shape
        att = torch.softmax(k.reshape(N, K, h * w), dim=-1)  # (N, K, hw)
        ys = torch.linspace(-1, 1, h, device=x.device).repeat_interleave(w)
        xs = torch.linspace(-1, 1, w, device=x.device).repeat(h)
        pts = torch.stack([att @ xs, att @ ys], dim=-1)  # (N, K, 2) expected keypoint positions
        return pts.reshape(N, 2 * K)
