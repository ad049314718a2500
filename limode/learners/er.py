"""ER (LIBERO-style experience replay): stored sequences of old tasks mixed into every batch."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from limode.learners import register
from limode.learners.base import Learner
from limode.typed import at_least, check_choice, Typed
from limode.utils import generator_from, generator_state, to_device


@dataclass
class ERConfig(Typed):
    """ER's settings (run config section `er`).

    Fields:
        memories_per_task: stored training windows per finished task (LIBERO's default 1000).
        memory: which windows are stored: "first" (LIBERO's ER: the task's first
            `memories_per_task` windows in dataset order, i.e. its first demonstrations whole,
            `TruncatedSequenceDataset` in `libero/lifelong/algos/er.py`) or "random" (windows drawn
            at random over all the task's demonstrations: a more diverse, stronger memory).
    """

    memories_per_task: int = 1000
    memory: str = "first"

    def validate(self):
        at_least(self, "memories_per_task", 1)
        check_choice("ERConfig.memory", self.memory, ("first", "random"))


def _cat(a, b):
    if isinstance(a, dict):
        return {k: _cat(a[k], b[k]) for k in a}
    return torch.cat([a, b])


def _index(batch, idx):
    if isinstance(batch, dict):
        return {k: _index(v, idx) for k, v in batch.items()}
    return batch[idx]


def _nbytes(batch) -> int:
    if isinstance(batch, dict):
        return sum(_nbytes(v) for v in batch.values())
    return batch.numel() * batch.element_size()


@register("er")
class ER(Learner):
    name = "er"
    cost = 1.3
    Config = ERConfig

    def __init__(self, policy, train=None, config=None):
        super().__init__(policy, train, config)
        self.memory = None  # one batch dict holding every stored window
        self.bytes_per_task: list[int] = []
        self.rng = np.random.default_rng(torch.initial_seed() + 1)  # the run's seed (seed_everything)

    def loss(self, batch):
        if self.memory is not None:
            n = len(batch["actions"])
            idx = torch.from_numpy(self.rng.integers(0, len(self.memory["actions"]), n))
            batch = _cat(batch, _index(self.memory, idx))  # current + equally many replayed windows
        return self.policy(batch)

    def end_task(self, k, data):
        n = min(self.config.memories_per_task, len(data))
        idx = np.arange(n) if self.config.memory == "first" else self.rng.choice(len(data), n, replace=False)
        stored = to_device(data.batch(idx), self.device)  # the memory lives where the policy trains
        self.bytes_per_task.append(_nbytes(stored))
        self.memory = stored if self.memory is None else _cat(self.memory, stored)

    def replay_bytes_per_task(self):
        return list(self.bytes_per_task)

    def state_dict(self):
        return {**super().state_dict(), "memory": self.memory, "bytes_per_task": list(self.bytes_per_task),
                "rng": generator_state(self.rng)}

    def load_state_dict(self, state):
        super().load_state_dict(state)
        self.memory = state["memory"]
        self.bytes_per_task = list(state["bytes_per_task"])
        self.rng = generator_from(state["rng"])
