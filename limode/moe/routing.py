"""What LiMoEAM layers route on besides their input, passed with the call.

A LiMoEAM layer replaces an nn.Linear inside someone's network; its router may also read the
tokens' visual dynamics (top-any routing) and the samples' instructions (`context_dim`). Those
travel as one `RoutingInputs` argument of the layer's forward, `layer(x, routing)`; a network
passes it to every linear that may have been swapped with `routed(linear, x, routing)`, and a
network whose forward cannot be changed gets it bound for one call with `bound_routing`.
"""
from __future__ import annotations

import contextlib
import dataclasses

import torch
import torch.nn as nn


@dataclasses.dataclass(frozen=True)
class RoutingInputs:
    """What a LiMoEAM layer routes on besides its input x, passed to its forward: `layer(x, routing)`.

    dyn (B, L, C): the visual dynamics f_o - f_{o-T} of each of L tokens of B samples, read by
        top-any layers; a layer whose input holds only the tokens `keep` (Lq,) of L (a transformer's
        last block computing the action queries alone) takes those rows.
    lang (B, D): each sample's instruction embedding, read by layers with `context_dim`.
    A layer's flattened input rows are sample-major (B x tokens), which is how both are matched to
    them. Without dyn a top-any layer routes top-k; a `context_dim` layer needs lang."""
    dyn: torch.Tensor | None = None
    keep: torch.Tensor | None = None
    lang: torch.Tensor | None = None

    def dynamics_rows(self, n_rows: int) -> torch.Tensor | None:
        """dyn as (n_rows, C) rows matching a layer's flattened input, or None."""
        if self.dyn is None:
            return None
        B, L, C = self.dyn.shape
        if B * L == n_rows:
            return self.dyn.reshape(n_rows, C)
        if self.keep is not None and B * self.keep.numel() == n_rows:
            return self.dyn[:, self.keep].reshape(n_rows, C)
        raise RuntimeError(f"top-any routing: the layer has {n_rows} tokens, the routing inputs' dynamics {B} x {L}"
                           + ("" if self.keep is None else f" (or {B} x {self.keep.numel()} kept)"))

    def instruction_rows(self, n_rows: int) -> torch.Tensor:
        """lang as (n_rows, D) rows matching a layer's flattened input."""
        if self.lang is None:
            raise RuntimeError("a LiMoEAM layer routes on the instruction, but its routing inputs have none "
                               "(call it as layer(x, RoutingInputs(lang=...)); Policy.act_from_tokens needs lang=)")
        B = self.lang.shape[0]
        if n_rows % B:
            raise RuntimeError(f"instruction routing: the layer has {n_rows} rows, not a multiple of the {B} samples")
        return self.lang.repeat_interleave(n_rows // B, dim=0) if n_rows != B else self.lang


def routed(layer: nn.Module, x: torch.Tensor, routing: RoutingInputs | None) -> torch.Tensor:
    """layer(x, routing) for an expert bank (a module with `takes_routing`), layer(x) for any other
    (a linear not adapted): how a network passes its routing inputs to linears that may or may not
    have been swapped for banks."""
    return layer(x, routing) if getattr(layer, "takes_routing", False) else layer(x)


@contextlib.contextmanager
def bound_routing(module: nn.Module, routing: RoutingInputs | None):
    """Inside, every expert bank under `module` whose router reads routing inputs (`reads_routing`)
    and that is called without them gets `routing`:
    for networks whose forward cannot pass them (a library's, e.g. transformers' CLIP layers).
    Forward pre-hooks on those banks, removed on exit; nothing to bind without routing inputs."""
    if routing is None:
        yield
        return

    def add(_mod, args, kwargs):
        if len(args) == 1 and "routing" not in kwargs:
            return args, {**kwargs, "routing": routing}
        return None

    hooks = [m.register_forward_pre_hook(add, with_kwargs=True) for m in module.modules()
             if getattr(m, "reads_routing", False)]
    try:
        yield
    finally:
        for h in hooks:
            h.remove()
