"""Mixture-of-experts layers, usable as drop-in layers in other backbones.

* `DyMoES(dim, hidden, cfg)`: replaces a transformer FFN; forward(x, dyn); cfg a `DyMoESConfig`
  (defined here; `limode.config` re-uses it). The package imports nothing else of limode's.
* `LiMoEAM(linear, rank, top_k)`: wraps a frozen nn.Linear with lifelong experts and a router.
* `TaskLoRA(linear, rank)`: TAIL's per-task LoRA on the same bank.
* `attach(module, factory, targets)`: swap the named linears under a module for banks.
* `ADAPTERS` / `attach_adapters` / `adapter_spec` / `rebuild_adapters`: the stage-2 adapter kinds,
  attached by a learner and rebuilt from a checkpoint's spec by the same code.
"""
from __future__ import annotations

import torch.nn as nn

from limode.moe.dymoes import FFN, DyMoES, DyMoESConfig, lowrank_mix
from limode.moe.limoeam import ExpertBank, LiMoEAM, TaskLoRA

__all__ = ["DyMoES", "DyMoESConfig", "LiMoEAM", "TaskLoRA", "ExpertBank", "FFN", "lowrank_mix", "attach", "attach_scoped",
           "ADAPTERS", "SCOPES", "TARGETS", "check_placement", "attach_adapters", "adapter_spec", "rebuild_adapters", "needs_task_id", "select_task", "banks",
           "STRUCTURES"]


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


ADAPTERS: dict[str, type[ExpertBank]] = {"limoeam": LiMoEAM, "tasklora": TaskLoRA}
SCOPES = ("encoders", "transformer", "head")
TARGETS = ("qkv", "proj", "fc1", "fc2", "out")


def check_placement(owner: str, scopes, targets) -> None:
    """Adapter placement names: policy sub-modules in `scopes`, linear names in `targets`."""
    for what, given, known in (("scopes", scopes, SCOPES), ("targets", targets, TARGETS)):
        bad = set(given) - set(known)
        if bad:
            raise ValueError(f"{owner}.{what}: unknown {sorted(bad)}; expected {', '.join(known)}")


def attach_adapters(policy: nn.Module, kind: str, scopes, targets, **options) -> list[ExpertBank]:
    """Stage-2 adapters of `kind` (a key of ADAPTERS) on the linears `targets` inside `scopes`,
    each built as ADAPTERS[kind](linear, **options). The placement and options are kept on the
    policy, so `adapter_spec` writes them and `rebuild_adapters` makes the same layers again."""
    if kind not in ADAPTERS:
        raise ValueError(f"unknown adapter kind {kind!r} (expected one of {', '.join(ADAPTERS)})")
    cls = ADAPTERS[kind]
    attach_scoped(policy, lambda lin: cls(lin, **options), scopes, targets)
    policy._adapter_spec = {"kind": kind, "scopes": list(scopes), "targets": list(targets), **options}
    return banks(policy, cls)


def adapter_spec(policy: nn.Module) -> dict | None:
    """How to rebuild the adapters of `policy` (None: it has none): kind, placement, options and
    the number of experts (tasks) each bank holds."""
    spec = getattr(policy, "_adapter_spec", None)
    if spec is None:
        return None
    return {**spec, "n_experts": banks(policy, ADAPTERS[spec["kind"]])[0].n_experts}


def rebuild_adapters(policy: nn.Module, spec: dict) -> list[ExpertBank]:
    """The adapters `adapter_spec` described, with their experts (weights still to be loaded).
    Options a spec lacks (older checkpoints) take the layer's defaults."""
    import inspect

    if spec.get("kind") in STRUCTURES:
        return STRUCTURES[spec["kind"]](policy, spec)
    if spec.get("kind") not in ADAPTERS:
        raise ValueError(f"adapters of kind {spec.get('kind')!r} cannot be rebuilt (known: {', '.join(ADAPTERS)})"
                         + (f": {spec['note']}" if "note" in spec else ""))
    try:
        cls = ADAPTERS[spec["kind"]]
        known = set(inspect.signature(cls.__init__).parameters) - {"self", "base"}
        layers = attach_adapters(policy, spec["kind"], spec["scopes"], spec["targets"],
                                 **{k: v for k, v in spec.items() if k in known})
        for b in layers:
            for _ in range(spec["n_experts"]):
                b.add_expert()
    except KeyError as err:
        raise ValueError(f"adapters: spec lacks key {err} (has {sorted(spec)})") from None
    return layers


def needs_task_id(policy: nn.Module) -> bool:
    """Whether the policy picks a task's weights by its id (TAIL's task LoRA, PackNet's masks)."""
    return any(getattr(m, "needs_task_id", False) for m in policy.modules())


def select_task(policy: nn.Module, j: int) -> nn.Module:
    """The policy as task j runs it: adapters that need a task id pointed at task j's weights (in
    place), or a module with `task_view(policy, j)` (PackNet's masks) giving that view; use the
    returned module."""
    for b in banks(policy):
        if getattr(b, "needs_task_id", False):
            b.active = j
    for m in policy.modules():
        if hasattr(m, "task_view"):
            return m.task_view(policy, j)
    return policy


# checkpoint structures that are not expert banks (e.g. PackNet's task masks): kind -> fn(policy,
# spec) that re-attaches them before the weights load; learners register theirs in their own file
STRUCTURES: dict = {}


def banks(root: nn.Module, kind=ExpertBank) -> list:
    return [m for m in root.modules() if isinstance(m, kind)]
