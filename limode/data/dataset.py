"""History-window sampling over many episodes without a per-item Python loop.

All episodes are concatenated; a sample is the window of `history` steps ending at step t, padded
at the episode start by repeating the first frame (as at inference) and marked invalid there.
Batches are gathered with one fancy-index per observation key.
"""
from __future__ import annotations

import numpy as np
import torch

from limode.data.hdf5 import Demos


class WindowDataset:
    def __init__(self, demos: list[Demos], lang: np.ndarray, history: int, obs_keys: list[str]):
        """demos: one Demos per task; lang: (n_tasks, D) embeddings in the same order."""
        self.history, self.keys = history, list(obs_keys)
        obs = {k: [] for k in self.keys}
        acts, starts, task_ids = [], [], []
        offset = 0
        for ti, d in enumerate(demos):
            for ep in d.episodes:
                L = len(ep)
                for k in self.keys:
                    obs[k].append(ep.obs[k])
                acts.append(ep.actions)
                starts.append(np.full(L, offset, dtype=np.int64))
                task_ids.append(np.full(L, ti, dtype=np.int64))
                offset += L
        if offset == 0:
            raise ValueError("WindowDataset: no demonstration steps")
        self.obs = {k: np.concatenate(v) for k, v in obs.items()}
        self.actions = np.concatenate(acts)  # (N, A)
        self.start = np.concatenate(starts)  # (N,) index of each step's episode start
        self.task = np.concatenate(task_ids)  # (N,)
        self.lang = torch.as_tensor(lang, dtype=torch.float32)  # (n_tasks, D)

    def __len__(self) -> int:
        return len(self.actions)

    def batch(self, idx: np.ndarray) -> dict:
        """Windows ending at global steps idx (B,)."""
        offs = np.arange(-self.history + 1, 1)  # (T,)
        win = idx[:, None] + offs[None, :]  # (B, T)
        valid = win >= self.start[idx][:, None]
        win = np.where(valid, win, self.start[idx][:, None])  # pad with the episode's first frame
        return {
            "obs": {k: torch.from_numpy(v[win]) for k, v in self.obs.items()},  # (B, T, ...)
            "actions": torch.from_numpy(self.actions[win]),  # (B, T, A)
            "valid": torch.from_numpy(valid),  # (B, T)
            "lang": self.lang[torch.from_numpy(self.task[idx])],  # (B, D)
        }

    def epoch(self, batch_size: int, rng: np.random.Generator, max_batches: int | None = None,
              rank: int = 0, world: int = 1):
        """Batches of one shuffled pass. With world > 1 (data-parallel ranks drawing the same rng),
        every rank gets rows rank, rank + world, ... of the same global batch."""
        perm = rng.permutation(len(self))
        n = len(perm) // batch_size if len(perm) >= batch_size else 1
        if max_batches is not None:
            n = min(n, max_batches)
        for b in range(n):
            idx = perm[b * batch_size:(b + 1) * batch_size]
            if world > 1:
                from limode.distributed import shard

                idx = shard(idx, rank, world)
            yield self.batch(idx)

    def normalizer(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """Mean/std of every state (1-D) key."""
        return {k: (v.mean(0), v.std(0)) for k, v in self.obs.items() if v.ndim == 2}
