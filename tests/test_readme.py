"""The README's snippets run as written (their own asserts are the checks)."""
from __future__ import annotations

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def snippet(heading: str) -> str:
    """The first ```python block after the README heading `heading`."""
    text = README.read_text()
    start = text.index(f"\n## {heading}\n")
    block = re.search(r"```python\n(.*?)```", text[start:], re.S)
    assert block, f"README: no python block under {heading!r}"
    return block.group(1)


def test_the_layers_alone_snippet_runs():
    code = snippet("Use the layers in your own network")
    namespace: dict = {}
    exec(compile(code, "README.md (Use the layers in your own network)", "exec"), namespace)
    layer, x, dyn = namespace["layer"], namespace["x"], namespace["dyn"]
    layer(x, namespace["RoutingInputs"](dyn=dyn))
    assert layer.last_K.numel() == 32 * 10 and 0 < layer.last_K.mean() < 3  # gated by the given dynamics
    assert all(not p.requires_grad for p in layer.base.parameters())


def test_bound_routing_reaches_layers_inside_a_foreign_forward():
    """A network whose forward calls its linears with x alone: `bound_routing` gives them the
    routing inputs for one call (and only then), `routed` passes them where the forward can."""
    import torch
    import torch.nn as nn

    from limode.moe import LiMoEAM, RoutingInputs, attach, bound_routing, routed

    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(6, 12), nn.GELU(), nn.Linear(12, 5))
    layers = attach(net, lambda lin: LiMoEAM(lin, rank=2, context_dim=3), targets=None)
    for b in layers:
        b.add_expert(), b.add_expert()
        with torch.no_grad():
            b.context_router.normal_(), b.B_new.normal_(), b.B_old.normal_()
    x, lang = torch.randn(4, 7, 6), torch.randn(4, 3)
    try:
        net(x)
        raise AssertionError("a context_dim layer called without its instruction must refuse")
    except RuntimeError as e:
        assert "instruction" in str(e)
    routing = RoutingInputs(lang=lang)
    with bound_routing(net, routing):
        y = net(x)
    h = routed(net[0], x, routing)
    ref = routed(net[2], torch.nn.functional.gelu(h), routing)
    torch.testing.assert_close(y, ref)
    other = routed(net[2], torch.nn.functional.gelu(routed(net[0], x, RoutingInputs(lang=-lang))), RoutingInputs(lang=-lang))
    assert (other - y).abs().max() > 1e-3  # the instruction does reach the routers
    assert all(not b._forward_pre_hooks for b in layers)  # nothing left bound
    assert routed(nn.Linear(6, 2), x, routing).shape == (4, 7, 2)  # a linear not swapped takes x alone


def test_the_add_a_learner_snippet_learns_through_the_registry():
    """The README's learner, registered by its snippet, runs LIBERO's hooks on a real policy and
    real demo windows, and its pull keeps the weights nearer the task's start than SeqFT's."""
    import numpy as np
    import torch

    from limode.config import PolicyConfig, RunConfig, TrainConfig
    from limode.data import Demos, Episode
    from limode.learners import LEARNERS, available, make_learner
    from limode.policy import Policy

    exec(compile(snippet("Add a learner"), "README.md (Add a learner)", "exec"), {"__name__": "readme_l2sp"})
    try:
        assert "l2sp" in available()
        shapes = {"proprio": (4,), "object": (6,)}
        rng = np.random.default_rng(0)
        demos = [Demos("t", "do t", [Episode({k: rng.normal(size=(12, *s)).astype(np.float32) for k, s in shapes.items()},
                                             np.tanh(rng.normal(size=(12, 4))).astype(np.float32)) for _ in range(3)])]
        cfg = RunConfig(policy=PolicyConfig(embed_dim=16, n_layers=2, n_heads=2, history=3, language="onehot"),
                        lifelong=TrainConfig(epochs=1, lr=1e-2))
        moved = {}
        for name in ("seqft", "l2sp"):
            torch.manual_seed(0)
            learner = make_learner(name, Policy(cfg.policy, shapes, 4, 1), cfg)
            start = [p.detach().clone() for p in learner.policy.parameters()]
            data = learner.training_data(0, demos, np.eye(1, dtype=np.float32), 3, list(shapes))
            learner.start_task(0, data)
            losses = [learner.observe(b)["loss"] for _ in range(5) for b in data.epoch(8, np.random.default_rng(0))]
            learner.end_task(0, data)
            assert np.isfinite(losses).all()
            moved[name] = sum(float(((p - s) ** 2).sum()) for p, s in zip(learner.policy.parameters(), start))
        assert 0 < moved["l2sp"] < moved["seqft"]
    finally:
        LEARNERS.unregister("l2sp")
