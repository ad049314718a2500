"""Mixture-of-experts layers, usable as drop-in layers in other backbones.

* `DyMoES(dim, hidden, cfg)`: replaces a transformer FFN; forward(x, dyn).
* `LiMoEAM(linear, rank, top_k)`: wraps a frozen nn.Linear with lifelong experts and a router.
* `TaskLoRA(linear, rank)`: TAIL's per-task LoRA on the same bank.
* `attach(module, factory, targets)`: swap the named linears of a module's transformer blocks.
"""
from __future__ import annotations

import torch.nn as nn

from limode.moe.dymoes import FFN, DyMoES, lowrank_mix
from limode.moe.limoeam import ExpertBank, LiMoEAM, TaskLoRA

__all__ = ["DyMoES", "LiMoEAM", "TaskLoRA", "ExpertBank", "FFN", "lowrank_mix", "attach", "banks"]


def attach(root: nn.Module, factory, targets=("qkv", "proj", "fc1", "fc2")) -> list[ExpertBank]:
    """Replace every nn.Linear named in `targets` under `root` by factory(linear); returns the banks."""
    made = []
    for parent in list(root.modules()):
        for name, child in list(parent.named_children()):
            if name in targets and isinstance(child, nn.Linear):
                bank = factory(child)
                setattr(parent, name, bank)
                made.append(bank)
    return made


def banks(root: nn.Module, kind=ExpertBank) -> list:
    return [m for m in root.modules() if isinstance(m, kind)]
