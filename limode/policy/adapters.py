"""Where stage-2 adapters go on limode's policy, and how a checkpoint rebuilds them.

`attach_adapters(policy, kind, scopes, targets, **options)` puts `limode.moe.ADAPTERS[kind]`
layers on the named linears inside the policy's sub-modules `scopes` ("encoders", "transformer",
"head"; a CLIP tower only in its last `clip_blocks_adapted` layers, TAIL's placement) and keeps
the placement on the policy, so `adapter_spec` writes it into a checkpoint and `rebuild_adapters`
makes the same layers again. Structures a learner adds beyond expert banks (PackNet's masks,
L2M's keys) are rebuilt by that learner (`Learner.rebuild`).
"""
from __future__ import annotations

import inspect

import torch.nn as nn

from limode.moe import ADAPTERS, ExpertBank, attach, banks
from limode.policy.clip import CLIP_TARGETS, CLIPEncoder

SCOPES = ("encoders", "transformer", "head")
TARGETS = ("qkv", "proj", "fc1", "fc2", "out")


def attach_scoped(policy: nn.Module, factory, scopes, targets) -> list[ExpertBank]:
    """`attach` inside each named sub-module of `policy`; the small GMM head has every linear
    adapted. A CLIP tower gets adapters in its last `policy.cfg.clip_blocks_adapted` layers only,
    under the same target names."""
    made = []
    for scope in scopes:
        root = getattr(policy, scope)
        if scope == "head":
            made += attach(root, factory, None)
            continue
        clips = [m for m in root.modules() if isinstance(m, CLIPEncoder)]
        made += attach(root, factory, targets, skip=[c.vision for c in clips] + policy.frozen_towers())
        names = tuple(n for n, t in CLIP_TARGETS.items() if t in targets)
        for c in clips:
            for layer in c.adapted_layers(policy.cfg.clip_blocks_adapted):
                made += attach(layer, factory, names)
    return made


def check_placement(owner: str, scopes, targets) -> None:
    """Adapter placement names: policy sub-modules in `scopes`, linear names in `targets`."""
    for what, given, known in (("scopes", scopes, SCOPES), ("targets", targets, TARGETS)):
        bad = set(given) - set(known)
        if bad:
            raise ValueError(f"{owner}.{what}: unknown {sorted(bad)}; expected {', '.join(known)}")


def attach_adapters(policy: nn.Module, kind: str, scopes, targets, **options) -> list[ExpertBank]:
    """Stage-2 adapters of `kind` (a key of ADAPTERS) on the linears `targets` inside `scopes`,
    each built as ADAPTERS[kind](linear, **options)."""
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


__all__ = ["SCOPES", "TARGETS", "attach_scoped", "check_placement", "attach_adapters", "adapter_spec",
           "rebuild_adapters"]
