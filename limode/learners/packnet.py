"""PackNet (Mallya & Lazebnik, 2018) as LIBERO runs it: per-task weight masks, the task id at evaluation.

Every weight of a Linear or Conv2d layer belongs to at most one task (`owner`: 0 = free, k + 1 =
task k). A task trains only the free weights (they become its own); at its end the smallest
`prune` fraction of them by magnitude are zeroed and freed for the next tasks, and the kept ones
are fine-tuned for `post_prune_epochs` epochs. Task j is evaluated with the weights owned by tasks
0..j only (the later tasks' and the free ones zeroed), so its outputs never change once it is
learned. Biases, norms and embeddings are not trained in stage 2 (LIBERO fixes biases and
norms; the embeddings are fixed here too, so that old tasks' outputs stay bit for bit).
"""
from __future__ import annotations

import copy
import weakref
from dataclasses import dataclass

import numpy as np
import torch
import torch.nn as nn

from limode.learners import register
from limode.learners.base import Learner
from limode.typed import at_least, Typed


@dataclass
class PackNetConfig(Typed):
    """PackNet's settings (run config section `packnet`).

    Fields:
        prune: fraction of a finished task's weights freed for later tasks (LIBERO: 0.75).
        post_prune_epochs: fine-tuning epochs on the kept weights after pruning, at the lifelong
            learning rate and batch budget (LIBERO fine-tunes after pruning and does not count
            those epochs' evaluations; how many is our choice).
    """

    prune: float = 0.75
    post_prune_epochs: int = 2

    def validate(self):
        if not 0 <= self.prune < 1:
            raise ValueError(f"PackNetConfig.prune must be in [0, 1), got {self.prune}")
        at_least(self, "post_prune_epochs", 0)


def _masked_layers(policy: nn.Module) -> dict[str, nn.Module]:
    """The Linear / Conv2d layers PackNet packs; a frozen tower (CLIP with clip_frozen) stays out."""
    return {n: m for n, m in policy.named_modules()
            if isinstance(m, (nn.Linear, nn.Conv2d)) and m.weight.requires_grad}


_VIEWS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()  # policy -> {task: its masked copy}


class TaskMasks(nn.Module):
    """Which task owns each packed weight (0 = free, k + 1 = task k), as int16 buffers inside the
    policy, so a checkpoint carries them and `limode eval` / `limode serve` run task j with the
    weights of tasks 0..j (`PackNet.select_task`)."""

    def __init__(self, layers: dict[str, nn.Module]):
        super().__init__()
        self.names = list(layers)
        for n, m in layers.items():
            self.register_buffer(self._key(n), torch.zeros_like(m.weight, dtype=torch.int16))

    @staticmethod
    def _key(name: str) -> str:
        return "owner__" + name.replace(".", "__")

    def owner(self, name: str) -> torch.Tensor:
        return self.get_buffer(self._key(name))

    def task_view(self, policy: nn.Module, j: int) -> nn.Module:
        """The network as task j saw it: the weights of tasks 0..j, the others zeroed (a copy,
        made once per task and policy)."""
        views = _VIEWS.setdefault(policy, {})
        if j not in views:
            views[j] = masked_copy(policy, {n: self.owner(n) for n in self.names}, j)
        return views[j]


def masked_copy(policy: nn.Module, owner: dict[str, torch.Tensor], j: int) -> nn.Module:
    pol = copy.deepcopy(policy)
    modules = dict(pol.named_modules())
    with torch.no_grad():
        for n, o in owner.items():
            modules[n].weight[(o == 0) | (o > j + 1)] = 0.0
    return pol


@register("packnet")
class PackNet(Learner):
    name = "packnet"
    told = "task id"
    Config = PackNetConfig
    adapter_kinds = ("packnet",)

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)
        self.layers = _masked_layers(policy)
        for p in policy.parameters():
            p.requires_grad_(False)
        for m in self.layers.values():
            m.weight.requires_grad_(True)
        policy.add_module("packnet_masks", TaskMasks(self.layers))  # saved with the weights
        self.owner = {n: policy.packnet_masks.owner(n) for n in self.layers}  # views of those buffers
        self._hooks: list = []
        self._fixed: dict[str, torch.Tensor] = {}

    def _own(self) -> dict[str, torch.Tensor]:
        return {n: o == self.task + 1 for n, o in self.owner.items()}

    def start_task(self, k, data=None):
        self.task = k
        for o in self.owner.values():
            o[o == 0] = k + 1  # the free weights are this task's
        self._freeze_others()
        super().start_task(k, data)

    def _freeze_others(self):
        """Gradients only on this task's weights; every other weight is put back after each step
        (AdamW's decay would otherwise move them)."""
        for h in self._hooks:
            h.remove()
        own = self._own()
        self._own_masks = own
        self._fixed = {n: m.weight.detach().clone() for n, m in self.layers.items()}
        self._hooks = [m.weight.register_hook(lambda g, keep=own[n]: g * keep) for n, m in self.layers.items()]

    def observe(self, batch):
        info = super().observe(batch)
        with torch.no_grad():
            for n, m in self.layers.items():
                m.weight.copy_(torch.where(self._own_masks[n], m.weight, self._fixed[n]))
        return info

    def end_task(self, k, data):
        with torch.no_grad():  # prune: the smallest `prune` fraction of this task's weights go free
            for n, m in self.layers.items():
                own = self.owner[n] == k + 1
                vals = m.weight[own].abs()
                cut = int(round(self.config.prune * vals.numel()))
                if cut == 0:
                    continue
                thresh = vals.kthvalue(cut).values
                drop = own & (m.weight.abs() <= thresh)
                m.weight[drop] = 0.0
                self.owner[n][drop] = 0
        self._freeze_others()
        if self.config.post_prune_epochs:
            self.opt = self.make_optimizer()
            rng = np.random.default_rng(3000 + k)
            tc = self.train_cfg
            for _ in range(self.config.post_prune_epochs):
                for batch in data.epoch(tc.batch_size, rng, tc.max_steps_per_epoch):
                    self.observe(batch)
        for h in self._hooks:
            h.remove()
        self._hooks = []

    def policy_for_task(self, j: int):
        """The network as task j saw it: the weights of tasks 0..j, the others zeroed."""
        return masked_copy(self.policy, self.owner, j)

    def trainable_params(self):
        """The Linear / Conv2d weights (each owned by one task in the end)."""
        return sum(m.weight.numel() for m in self.layers.values())

    def adapter_spec(self):
        return {"kind": "packnet", "layers": list(self.layers), "n_experts": self.task + 1}

    @classmethod
    def rebuild(cls, policy: nn.Module, spec: dict) -> None:
        """The task masks over the layers the checkpoint names (weights and masks load next)."""
        modules = dict(policy.named_modules())
        missing = [n for n in spec.get("layers", []) if n not in modules]
        if missing or "layers" not in spec:
            raise ValueError(f"packnet: the checkpoint's masked layers {missing or '(none listed)'} are not in this policy")
        policy.add_module("packnet_masks", TaskMasks({n: modules[n] for n in spec["layers"]}))

    @classmethod
    def select_task(cls, policy: nn.Module, j: int) -> nn.Module:
        return policy.packnet_masks.task_view(policy, j)
