"""Mixture-of-experts layers, usable as drop-in layers in other backbones.

* `DyMoES(dim, hidden, cfg)`: replaces a transformer FFN; forward(x, dyn).
* `LiMoEAM(linear, rank, top_k)`: wraps a frozen nn.Linear with lifelong experts and a router.
* `TaskLoRA(linear, rank)`: TAIL's per-task LoRA on the same bank.
* `attach(module, factory, targets)`: swap the named linears under a module for banks.
"""
from __future__ import annotations

import torch.nn as nn

from limode.moe.dymoes import FFN, DyMoES, lowrank_mix
from limode.moe.limoeam import ExpertBank, LiMoEAM, TaskLoRA

__all__ = ["DyMoES", "LiMoEAM", "TaskLoRA", "ExpertBank", "FFN", "lowrank_mix", "attach", "attach_scoped", "banks"]


def attach(root: nn.Module, factory, targets=("qkv", "proj", "fc1", "fc2")) -> list[ExpertBank]:
    """Replace every nn.Linear named in `targets` (None: every nn.Linear) under `root` by
    factory(linear); returns the banks."""
    made = []
    for parent in list(root.modules()):
        if isinstance(parent, ExpertBank):
            continue
        for name, child in list(parent.named_children()):
            if (targets is None or name in targets) and isinstance(child, nn.Linear):
                bank = factory(child)
                setattr(parent, name, bank)
                made.append(bank)
    return made


def attach_scoped(policy: nn.Module, factory, scopes, targets) -> list[ExpertBank]:
    """`attach` inside each named sub-module of `policy` ("encoders", "transformer", "head");
    the small GMM head has every linear adapted."""
    return [b for scope in scopes for b in attach(getattr(policy, scope), factory, None if scope == "head" else targets)]


def banks(root: nn.Module, kind=ExpertBank) -> list:
    return [m for m in root.modules() if isinstance(m, kind)]
