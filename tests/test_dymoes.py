import pytest
import torch

from limode.config import DyMoESConfig
from limode.moe import DyMoES, lowrank_mix


def make(**kw):
    torch.manual_seed(0)
    layer = DyMoES(16, 32, DyMoESConfig(**kw))
    torch.nn.init.normal_(layer.B, std=0.1)  # non-zero experts so their contribution is visible
    return layer


def test_lowrank_mix_equals_sum_over_experts():
    torch.manual_seed(0)
    ranks = (4, 8, 16, 32)
    A, B = torch.randn(16, sum(ranks)), torch.randn(sum(ranks), 16)
    x, w = torch.randn(10, 16), torch.rand(10, 4)
    idx = torch.repeat_interleave(torch.arange(4), torch.tensor(ranks))
    ref, start = torch.zeros(10, 16), 0
    for i, r in enumerate(ranks):
        ref += w[:, i:i + 1] * (x @ A[:, start:start + r] @ B[start:start + r])
        start += r
    torch.testing.assert_close(lowrank_mix(x, A, B, w, idx), ref, rtol=1e-4, atol=1e-4)


def test_number_of_active_experts_varies_per_token():
    layer = make()
    x = torch.randn(4, 30, 16)
    dyn = torch.randn(4, 30, 16) * 3
    layer(x, dyn)
    K = layer.last_stats["K"]
    assert K.shape == (4 * 30,)
    assert K.min() >= 0 and K.max() <= 4
    assert len(torch.unique(K)) >= 3, f"K should vary across tokens, got {torch.unique(K)}"
    # the activation rule itself: active iff sigma(s) > 1 - sigma(M)
    active = layer.last_stats["active"]
    assert torch.equal(active.bool(), layer.last_stats["scores"] > 0)


def test_k_zero_gives_the_base_expert_alone():
    layer = make()
    with torch.no_grad():
        layer.threshold[-1].bias.fill_(-50.0)  # sigma(M) ~ 0: threshold ~ 1, nothing activates
    x = torch.randn(2, 5, 16)
    out = layer(x, torch.randn(2, 5, 16))
    assert layer.last_stats["K"].sum() == 0
    torch.testing.assert_close(out, layer.base(x))


def test_all_active_equal_weights_one_over_k():
    layer = make()
    with torch.no_grad():
        layer.threshold[-1].bias.fill_(50.0)  # threshold ~ 0: every expert activates
    x = torch.randn(3, 16)
    w = layer.route(x, torch.zeros(3, 16))
    torch.testing.assert_close(w, torch.full((3, 4), 0.25))


def test_straight_through_gradient_reaches_router_and_threshold():
    layer = make()
    x = torch.randn(2, 12, 16)
    out = layer(x, torch.randn(2, 12, 16))
    out.pow(2).sum().backward()
    assert layer.router.grad is not None and layer.router.grad.abs().sum() > 0
    thr_grads = [p.grad for p in layer.threshold.parameters()]
    assert all(g is not None for g in thr_grads) and sum(g.abs().sum() for g in thr_grads) > 0


def test_rdr_against_hand_computed_values():
    layer = make()
    with torch.no_grad():
        layer.router.copy_(torch.zeros(16, 4))
        layer.router[0, 0], layer.router[1, 1], layer.router[2, 2], layer.router[3, 3] = 1.0, 2.0, 1.0, 1.0
    # W^T W - I = diag(0, 3, 0, 0) -> 1/2 * 9
    assert layer.rdr_loss().item() == pytest.approx(4.5)
    with torch.no_grad():
        layer.router[0, 1] = 1.0  # column 1 = e0 + 2 e1: Gram [[1,1],[1,5]] on the first two
    # (W^T W - I) = [[0,1,0,0],[1,4,0,0],0,0] -> 1/2 (1 + 1 + 16) = 9
    assert layer.rdr_loss().item() == pytest.approx(9.0)


def test_fixed_top_k_activates_exactly_k():
    layer = make(routing="top_k", top_k=2)
    layer(torch.randn(2, 7, 16), torch.randn(2, 7, 16))
    assert torch.all(layer.last_stats["K"] == 2)


def test_shared_moe_routes_once_per_sequence():
    layer = make(token_wise=False)
    x = torch.randn(3, 6, 16)
    layer(x, torch.randn(3, 6, 16))
    assert layer.last_stats["active"].shape == (3, 4)


def test_shared_threshold_ignores_dynamics():
    layer = make(threshold="shared")
    x = torch.randn(5, 16)
    w1 = layer.route(x, torch.randn(5, 16))
    w2 = layer.route(x, torch.randn(5, 16) * 10)
    torch.testing.assert_close(w1, w2)


def test_gumbel_router_is_stochastic_in_training_and_not_in_eval():
    layer = make(routing="gumbel")
    x, d = torch.randn(64, 16), torch.randn(64, 16)
    layer.train()
    assert not torch.equal(layer.route(x, d), layer.route(x, d))
    layer.eval()
    assert torch.equal(layer.route(x, d), layer.route(x, d))


def test_homogeneous_ranks_config():
    layer = DyMoES(16, 32, DyMoESConfig(ranks=(8, 8, 8, 8)))
    assert layer.A.shape == (16, 32)
    with pytest.raises(ValueError):
        DyMoESConfig(routing="softmax")
