"""L2M, learning to modulate (Schmied et al., 2023): a pool of modulators chosen by key, no task id.

The pre-trained policy stays frozen; each task adds one modulator (a low-rank adapter on the same
linears as TAIL's) with a learned key. A batch's query is its instruction embedding (the mean over
the batch: every batch of the protocol holds one task's windows); the modulator whose key is
nearest the query by cosine similarity is applied at evaluation. Our reading for a pool that
grows by one entry per task: while task k trains, its own new modulator is the one trained; its
key starts at the task's mean query and is trained by the key loss 1 - cos(q, key_k) (as L2P / L2M
train keys); at evaluation nothing but the query chooses, so a task is served by the modulator
whose key it is nearest.

What this amounts to here: the query is the instruction embedding, one per task, and a key
starts at it, so the key loss is ~0 and selection is an exact lookup of the instruction: L2M then
behaves as TAIL with the instruction in place of the task id (it differs where instructions are
close or a task is evaluated with another instruction). The paper's L2M pools the frozen model's
state embeddings into the query; that variant is not built. The keys are a buffer of the policy
(`l2m_keys`), so a checkpoint rebuilds with its selection (`limode eval`, `limode serve`).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from limode.learners import register
from limode.learners.base import AdapterLearner
from limode.policy.adapters import check_placement, rebuild_adapters
from limode.typed import at_least, Typed


@dataclass
class L2MConfig(Typed):
    """L2M's settings (run config section `l2m`).

    Fields:
        rank: rank of each modulator.
        key_weight: weight of the key-query loss 1 - cos(q, key).
        scopes / targets: where the modulators go (as TAIL's LoRAs).
    """

    rank: int = 8
    key_weight: float = 1.0
    scopes: tuple[str, ...] = ("encoders", "transformer", "head")
    targets: tuple[str, ...] = ("qkv", "proj", "fc1", "fc2", "out")

    def validate(self):
        at_least(self, "rank", 1)
        at_least(self, "key_weight", 0)
        check_placement(type(self).__name__, self.scopes, self.targets)


class L2MKeys(nn.Module):
    """The modulators' keys (n, D) as a buffer of the policy, so a checkpoint carries them."""

    def __init__(self, lang_dim: int, n: int = 0):
        super().__init__()
        self.register_buffer("keys", torch.zeros(n, lang_dim))

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        if prefix + "keys" in state_dict:  # one key per task learned: take the saved shape
            self.keys = torch.empty_like(state_dict[prefix + "keys"])
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)


class KeySelector:
    """Forward pre-hook on the observation encoders (they receive the instruction embedding):
    points every modulator bank at the entry whose key is nearest the batch's query, unless
    `force` names one (training of the current task). Picklable, so rollout workers select too."""

    def __init__(self, banks, table: L2MKeys):
        self.banks = banks
        self.table = table
        self.force: int | None = None

    @property
    def keys(self) -> torch.Tensor:  # (n, D)
        return self.table.keys

    @keys.setter
    def keys(self, value: torch.Tensor) -> None:
        self.table.keys = value

    def select(self, lang: torch.Tensor) -> int:
        q = lang.reshape(-1, lang.shape[-1]).float().mean(0)
        return int(F.cosine_similarity(self.keys, q[None], dim=-1).argmax())

    def __call__(self, module, args):
        if self.force is None and not len(self.keys):
            return  # no modulator yet
        j = self.force if self.force is not None else self.select(args[1].detach())
        for b in self.banks:
            b.active = j


@register("l2m")
class L2M(AdapterLearner):
    name = "l2m"
    told = "instruction lookup"
    Config = L2MConfig
    adapter_kinds = ("l2m",)
    per_instruction = True  # a batch's query is its mean instruction: batches hold one instruction

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)
        self.selector = _select_by_key(policy, self.banks)
        self.old_keys = torch.zeros(0, policy.lang_dim, device=self.device)
        self.key: torch.nn.Parameter | None = None

    def keys(self) -> torch.Tensor:
        return torch.cat([self.old_keys, self.key[None]]) if self.key is not None else self.old_keys

    def start_task(self, k, data=None):
        if self.key is not None:
            self.old_keys = self.keys().detach()
        if data is not None:  # the key starts at the task's mean query (cf. LiMoDE's query init)
            init = data.lang[torch.from_numpy(data.task)].mean(0)
        else:
            init = torch.randn(self.policy.lang_dim, generator=torch.Generator().manual_seed(4000 + k))
        self.key = torch.nn.Parameter(init.to(self.device).clone())  # .to: a no-op on the CPU
        for b in self.banks:
            b.add_expert()
        self.selector.keys = self.keys().detach().clone()
        super().start_task(k, data)

    def make_optimizer(self):
        params = [p for p in self.policy.parameters() if p.requires_grad] + [self.key]
        return torch.optim.AdamW(params, lr=self.train_cfg.lr, weight_decay=self.train_cfg.weight_decay, fused=True)

    def loss(self, batch):
        self.selector.force = self.task  # the task's own modulator trains
        loss, info = self.policy(batch)
        q = batch["lang"].reshape(-1, batch["lang"].shape[-1]).float().mean(0)
        key_loss = 1 - F.cosine_similarity(self.key, q, dim=0)
        info["key"] = float(key_loss.detach())
        return loss + self.config.key_weight * key_loss, info

    def observe(self, batch):
        info = super().observe(batch)
        self.selector.keys = self.keys().detach().clone()
        return info

    def policy_for_task(self, j: int):
        """No task id: the query chooses (`j` is not used)."""
        self.selector.keys = self.keys().detach().clone()
        self.selector.force = None
        return self.policy

    def selected(self, lang: torch.Tensor) -> int:
        """The modulator the query `lang` (D,) or (B, D) picks."""
        self.selector.keys = self.keys().detach().clone()
        return self.selector.select(torch.as_tensor(lang, device=self.device))

    def snapshot(self):
        return {"policy": super().snapshot(), "key": self.key.detach().clone()}

    def restore(self, snap) -> None:
        super().restore(snap["policy"])
        with torch.no_grad():
            self.key.copy_(snap["key"])
        self.selector.keys = self.keys().detach().clone()

    def same_as(self, snap) -> bool:
        return super().same_as(snap["policy"]) and torch.equal(self.key.detach(), snap["key"])

    def state_dict(self):
        """AdapterLearner's (the keys table is a buffer of the policy), the keys of the finished
        tasks and the current one, and the selector's forced modulator."""
        return {**super().state_dict(), "old_keys": self.old_keys,
                "key": None if self.key is None else self.key.detach(), "force": self.selector.force}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.old_keys = state["old_keys"].clone()
        self.key = None if state["key"] is None else torch.nn.Parameter(state["key"].clone())
        self.selector.force = state["force"]

    def trainable_params(self):
        """Every task's modulator and key."""
        return super().trainable_params() + self.policy.lang_dim * self.banks[0].n_experts

    def adapter_spec(self):
        e = self.config
        return {"kind": "l2m", "scopes": list(e.scopes), "targets": list(e.targets), "rank": e.rank,
                "n_experts": self.banks[0].n_experts}

    @classmethod
    def rebuild(cls, policy, spec: dict) -> None:
        """Its modulators (TAIL's task-LoRA banks), keys (loaded with the weights) and the
        selection by instruction."""
        _select_by_key(policy, rebuild_adapters(policy, {**spec, "kind": "tasklora"}))


def _select_by_key(policy, banks) -> KeySelector:
    """The key table and the hooks on the encoders that pick a modulator by instruction."""
    table = L2MKeys(policy.lang_dim).to(policy.action_query.device)
    policy.add_module("l2m_keys", table)
    selector = KeySelector(banks, table)
    for enc in policy.encoders.values():
        enc.register_forward_pre_hook(selector)
    return selector


