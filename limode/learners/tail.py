"""TAIL: a task-specific LoRA per task on the frozen backbone; the oracle task id picks it at evaluation."""
from __future__ import annotations

from dataclasses import dataclass

from limode.learners import register
from limode.learners.base import AdapterLearner
from limode.moe import TaskLoRA, banks
from limode.policy.adapters import check_placement
from limode.typed import at_least, Typed


@dataclass
class TAILConfig(Typed):
    """TAIL's settings (run config section `tail`).

    Fields:
        rank: rank of each task's LoRA.
        scopes / targets: where the LoRAs go (limode.policy.adapters lists the names).
    """

    rank: int = 8
    scopes: tuple[str, ...] = ("encoders", "transformer", "head")
    targets: tuple[str, ...] = ("qkv", "proj", "fc1", "fc2", "out")

    def validate(self):
        at_least(self, "rank", 1)
        check_placement(type(self).__name__, self.scopes, self.targets)


@register("tail")
class TAIL(AdapterLearner):
    name = "tail"
    told = "task id"
    cost = 1.1  # its LoRA wrappers make a step dearer than SeqFT's
    Config = TAILConfig
    adapter_kinds = ("tasklora",)

    def start_task(self, k, data=None):
        for b in self.banks:
            b.add_expert()
            b.active = k
        super().start_task(k, data)

    def policy_for_task(self, j):
        return self.select_task(self.policy, j)  # the oracle task identifier

    @classmethod
    def select_task(cls, policy, j: int):
        for b in banks(policy, TaskLoRA):
            b.active = j
        return policy

