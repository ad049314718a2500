import torch

from limode.moe import LiMoEAM, TaskLoRA


def bank(**kw):
    torch.manual_seed(0)
    return LiMoEAM(torch.nn.Linear(16, 8), rank=4, **kw)


def test_router_grows_one_query_per_task_and_old_experts_freeze():
    b = bank()
    for n in range(1, 4):
        b.add_expert()
        assert b.n_experts == n and len(b.queries) == n
        assert [p.requires_grad for p in b.A] == [False] * (n - 1) + [True]
    assert all(q.requires_grad for q in b.queries)  # the router keeps learning
    assert not b.base.weight.requires_grad


def test_frozen_experts_receive_no_gradient():
    b = bank()
    for _ in range(3):
        b.add_expert()
    for B in b.B:
        torch.nn.init.normal_(B)
    b(torch.randn(20, 16)).sum().backward()
    assert all(p.grad is None for p in list(b.A[:2]) + list(b.B[:2]))
    assert b.A[2].grad is not None and b.B[2].grad.abs().sum() > 0
    assert b.base.weight.grad is None


def test_top_k_mixing():
    b = bank(top_k=2)
    b.add_expert()
    x = torch.randn(10, 16)
    torch.testing.assert_close(b.coefficients(x), torch.ones(10, 1))  # fewer than k experts: all of them
    for _ in range(4):
        b.add_expert()
    C = b.coefficients(x)
    assert C.shape == (10, 5)
    assert torch.all((C > 0).sum(-1) == 2)
    torch.testing.assert_close(C.sum(-1), torch.ones(10))
    # the two kept experts are the two largest router logits
    top2 = b.router_logits(x).topk(2, dim=-1).indices.sort(-1).values
    assert torch.equal((C > 0).nonzero()[:, 1].view(10, 2), top2)


def test_output_is_pretrained_plus_weighted_experts():
    b = bank(top_k=2)
    for _ in range(3):
        b.add_expert()
    for B in b.B:
        torch.nn.init.normal_(B)
    x = torch.randn(6, 16)
    C = b.coefficients(x)
    ref = b.base(x) + sum(C[:, j:j + 1] * (x @ b.A[j] @ b.B[j]) for j in range(3))
    torch.testing.assert_close(b(x), ref, rtol=1e-4, atol=1e-5)


def test_replay_loss_zero_when_router_unchanged_and_positive_after_drift():
    b = bank(top_k=2)
    for _ in range(3):
        b.add_expert()
    b.remember(torch.randn(32, 16))
    assert b.replay_loss().item() < 1e-5  # fp16 storage rounding only
    b.add_expert()  # a new query alone may already move coefficients; drift the old ones for sure
    with torch.no_grad():
        b.queries[0].add_(torch.randn(16) * 3)
    loss = b.replay_loss()
    assert loss.item() > 1e-3
    loss.backward()
    assert b.queries[0].grad is not None
    assert b.memory_bytes() == [32 * 16 * 2 + 32 * 3 * 2]


def test_frozen_router_and_shared_expert_ablations():
    b = bank(frozen_router=True)
    b.add_expert()
    b.add_expert()
    assert not any(q.requires_grad for q in b.queries)
    s = bank(shared_expert=True)
    for _ in range(3):
        s.add_expert()
    assert s.n_experts == 1 and s.A[0].requires_grad
    torch.testing.assert_close(s.coefficients(torch.randn(4, 16)), torch.ones(4, 1))


def test_task_lora_uses_the_oracle_task_id():
    t = TaskLoRA(torch.nn.Linear(16, 8), rank=4)
    for _ in range(3):
        t.add_expert()
    for B in t.B:
        torch.nn.init.normal_(B)
    x = torch.randn(5, 16)
    t.active = 1
    torch.testing.assert_close(t(x), t.base(x) + x @ t.A[1] @ t.B[1], rtol=1e-4, atol=1e-5)
