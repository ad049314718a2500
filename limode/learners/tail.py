"""TAIL: a task-specific LoRA per task on the frozen backbone; the oracle task id picks it at evaluation."""
from limode.learners import register
from limode.learners.base import Learner
from limode.moe import attach_adapters


@register("tail")
class TAIL(Learner):
    name = "tail"

    def __init__(self, policy, cfg):
        super().__init__(policy, cfg)
        for p in policy.parameters():
            p.requires_grad_(False)
        self.banks = attach_adapters(policy, "tasklora", cfg.experts)

    def start_task(self, k, data=None):
        for b in self.banks:
            b.add_expert()
            b.active = k
        super().start_task(k, data)

    def policy_for_task(self, j):
        for b in self.banks:
            b.active = j  # oracle task identifier
        return self.policy

    def trainable_params(self):
        """Every task's LoRA."""
        return sum(b.A_new.numel() + b.B_new.numel() for b in self.banks) * self.banks[0].n_experts

    def adapter_spec(self):
        return {"kind": "tasklora", "n_experts": self.banks[0].n_experts, "rank": self.cfg.experts.rank,
                "scopes": list(self.cfg.experts.scopes), "targets": list(self.cfg.experts.targets)}
