import math

import pytest
import torch

from limode.moe import LiMoEAM, TaskLoRA


def randomize(b):
    """Non-zero experts (new ones start as zero maps) so their contributions are visible."""
    with torch.no_grad():
        b.B_old.normal_()
        b.B_new.normal_()


def bank(**kw):
    torch.manual_seed(0)
    return LiMoEAM(torch.nn.Linear(16, 8), rank=4, **kw)


def test_router_grows_one_query_per_task_and_old_experts_freeze():
    b = bank()
    for n in range(1, 4):
        b.add_expert()
        old_router = b.router.detach().clone()
        assert b.n_experts == n and b.router.shape == (16, n)
        assert b.A_old.shape == (16, 4 * (n - 1)) and b.A_new.shape == (16, 4)
        trainable = {name for name, p in b.named_parameters() if p.requires_grad}
        assert trainable == {"A_new", "B_new", "router"}  # earlier experts are buffers now
    b.add_expert()
    torch.testing.assert_close(b.router[:, :3], old_router)  # old queries kept, one appended
    assert not b.base.weight.requires_grad


def test_frozen_experts_receive_no_gradient():
    b = bank()
    for _ in range(3):
        b.add_expert()
    randomize(b)
    b(torch.randn(20, 16)).sum().backward()
    assert not b.A_old.requires_grad and b.A_old.grad is None and b.B_old.grad is None
    assert b.A_new.grad.abs().sum() > 0 and b.B_new.grad.abs().sum() > 0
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
    randomize(b)
    x = torch.randn(6, 16)
    C = b.coefficients(x)
    ref = b.base(x) + sum(C[:, j:j + 1] * (x @ b.expert(j)[0] @ b.expert(j)[1]) for j in range(3))
    torch.testing.assert_close(b(x), ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("variant", ["plain", "expert_limit", "context"])
def test_inference_with_many_experts_computes_the_selected_ones_and_equals_the_mixture(variant):
    """From GROUPED_MIN_EXPERTS experts on, a small inference call (a control step) routes first
    and computes each token's k experts only: equal to W_pre x + sum_j C_j(x) dE_j(x) over all
    experts, with `expert_limit` (diagnostics) and instruction routing too."""
    from limode.moe import limoeam
    from limode.moe.routing import RoutingInputs

    torch.manual_seed(0)
    b = LiMoEAM(torch.nn.Linear(16, 8), rank=4, top_k=2, context_dim=6 if variant == "context" else None)
    for _ in range(limoeam.GROUPED_MIN_EXPERTS + 4):
        b.add_expert()
    randomize(b)
    with torch.no_grad():
        b.router.normal_()
        if b.context_router is not None:
            b.context_router.normal_()
    if variant == "expert_limit":
        b.expert_limit = 5
    x = torch.randn(3, 10, 16)
    lang = torch.randn(3, 6) if variant == "context" else None
    b.eval()
    calls = []
    keep = b._gathered
    b._gathered = lambda t, routing=None: calls.append(1) or keep(t, routing)
    routing = RoutingInputs(lang=lang)
    with torch.no_grad():
        assert not b.grouped(30)  # small enough for the dense path's size rule
        out = b(x, routing)
        xf = x.reshape(-1, 16)
        C = b.coefficients(xf, None, None if lang is None else routing.instruction_rows(30))
        ref = b.base(xf) + sum(C[:, j:j + 1] * (xf @ b.expert(j)[0] @ b.expert(j)[1]) for j in range(b.n_experts))
    assert calls and (C > 0).sum(-1).max() == 2
    if variant == "expert_limit":
        assert (C[:, 5:] == 0).all()
    torch.testing.assert_close(out.reshape(-1, 8), ref, rtol=1e-5, atol=1e-5)


def test_replay_loss_zero_when_router_unchanged_and_positive_after_drift():
    b = bank(top_k=2)
    for _ in range(3):
        b.add_expert()
    b.remember(torch.randn(32, 16))
    assert b.replay_loss().item() < 1e-5  # fp16 storage rounding only
    b.add_expert()  # a new query alone may already move coefficients; drift the old ones for sure
    with torch.no_grad():
        b.router[:, 0].add_(torch.randn(16) * 3)
    loss = b.replay_loss()
    assert loss.item() > 1e-3
    loss.backward()
    assert b.router.grad[:, 0].abs().sum() > 0
    assert b.memory_bytes() == [32 * 16 * 2 + 32 * 3 * 2]


@pytest.mark.parametrize("kind", ["mse", "ce"])
def test_replay_loss_over_picked_rows_equals_each_tasks_loss_averaged(kind):
    """L_RS routes every stored task's picked rows in one call, targets padded and masked;
    oracle: each task's loss on its own rows alone (widths 1..j, its own row count), tasks
    averaged (a task with an empty pick left out); also after one more task is stored and for a
    pickled copy."""
    import pickle

    b = bank(top_k=2)
    sizes = [7, 12, 5]
    for m in sizes:
        b.add_expert()
        b.remember(torch.randn(m, 16))
    b.add_expert()
    with torch.no_grad():
        b.router.add_(torch.randn_like(b.router))

    def oracle(picks):
        per_task = []
        for t, (e, _, c_old) in enumerate(b.memory):
            p = picks[t] if picks[t] is not None else torch.arange(e.shape[0])
            if p.numel() == 0:  # an empty pick leaves the task out
                continue
            x, target, j = e[p].float(), c_old[p].float(), c_old.shape[1]
            if kind == "mse":
                per_task.append((0.5 * ((b.coefficients(x)[:, :j] - target) ** 2).sum(-1)).mean())
            else:
                per_task.append(-(target * torch.log_softmax(b.router_logits(x), -1)[:, :j]).sum(-1).mean())
        return torch.stack(per_task).mean()

    for picks in ([None, None, None], [torch.tensor([0, 3, 3, 6]), None, torch.tensor([4, 0])],
                  [torch.tensor([], dtype=torch.long), torch.tensor([11]), None]):
        torch.testing.assert_close(b.replay_loss(picks, kind), oracle(picks), rtol=1e-6, atol=1e-7)
        g = torch.autograd.grad(b.replay_loss(picks, kind), b.router)[0]
        torch.testing.assert_close(g, torch.autograd.grad(oracle(picks), b.router)[0], rtol=1e-5, atol=1e-7)
    b.remember(torch.randn(9, 16))  # a fourth task
    torch.testing.assert_close(b.replay_loss(None, kind), oracle([None] * 4), rtol=1e-6, atol=1e-7)
    c = pickle.loads(pickle.dumps(b))
    torch.testing.assert_close(c.replay_loss(None, kind), b.replay_loss(None, kind), rtol=0, atol=0)


def _replay_loss_per_task(b, picks, kind):
    """L_RS as it was computed before the memory was gathered in one call: each stored task's
    rows selected from its own tensors, then concatenated (the reference for bit equality)."""
    es, ds, cs, targets, counts = [], [], [], [], []
    for t, (e, d, c_old) in enumerate(b.memory):
        p = None if picks is None else picks[t]
        if p is not None and p.numel() == 0:
            continue
        if p is not None:
            e, c_old = e.index_select(0, p), c_old.index_select(0, p)
            d = None if d is None else d.index_select(0, p)
        es.append(e), ds.append(d), cs.append(b._memory_ctx(t, e.shape[0])), targets.append(c_old)
        counts.append(e.shape[0])
    J = max(c.shape[1] for c in targets)
    x = torch.cat(es).float()
    dyn = None if ds[0] is None else torch.cat(ds).float()
    ctx = None if cs[0] is None else torch.cat(cs)
    target = torch.cat([torch.nn.functional.pad(c, (0, J - c.shape[1])) for c in targets]).float()
    reps = torch.tensor(counts)
    width = torch.tensor([c.shape[1] for c in targets]).repeat_interleave(reps)
    mask = torch.arange(J)[None, :] < width[:, None]
    w = torch.tensor([1.0 / (n * len(counts)) for n in counts]).repeat_interleave(reps)
    zero = torch.zeros((), dtype=x.dtype)
    if kind == "ce":
        logp = torch.log_softmax(b.router_logits(x, ctx), dim=-1)[:, :J]
        return (-torch.where(mask, target * logp, zero).sum(-1) * w).sum()
    err = torch.where(mask, b.coefficients(x, dyn, ctx)[:, :J] - target, zero)
    return (0.5 * (err ** 2).sum(-1) * w).sum()


@pytest.mark.parametrize("kind", ["mse", "ce"])
@pytest.mark.parametrize("context", [False, True, "top_any"])
def test_replay_loss_gathered_from_one_memory_equals_the_per_task_loop_bit_for_bit(kind, context):
    """L_RS gathers its rows from the memory concatenated once per stored task: loss and router
    gradient equal the per-task loop's exactly (so runs keep their records), for whole tasks,
    per-task mini-batches, split ones that leave a task out, and after a new task is stored."""
    import numpy as np

    from limode.learners.limode import replay_picks

    top_any, context = context == "top_any", context is True
    b = LiMoEAM(torch.nn.Linear(16, 8), rank=4, top_k=2, context_dim=6 if context else None,
                routing="top_any" if top_any else "top_k", dyn_dim=5 if top_any else None)
    rng = np.random.default_rng(0)

    def store(m):
        b.remember(torch.randn(m, 16), d=torch.randn(m, 5) if top_any else None,
                   ctx=torch.randn(1, 6).expand(m, -1) if context else None)

    for m in [40, 7, 65, 30]:
        b.add_expert()
        store(m)
    b.add_expert()
    with torch.no_grad():
        b.router.add_(torch.randn_like(b.router))
        if context:
            b.context_router.add_(torch.randn_like(b.context_router))
        if top_any:
            b.threshold.weight.add_(torch.randn_like(b.threshold.weight))
    params = [p for p in b.router_parameters() if p.requires_grad]
    sizes = b.memory_sizes()
    empty = torch.tensor([], dtype=torch.long)
    cases = [None, [None] * 4, replay_picks(sizes, 16, False, rng), replay_picks(sizes, 3, True, rng),
             replay_picks(sizes, 256, True, rng), [torch.tensor([1, 1]), None, None, empty], [empty, empty, None, empty]]
    assert any(p is not None and p.numel() == 0 for p in cases[3])  # 3 rows over 4 tasks: one left out
    for picks in cases:
        new, old = b.replay_loss(picks, kind), _replay_loss_per_task(b, picks, kind)
        assert torch.equal(new, old)
        assert torch.equal(b.replay_loss(b.replay_rows(picks), kind), new)  # rows made once, as LiMoDE does
        # (the cross-entropy replay does not read top-any's threshold: no gradient there)
        for g_new, g_old in zip(torch.autograd.grad(new, params, allow_unused=True),
                                torch.autograd.grad(old, params, allow_unused=True)):
            assert (g_new is None and g_old is None) or torch.equal(g_new, g_old)
    store(9)  # a fifth task: the concatenated memory is rebuilt
    assert torch.equal(b.replay_loss(None, kind), _replay_loss_per_task(b, None, kind))
    b.memory[0] = (b.memory[0][0] * 2, b.memory[0][1], b.memory[0][2])  # an entry replaced in place: rebuilt too
    assert torch.equal(b.replay_loss(None, kind), _replay_loss_per_task(b, None, kind))
    with pytest.raises(IndexError, match="outside its task's memory"):
        b.replay_loss([torch.tensor([40]), None, None, None, None], kind)  # task 0 holds rows 0..39
    other = LiMoEAM(torch.nn.Linear(16, 8), rank=4, top_k=2)  # rows made for another memory are refused
    other.add_expert()
    other.remember(torch.randn(40, 16))
    with pytest.raises(ValueError, match="rows per task"):
        other.replay_loss(b.replay_rows(None), kind)
    assert "_replay_cat" not in b.__getstate__()  # the concatenated copy is not pickled
    assert float(b.replay_loss([empty] * 5, kind)) == 0.0
    b.clear_memory()
    assert b.replay_loss(None, kind).item() == 0.0 and b._replay_cat is None


def test_replay_memory_is_held_once_as_views_of_its_concatenated_copy():
    """After L_RS has concatenated the memory, each stored task's entry is a view of that copy
    (the same values, one copy in RAM); a task stored later is appended, and the next L_RS
    rebuilds the copy with the new task and views it again."""
    import pickle

    b = LiMoEAM(torch.nn.Linear(16, 8), rank=4, top_k=2, routing="top_any", dyn_dim=5)

    def storages():
        return {t.untyped_storage().data_ptr() for entry in b.memory for t in entry if t is not None}

    for m in [400, 70, 650]:
        b.add_expert()
        b.remember(torch.randn(m, 16), d=torch.randn(m, 5))
    b.add_expert()
    before = [tuple(None if t is None else t.clone() for t in entry) for entry in b.memory]
    nbytes = b.memory_bytes()
    loss = b.replay_loss()
    x_all, d_all, t_all = b._memory_cat()[:3]
    assert storages() == {t.untyped_storage().data_ptr() for t in (x_all, d_all, t_all)}
    for entry, old in zip(b.memory, before):
        assert all(torch.equal(a, o) for a, o in zip(entry, old))
    assert b.memory_bytes() == nbytes and b.memory_sizes() == [400, 70, 650]
    b.remember(torch.randn(90, 16), d=torch.randn(90, 5))
    assert len(storages()) == 3 + 3  # the new task's own tensors until the next L_RS
    b.replay_loss()
    cat = b._replay_cat
    b.replay_loss()
    assert b._replay_cat is cat  # rebuilt once, then cached
    x_all = b._memory_cat()[0]
    assert len(storages()) == 3 and x_all.shape[0] == 400 + 70 + 650 + 90
    assert torch.equal(b.memory[3][0], x_all[-90:])
    # pickled (a run's resume state), each entry carries its own rows, not the whole copy: the same
    # values and L_RS come back, and the pickle is about the memory's size, not tasks x that size
    blob = pickle.dumps(b)
    empty = pickle.loads(blob)
    empty.clear_memory()
    assert len(blob) < len(pickle.dumps(empty)) + 1.2 * sum(b.memory_bytes())
    again = pickle.loads(blob)
    assert all(torch.equal(a, o) for entry, other in zip(again.memory, b.memory) for a, o in zip(entry, other))
    assert torch.equal(again.replay_loss(), b.replay_loss()) and loss.item() >= 0
    assert all(t.is_contiguous() for entry in pickle.loads(blob).memory for t in entry if t is not None)


def test_a_copy_for_inference_leaves_the_replay_memory_out():
    """Pickled inside memory_left_out (what rollout workers receive) a LiMoEAM layer carries its
    weights and computes what the original does, without the stored router inputs; outside, the
    memory travels (a run's resume state)."""
    import contextlib
    import io

    from limode.moe.limoeam import memory_left_out

    b = bank(top_k=2)
    for _ in range(3):
        b.add_expert()
        b.remember(torch.randn(500, 16))
    b.replay_loss()  # the entries are views of the concatenated copy now

    def saved(ctx) -> tuple[int, LiMoEAM]:
        buf = io.BytesIO()
        with ctx:
            torch.save(b, buf)
        return buf.tell(), torch.load(io.BytesIO(buf.getvalue()), weights_only=False)

    before = [e for e in b.memory]
    small, worker = saved(memory_left_out(b))
    assert all(x is y for x, y in zip(b.memory, before)) and len(b.memory) == 3  # the same entries back
    full, resumed = saved(contextlib.nullcontext())
    assert worker.memory == [] and resumed.memory_sizes() == [500, 500, 500]
    assert full - small > 0.9 * sum(b.memory_bytes())
    x = torch.randn(4, 7, 16)
    b.eval(), worker.eval()
    with torch.no_grad():
        assert torch.equal(worker(x), b(x))
    assert b.memory_sizes() == [500, 500, 500]  # the original keeps its memory


def test_frozen_router_and_shared_expert_ablations():
    b = bank(frozen_router=True)
    b.add_expert()
    b.add_expert()
    assert not b.router.requires_grad
    s = bank(shared_expert=True)
    for _ in range(3):
        s.add_expert()
    assert s.n_experts == 1 and s.A_new.requires_grad and s.A_old.shape[1] == 0
    torch.testing.assert_close(s.coefficients(torch.randn(4, 16)), torch.ones(4, 1))


def test_task_lora_uses_the_oracle_task_id():
    t = TaskLoRA(torch.nn.Linear(16, 8), rank=4)
    for _ in range(3):
        t.add_expert()
    randomize(t)
    x = torch.randn(5, 16)
    for j in range(3):
        t.active = j
        A, B = t.expert(j)
        torch.testing.assert_close(t(x), t.base(x) + x @ A @ B, rtol=1e-4, atol=1e-5)
    t.active = 3
    with pytest.raises(IndexError, match="task id 3"):
        t(x)


def test_task_query_init_makes_the_new_expert_win_on_its_task():
    b = bank(top_k=2)
    for _ in range(3):
        b.add_expert()
    with torch.no_grad():
        b.router.mul_(10)  # long-trained old queries with large logits
    x = torch.randn(200, 16) + 2.0  # the new task's router inputs
    b.add_expert()
    b.init_query_from(x)
    top1 = b.router_logits(x).argmax(-1)
    assert (top1 == 3).float().mean() >= 0.85
    C = b.coefficients(x)
    assert ((C[:, 3] > 0).float().mean()) >= 0.85  # the new expert is in the top-2 mixture
    # a margin m (LiMoDE+'s new_share) raises the new logit by exactly m on the token of median
    # projection onto the new query (by m * its projection / the median's on the others), the old
    # logits unchanged: the new expert's share of a top-2 softmax there grows by that margin
    proj = x @ (b.router[:, 3] / b.router[:, 3].norm())
    mid = int((proj - proj[proj > 1e-6].median()).abs().argmin())
    before = b.router_logits(x).detach()
    m = math.log(0.9 / 0.1)
    b.init_query_from(x, margin=m)
    after = b.router_logits(x).detach()
    torch.testing.assert_close(after[:, :3], before[:, :3])
    assert after[mid, 3] - before[mid, 3] == pytest.approx(m, rel=1e-4)
    assert (after[proj > 0, 3] > before[proj > 0, 3]).all()


def test_fused_inference_path_matches_training_path_and_follows_weight_updates():
    """Without autograd the layer runs on cached fused weights; they must equal the per-expert
    formula and be rebuilt when an optimiser changes a weight in place."""
    b = bank(top_k=2)
    for _ in range(4):
        b.add_expert()
    randomize(b)
    b.eval()
    x = torch.randn(9, 16)
    C = b.coefficients(x)
    ref = b.base(x) + sum(C[:, j:j + 1] * (x @ b.expert(j)[0] @ b.expert(j)[1]) for j in range(4))
    with torch.no_grad():
        torch.testing.assert_close(b(x), ref, rtol=1e-4, atol=1e-5)
        b.B_new.add_(1.0)  # in place, as AdamW's step does
        b.router.mul_(-1.0)
        C = b.coefficients(x)
        ref = b.base(x) + sum(C[:, j:j + 1] * (x @ b.expert(j)[0] @ b.expert(j)[1]) for j in range(4))
        torch.testing.assert_close(b(x), ref, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("n", [3, 20])
def test_inference_after_a_fused_optimiser_step_uses_the_new_weights(n):
    """AdamW(fused=True) changes weights without bumping their version counters: after a training
    step (module in train mode), eval-mode inference must not serve the old cached weights (the
    fused ones; with 20 experts the gathered path's stacked ones)."""
    b = bank(top_k=2)
    for _ in range(n):
        b.add_expert()
    randomize(b)
    x = torch.randn(9, 16)
    b.eval()
    with torch.no_grad():
        before = b(x)  # builds the fused cache
    opt = torch.optim.AdamW([p for p in b.parameters() if p.requires_grad], lr=0.5, fused=True)
    b.train()
    b(x).pow(2).sum().backward()
    opt.step()
    b.eval()
    C = b.coefficients(x)
    ref = b.base(x) + sum(C[:, j:j + 1] * (x @ b.expert(j)[0] @ b.expert(j)[1]) for j in range(n))
    with torch.no_grad():
        after = b(x)
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, ref.detach(), rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("n,top_k,frozen_router", [(2, 2, False), (4, 2, False), (4, 1, False), (5, 3, True)])
def test_training_path_equals_the_per_expert_formula_in_value_and_gradient(n, top_k, frozen_router):
    """The training forward (all experts as concatenated rank slices, one weighted matmul pair)
    must give the same output and the same gradients as sum_j C_j(x) B_j A_j x computed expert by
    expert, also after an in-place change of a frozen weight and after the next add_expert."""
    b = bank(top_k=top_k, frozen_router=frozen_router)
    for _ in range(n):
        b.add_expert()
    randomize(b)
    x = torch.randn(3, 7, 16, requires_grad=True)

    def reference():
        xf = x.reshape(-1, 16)
        C = b.coefficients(xf)
        y = b.base(xf) + sum(C[:, j:j + 1] * (xf @ b.expert(j)[0] @ b.expert(j)[1]) for j in range(b.n_experts))
        return y.reshape(3, 7, 8)

    trained = [p for p in (x, b.A_new, b.B_new, b.router) if p.requires_grad]
    for step in range(3):
        b.train()
        out, ref = b(x), reference()
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
        w = torch.randn_like(out)
        g_out = torch.autograd.grad((out * w).sum(), trained)
        g_ref = torch.autograd.grad((ref * w).sum(), trained)
        for a, c in zip(g_out, g_ref):
            torch.testing.assert_close(a, c, rtol=1e-4, atol=1e-5)
        with torch.no_grad():
            if step == 0:
                b.A_old.mul_(-0.5)  # an in-place edit of a frozen expert: the cache must follow
            else:
                b.add_expert()
                randomize(b)
        trained = [p for p in (x, b.A_new, b.B_new, b.router) if p.requires_grad]


def test_softmax_rows_equals_torch_softmax_in_value_and_gradient():
    from limode.moe.dymoes import softmax_rows

    torch.manual_seed(0)
    for k in (1, 2, 5, 10):
        x = (torch.randn(300, k) * 3).requires_grad_()
        g = torch.randn(300, k)
        a = torch.softmax(x, -1)
        b = softmax_rows(x)
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-7)
        ga, = torch.autograd.grad(a, x, g)
        gb, = torch.autograd.grad(b, x, g)
        torch.testing.assert_close(gb, ga, rtol=1e-5, atol=1e-6)
    masked = torch.tensor([[0.5, float("-inf"), 1.0]])
    torch.testing.assert_close(softmax_rows(masked), torch.softmax(masked, -1))


def test_top_any_routing_activates_experts_above_the_dynamics_threshold():
    """routing="top_any": expert j is active on a token iff sigma(q_j . x) > 1 - sigma(M), M a learned
    map of the token's dynamics; C is the softmax over the active experts; more motion (a larger
    M here) activates more experts; none active leaves the pre-trained layer; the threshold
    learns through the straight-through sign; called without dynamics the layer uses top-k."""
    from limode.moe.routing import RoutingInputs

    torch.manual_seed(0)
    base = torch.nn.Linear(8, 6)
    layer = LiMoEAM(base, rank=2, top_k=1, routing="top_any", dyn_dim=4)
    for _ in range(4):
        layer.add_expert()
    with torch.no_grad():
        layer.B_old.normal_()
        layer.B_new.normal_()
        layer.threshold.weight.copy_(torch.tensor([[2.0, 0.0, 0.0, 0.0]]))  # M = 2 * dyn[0]
    x = torch.randn(5, 7, 8)  # (B, L, C_in)
    dyn = torch.zeros(5, 7, 4)
    dyn[..., 0] = torch.linspace(-3, 3, 35).reshape(5, 7)
    y = layer(x, RoutingInputs(dyn=dyn))
    logits = x.reshape(-1, 8) @ layer.router
    M = 2 * dyn.reshape(-1, 4)[:, :1]
    active = torch.sigmoid(logits) > 1 - torch.sigmoid(M)
    K = active.sum(-1)
    assert K.min() == 0 and K.max() == 4  # from no expert to all of them
    assert (K[1:] >= K[:-1]).float().mean() > 0.6  # mostly more experts as motion grows
    C = torch.where(active, torch.softmax(logits.masked_fill(~active, float("-inf")), -1).nan_to_num(0.0),
                    torch.zeros_like(logits))
    dE = sum(C[:, j:j + 1] * (x.reshape(-1, 8) @ layer.expert(j)[0] @ layer.expert(j)[1]) for j in range(4))
    torch.testing.assert_close(y.reshape(-1, 6), base(x.reshape(-1, 8)) + dE, rtol=1e-5, atol=1e-5)
    none = K == 0
    torch.testing.assert_close(y.reshape(-1, 6)[none], base(x.reshape(-1, 8))[none])
    (y ** 2).sum().backward()
    assert layer.threshold.weight.grad.abs().sum() > 0  # straight-through: the threshold learns
    with torch.no_grad():  # the fused inference path routes the same way
        layer.eval()
        torch.testing.assert_close(layer(x, RoutingInputs(dyn=dyn)), y.detach(), rtol=1e-5, atol=1e-5)
        top1 = layer(x)  # no dynamics given: top-k (k=1)
        C1 = torch.zeros_like(logits).scatter_(-1, logits.argmax(-1, keepdim=True), 1.0)
        dE1 = sum(C1[:, j:j + 1] * (x.reshape(-1, 8) @ layer.expert(j)[0] @ layer.expert(j)[1]) for j in range(4))
        torch.testing.assert_close(top1.reshape(-1, 6), base(x.reshape(-1, 8)) + dE1, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="dyn_dim"):
        LiMoEAM(torch.nn.Linear(8, 6), routing="top_any")


def test_top_any_gates_a_single_expert_as_its_replay_memory_records_it():
    """With one expert (the first task), top-any still gates it by the threshold, and `remember`
    stores the coefficients the layer actually used."""
    from limode.moe.routing import RoutingInputs

    torch.manual_seed(0)
    layer = LiMoEAM(torch.nn.Linear(8, 6), rank=2, routing="top_any", dyn_dim=4)
    layer.add_expert()
    with torch.no_grad():
        layer.B_new.normal_()
        layer.threshold.weight.copy_(torch.tensor([[2.0, 0.0, 0.0, 0.0]]))
    x = torch.randn(1, 40, 8)
    dyn = torch.zeros(1, 40, 4)
    dyn[..., 0] = torch.linspace(-3, 3, 40)
    with torch.no_grad():
        y = layer(x, RoutingInputs(dyn=dyn))
    C = layer.coefficients(x[0], dyn[0])  # (40, 1)
    assert 0 < C.sum() < 40  # some tokens gated off
    A, B = layer.expert(0)
    torch.testing.assert_close(y[0], layer.base(x[0]) + C * (x[0] @ A @ B), rtol=1e-5, atol=1e-6)
    layer.remember(x[0], dyn[0])
    torch.testing.assert_close(layer.memory[0][2].float(), C, atol=1e-3, rtol=0)


@pytest.mark.parametrize("top_k", [1, 2, 3])
def test_grouped_path_equals_the_dense_path_in_value_and_gradient(top_k):
    """From GROUPED_MIN_EXPERTS experts on, a large enough call computes only each token's own
    experts; training and inference must give what the dense all-experts path gives, gradients
    included, with experts no token picks (empty groups) among them."""
    from limode.moe import limoeam

    b = bank(top_k=top_k)
    for _ in range(limoeam.GROUPED_MIN_EXPERTS + 4):
        b.add_expert()
    randomize(b)
    with torch.no_grad():
        b.router[:, 5] = -10.0  # on the inputs x > 0 below, expert 5 is nobody's choice
        b.router[:, -1] = b.router[:, -1].abs()  # and the trainable newest one often is
    x = torch.randn(64, 80, 16).abs().requires_grad_(True)
    n_rows = 64 * 80
    assert b.grouped(n_rows) and not b.grouped(3)  # chosen by size
    trained = (x, b.A_new, b.B_new, b.router)

    def run(grouped: bool):
        keep = limoeam.GROUPED_MIN_WORK
        limoeam.GROUPED_MIN_WORK = 0 if grouped else float("inf")
        try:
            b.train()
            out = b(x)
            g = torch.autograd.grad((out * w).sum(), trained)
            b.eval()
            with torch.no_grad():
                inf = b(x)
        finally:
            limoeam.GROUPED_MIN_WORK = keep
        return out, g, inf

    w = torch.randn(64, 80, 8)
    out_g, g_g, inf_g = run(True)
    out_d, g_d, inf_d = run(False)
    torch.testing.assert_close(out_g, out_d, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(inf_g, inf_d, rtol=1e-4, atol=1e-4)
    for i, (a, c) in enumerate(zip(g_g, g_d)):
        assert c.abs().sum() > 0 or (i == 3 and top_k == 1)  # top-1's coefficient is 1: no router gradient
        # a weight's gradient sums 5,120 tokens' terms, which the two paths add in another order:
        # the tolerance is fp32 rounding of such a sum, far below what a missing term would give
        torch.testing.assert_close(a, c, rtol=1e-3, atol=1e-4 * float(c.abs().max()))


def test_grouped_path_is_not_taken_below_its_expert_count_or_while_top_any_trains():
    from limode.moe import limoeam

    b = bank(top_k=2)
    for _ in range(limoeam.GROUPED_MIN_EXPERTS - 1):
        b.add_expert()
    assert not b.grouped(10 ** 9)  # the runs of 5 and 10 tasks keep the dense path, bit for bit
    b.add_expert()
    assert b.grouped(10 ** 9)
    t = LiMoEAM(torch.nn.Linear(16, 8), rank=4, routing="top_any", dyn_dim=3)
    for _ in range(limoeam.GROUPED_MIN_EXPERTS):
        t.add_expert()
    assert not t.grouped(10 ** 9)  # straight-through gradient to inactive experts
    with torch.no_grad():
        assert t.grouped(10 ** 9)


def test_routing_agreement_counts_stored_inputs_routed_to_their_stored_experts():
    b = bank(top_k=2)
    for _ in range(2):
        b.add_expert()
    e = torch.randn(200, 16)
    b.remember(e)
    assert b.routing_agreement() == [1.0]  # right after storing: every input as stored
    b.add_expert()
    with torch.no_grad():
        b.router[:, 2] = 0.0
        b.router[:, 2] += 100.0 * e.mean(0) / e.mean(0).norm()  # a new expert intrudes where e points
    share = b.routing_agreement()[0]
    C = b.coefficients(e)
    intruded = float((C[:, 2] > 0).float().mean())
    assert 0 < intruded and share == pytest.approx(1.0 - intruded, abs=1e-6)


def test_centred_query_init_starts_the_new_query_off_the_old_tasks_inputs():
    """Two tasks whose inputs share a large common direction: the task-mean init points the new
    query at it too, so it also wins on the old task's inputs; the centred init points it where
    the new task differs, and it stays out of the old task's top-1."""
    torch.manual_seed(0)
    common, a, c = torch.zeros(16), torch.zeros(16), torch.zeros(16)
    common[0], a[1], c[2] = 5.0, 1.0, 1.0
    old_x = common + a + 0.1 * torch.randn(300, 16)
    new_x = common + c + 0.1 * torch.randn(300, 16)
    wins = {}
    for init in ("task", "centred"):
        b = bank(top_k=1)
        b.add_expert()
        with torch.no_grad():
            b.router[:, 0] = (common + a) / (common + a).norm()
        b.remember(old_x)
        b.add_expert()
        b.init_query_from(new_x, centre=b.memory_mean() if init == "centred" else None)
        C_old, C_new = b.coefficients(old_x), b.coefficients(new_x)
        wins[init] = (float((C_old[:, 1] > 0).float().mean()), float((C_new[:, 1] > 0).float().mean()))
    assert wins["task"][0] > 0.2  # the plain init takes over part of the old task's inputs
    assert wins["centred"][0] < 0.1 < wins["task"][0] and wins["centred"][1] > 0.5


def test_grouped_path_under_bf16_autocast_matches_the_dense_path():
    """`limode bench` runs the GPU in bf16 autocast: the grouped path must cast by hand (grouped
    matmuls have no autocast rule) and agree with the dense path under the same autocast."""
    from limode.moe import limoeam

    torch.manual_seed(0)
    b = LiMoEAM(torch.nn.Linear(16, 16), rank=8, top_k=2)
    for _ in range(limoeam.GROUPED_MIN_EXPERTS + 2):
        b.add_expert()
    randomize(b)
    x = torch.randn(32, 256, 16)
    outs = {}
    for grouped in (True, False):
        keep = limoeam.GROUPED_MIN_WORK
        limoeam.GROUPED_MIN_WORK = 0 if grouped else float("inf")
        try:
            with torch.autocast("cpu", dtype=torch.bfloat16):
                assert b.grouped(x.shape[0] * x.shape[1]) is grouped
                b.train()
                y = b(x)
                y.float().sum().backward()
                b.eval()
                with torch.no_grad():
                    outs[grouped] = (y.float(), b(x).float(), b.B_new.grad.clone())
                b.B_new.grad = None
        finally:
            limoeam.GROUPED_MIN_WORK = keep
    for a, c in zip(outs[True], outs[False]):
        torch.testing.assert_close(a, c, rtol=0.05, atol=0.05)


def test_centred_init_falls_back_to_the_task_mean_when_the_difference_cannot_win():
    """Logits have no bias: when the new task's tokens project negatively on (its mean - the old
    mean), the centred direction cannot make its query win; the task-mean direction is used."""
    torch.manual_seed(0)
    common, c = torch.zeros(16), torch.zeros(16)
    common[0], c[2] = 1.0, 1.0
    b = bank(top_k=1)
    b.add_expert()
    b.remember(10.0 * common + 0.1 * torch.randn(300, 16))
    b.add_expert()
    new_x = 5.0 * common + c + 0.1 * torch.randn(300, 16)
    before = b.router[:, 1].detach().clone()
    b.init_query_from(new_x, centre=b.memory_mean())
    assert not torch.equal(b.router[:, 1], before)  # not left at its random start
    assert float((b.coefficients(new_x)[:, 1] > 0).float().mean()) > 0.5


@pytest.mark.parametrize("k", [1, 2])
def test_top_rows_equals_topk_in_values_indices_and_gradient(k):
    """LiMoEAM's top-k by max passes (from GROUPED_MIN_EXPERTS experts on) picks what topk picks,
    and never one expert twice when a row has fewer finite logits than k (expert_limit = 1)."""
    from limode.moe import limoeam

    torch.manual_seed(0)
    n = limoeam.GROUPED_MIN_EXPERTS + 84
    logits = torch.randn(300, n, requires_grad=True)
    w = torch.randn(300, k)
    got, want = limoeam.top_rows(logits, k), logits.topk(k, dim=-1)
    assert torch.equal(got[0], want[0]) and torch.equal(got[1], want[1])
    g_got = torch.autograd.grad((got[0] * w).sum(), logits)[0]
    g_want = torch.autograd.grad((want[0] * w).sum(), logits)[0]
    assert torch.equal(g_got, g_want)
    assert logits.numel() >= limoeam.TOP_ROWS_MIN  # the max passes, not topk
    where = torch.tensor([0, 5, n - 1, 0]).repeat(25)
    one = torch.full((100, n), float("-inf"))
    one[torch.arange(100), where] = 1.0  # one finite logit per row
    vals, ids = limoeam.top_rows(one, k)
    assert torch.equal(vals[:, 0], torch.ones(100)) and (ids[:, 0] == where).all()
    assert k == 1 or (ids[:, 0] != ids[:, 1]).all()


@pytest.mark.parametrize("routing", ["top_k", "top_any"])
def test_expert_limit_of_one_gives_the_first_expert_all_weight_with_many_experts(routing):
    """The forgetting probe routes as after task 1 (`expert_limit` = 1, top-2): with many experts
    the first expert's coefficient must still be 1 on every path (dense training, fused and
    gathered inference; top-any layers without published dynamics fall back to top-k)."""
    from limode.moe import limoeam

    torch.manual_seed(0)
    b = LiMoEAM(torch.nn.Linear(16, 16), rank=8, top_k=2, routing=routing, dyn_dim=4 if routing == "top_any" else None)
    for _ in range(limoeam.GROUPED_MIN_EXPERTS + 2):
        b.add_expert()
    randomize(b)
    b.expert_limit = 1
    x = torch.randn(4, 128, 16)  # enough logits for top_rows' max passes
    assert x.numel() // 16 * b.n_experts >= limoeam.TOP_ROWS_MIN
    C = b.coefficients(x.reshape(-1, 16))
    assert torch.equal(C[:, 0], torch.ones(512)) and C[:, 1:].abs().sum() == 0
    A, B = b.expert(0)
    want = b.base(x) + x @ A @ B
    b.train()
    torch.testing.assert_close(b(x), want, rtol=1e-5, atol=1e-5)
    b.eval()
    with torch.no_grad():
        torch.testing.assert_close(b(x), want, rtol=1e-5, atol=1e-5)


def test_grouped_top_any_inference_equals_the_dense_path():
    """Top-any inference with many experts takes the grouped path from the dense coefficients
    (its gates are not a fixed k per token): equal to the all-experts path."""
    from limode.moe import limoeam
    from limode.moe.routing import RoutingInputs

    torch.manual_seed(0)
    b = LiMoEAM(torch.nn.Linear(16, 16), rank=8, routing="top_any", dyn_dim=4)
    for _ in range(limoeam.GROUPED_MIN_EXPERTS + 3):
        b.add_expert()
    randomize(b)
    x, dyn = torch.randn(8, 64, 16), torch.randn(8, 64, 4)
    outs = []
    for work in (0, float("inf")):
        keep = limoeam.GROUPED_MIN_WORK
        limoeam.GROUPED_MIN_WORK = work
        try:
            with torch.no_grad():
                assert b.grouped(8 * 64) is (work == 0)
                outs.append(b.mix(x.reshape(-1, 16), b.base(x.reshape(-1, 16)), RoutingInputs(dyn=dyn)))
        finally:
            limoeam.GROUPED_MIN_WORK = keep
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-5, atol=1e-5)
    assert (outs[0] - b.base(x.reshape(-1, 16))).abs().max() > 0.1  # the experts do contribute
