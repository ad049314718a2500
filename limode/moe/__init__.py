"""Mixture-of-experts layers, usable as drop-in layers in other backbones.

* `DyMoES(dim, hidden, cfg)`: replaces a transformer FFN; forward(x, dyn); cfg a `DyMoESConfig`
  (defined here; `limode.sections` re-uses it).
* `LiMoEAM(linear, rank, top_k)`: wraps a frozen nn.Linear with lifelong experts and a router;
  forward(x, routing) with `RoutingInputs` (dynamics for top-any routing, instructions for
  `context_dim`); `routed(linear, x, routing)` calls a linear that may have been swapped.
* `TaskLoRA(linear, rank)`: TAIL's per-task LoRA on the same bank.
* `attach(module, factory, targets)`: swap the named linears under a module for banks.
* `ADAPTERS`: the stage-2 adapter kinds by name (where they go on limode's policy, and how a
  checkpoint rebuilds them, is `limode.policy.adapters`).

The package imports nothing of limode's but `limode.moe` and the leaf modules `limode.typed` and
`limode.registry` (a test checks it).
"""
from __future__ import annotations

import torch.nn as nn

from limode.moe.dymoes import FFN, DyMoES, DyMoESConfig, lowrank_mix
from limode.moe.limoeam import ADAPTERS, ExpertBank, LiMoEAM, TaskLoRA, memory_left_out
from limode.moe.routing import RoutingInputs, bound_routing, routed

__all__ = ["DyMoES", "DyMoESConfig", "LiMoEAM", "TaskLoRA", "ExpertBank", "FFN", "lowrank_mix", "attach", "ADAPTERS",
           "banks", "RoutingInputs", "routed", "bound_routing", "memory_left_out"]

def attach(root: nn.Module, factory, targets=("qkv", "proj", "fc1", "fc2"), skip=()) -> list[ExpertBank]:
    """Replace every nn.Linear named in `targets` (None: every nn.Linear) under `root` by
    factory(linear), leaving the sub-trees in `skip` alone; returns the banks."""
    skipped = {id(m) for s in skip for m in s.modules()}
    made = []
    for parent in list(root.modules()):
        if isinstance(parent, ExpertBank) or id(parent) in skipped:
            continue
        for name, child in list(parent.named_children()):
            if (targets is None or name in targets) and isinstance(child, nn.Linear):
                bank = factory(child)
                setattr(parent, name, bank)
                made.append(bank)
    return made


def banks(root: nn.Module, kind=ExpertBank) -> list:
    return [m for m in root.modules() if isinstance(m, kind)]
