"""Mixture-of-experts layers, usable as drop-in layers in other backbones.

* `DyMoES(dim, hidden, cfg)`: replaces a transformer FFN; forward(x, dyn); cfg a `DyMoESConfig`
  (defined here; `limode.config` re-uses it). The package imports nothing else of limode's.
* `LiMoEAM(linear, rank, top_k)`: wraps a frozen nn.Linear with lifelong experts and a router.
* `TaskLoRA(linear, rank)`: TAIL's per-task LoRA on the same bank.
* `attach(module, factory, targets)`: swap the named linears under a module for banks.
"""
from __future__ import annotations

import torch.nn as nn

from limode.moe.dymoes import FFN, DyMoES, DyMoESConfig, lowrank_mix
from limode.moe.limoeam import ExpertBank, LiMoEAM, TaskLoRA

__all__ = ["DyMoES", "DyMoESConfig", "LiMoEAM", "TaskLoRA", "ExpertBank", "FFN", "lowrank_mix", "attach", "attach_scoped",
           "attach_adapters", "banks"]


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


def attach_scoped(policy: nn.Module, factory, scopes, targets) -> list[ExpertBank]:
    """`attach` inside each named sub-module of `policy` ("encoders", "transformer", "head");
    the small GMM head has every linear adapted. A CLIP tower gets adapters in its last
    `policy.cfg.clip_blocks_adapted` layers only (TAIL's placement), under the same target names."""
    from limode.policy.clip import CLIP_TARGETS, CLIPEncoder

    made = []
    for scope in scopes:
        root = getattr(policy, scope)
        if scope == "head":
            made += attach(root, factory, None)
            continue
        clips = [m for m in root.modules() if isinstance(m, CLIPEncoder)]
        made += attach(root, factory, targets, skip=[c.vision for c in clips])
        names = tuple(n for n, t in CLIP_TARGETS.items() if t in targets)
        for c in clips:
            for layer in c.adapted_layers(policy.cfg.clip_blocks_adapted):
                made += attach(layer, factory, names)
    return made


def attach_adapters(policy: nn.Module, kind: str, e) -> list[ExpertBank]:
    """Stage-2 adapters on the linears `e` (a LifelongExpertConfig) scopes: "limoeam" (LiMoDE's
    lifelong experts + router) or "tasklora" (TAIL). Learners and checkpoint loading both use it,
    so a reloaded policy has exactly the layers it was trained with."""
    if kind == "limoeam":
        attach_scoped(policy, lambda lin: LiMoEAM(lin, e.rank, e.top_k, e.frozen_router, e.shared_expert),
                      e.scopes, e.targets)
        return banks(policy, LiMoEAM)
    if kind == "tasklora":
        attach_scoped(policy, lambda lin: TaskLoRA(lin, e.rank), e.scopes, e.targets)
        return banks(policy, TaskLoRA)
    raise ValueError(f"unknown adapter kind {kind!r} (expected limoeam or tasklora)")


def banks(root: nn.Module, kind=ExpertBank) -> list:
    return [m for m in root.modules() if isinstance(m, kind)]
