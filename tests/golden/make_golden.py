"""Write the golden checkpoints: one small checkpoint per learner, trained for two tasks by the
code of the day, with the outputs it gave on a fixed batch (per task, for the methods that pick
weights by task id). `tests/test_golden.py` loads them with the current code and expects the same
outputs, so a change that breaks old checkpoints fails a test. Rerun only on purpose (a format
change that comes with a migration):

    python tests/golden/make_golden.py
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent.parent))

SHAPES = {"proprio": (4,), "object": (6,)}
TASKS = 2


def demos(seed: int):
    from limode.data import Demos, Episode

    rng = np.random.default_rng(seed)
    eps = [Episode({k: rng.normal(size=(10, *s)).astype(np.float32) for k, s in SHAPES.items()},
                   np.tanh(rng.normal(size=(10, 4))).astype(np.float32)) for _ in range(2)]
    return Demos(f"task{seed}", f"do task {seed}", eps)


def probe_batch(j: int):
    """Three windows of 3 steps with task j's instruction (L2M picks its modulator per batch)."""
    g = torch.Generator().manual_seed(7 + j)
    return {k: torch.randn(3, 3, *s, generator=g) for k, s in SHAPES.items()}, torch.eye(TASKS + 1)[[j] * 3]


def outputs(policy, j: int, select=None) -> dict[str, torch.Tensor]:
    """The probe batch's GMM on task j's network: `policy` itself, or `select(policy, j)` (a loaded
    checkpoint: its learner's `select_task`)."""
    obs, lang = probe_batch(j)
    pol = (policy if select is None else select(policy, j)).eval()
    with torch.no_grad():
        means, stds, logits = pol.distribution(obs, lang)
    return {f"task{j}.means": means, f"task{j}.stds": stds, f"task{j}.logits": logits}


def build(name: str):
    from limode.config import DyMoESConfig, PolicyConfig, RunConfig, TrainConfig
    from limode.learners import get_learner, make_learner
    from limode.policy import Policy

    small = {"rank": 2}
    cfg = RunConfig(policy=PolicyConfig(embed_dim=16, n_layers=2, n_heads=2, history=3, language="onehot"),
                    learners={"limode": {**small, "replay_tokens": 8, "post_replay_epochs": 2},
                              "limode_plus": {**small, "replay_tokens": 8, "post_replay_epochs": 2},
                              "tail": small, "l2m": small, "er": {"memories_per_task": 4},
                              "packnet": {"post_prune_epochs": 1}},
                    lifelong=TrainConfig(epochs=1, lr=1e-2))
    cls = get_learner(name)
    pcfg = cfg.policy if cls.backbone == "dense" else PolicyConfig(**{**cfg.policy.__dict__, "moe": DyMoESConfig(ranks=(2, 4))})
    torch.manual_seed(0)
    learner = make_learner(name, Policy(pcfg, SHAPES, 4, TASKS + 1), cfg)
    ds = [demos(i) for i in range(TASKS)]
    lang = np.eye(TASKS + 1, dtype=np.float32)[:TASKS]
    for k in range(TASKS):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        learner.start_task(k, data)
        for batch in data.epoch(8, np.random.default_rng(k)):
            learner.observe(batch)
        learner.end_task(k, data)
    return learner


def main() -> None:
    from limode.checkpoint import save_checkpoint
    from limode.learners import available

    for name in available():
        learner = build(name)
        out = HERE / name
        shutil.rmtree(out, ignore_errors=True)
        policy = learner.policy
        save_checkpoint(policy, out, learner.adapter_spec(), tasks=[f"task{j}" for j in range(TASKS)],
                        stage="lifelong", method=name)
        want = {}
        for j in range(TASKS):
            want.update(outputs(learner.policy_for_task(j), j))  # as the learner evaluates task j
        save_file({k: v.contiguous() for k, v in want.items()}, str(out / "expected.safetensors"))
        print(f"{name}: {sum(f.stat().st_size for f in out.iterdir()) / 1024:.0f} KB")


if __name__ == "__main__":
    main()
