"""Every registered learner meets the same contract on a real policy and real demo windows."""
import copy

import numpy as np
import pytest
import torch

from limode.config import DyMoESConfig, PolicyConfig, RunConfig, TrainConfig
from limode.data import Demos, Episode, WindowDataset
from limode.learners import available, get_learner, make_learner
from limode.moe import LiMoEAM, TaskLoRA, banks
from limode.policy import Policy

SHAPES = {"proprio": (4,), "object": (35,)}


def demos(seed):
    rng = np.random.default_rng(seed)
    eps = [Episode({k: rng.normal(size=(12, *s)).astype(np.float32) for k, s in SHAPES.items()},
                   np.tanh(rng.normal(size=(12, 4))).astype(np.float32)) for _ in range(3)]
    return Demos(f"task{seed}", f"do task {seed}", eps)


def cfg():
    return RunConfig(policy=PolicyConfig(embed_dim=16, n_layers=2, n_heads=2, history=3, language="onehot"),
                     learners={"limode": {"rank": 2, "replay_tokens": 16, "replay_epochs": 2}, "tail": {"rank": 2},
                               "er": {"memories_per_task": 8}, "packnet": {"post_prune_epochs": 1}},
                     lifelong=TrainConfig(epochs=1, lr=1e-2))


def make(name):
    c = cfg()
    cls = get_learner(name)
    pcfg = c.policy if cls.backbone == "dense" else PolicyConfig(**{**c.policy.__dict__, "moe": DyMoESConfig()})
    torch.manual_seed(0)
    return make_learner(name, Policy(pcfg, SHAPES, 4, 3), c), c


def test_registry_lists_all_methods():
    assert set(available()) >= {"seqft", "er", "tail", "limode", "multitask"}
    with pytest.raises(ValueError, match="unknown method 'no-such-method'"):
        get_learner("no-such-method")


@pytest.mark.parametrize("name", available())  # every registered learner, a new one included
def test_learner_contract(name):
    learner, c = make(name)
    ds = [demos(i) for i in range(2)]
    lang = np.eye(3, dtype=np.float32)[:2]
    frozen_before = {k: v.clone() for k, v in learner.policy.state_dict().items()}
    for k in range(2):
        data = learner.training_data(k, ds, lang, c.policy.history, list(SHAPES))
        assert isinstance(data, WindowDataset)
        learner.start_task(k, data)
        rng = np.random.default_rng(0)
        losses = [learner.observe(b)["loss"] for _ in range(3) for b in data.epoch(8, rng)]
        assert np.isfinite(losses).all()
        learner.end_task(k, data)
        pol = learner.policy_for_task(0)
        obs = {key: torch.zeros(1, 3, *s) for key, s in SHAPES.items()}
        assert pol.select_action(obs, torch.as_tensor(lang[:1])).shape == (1, 4)
    assert 0 < learner.trainable_params() <= learner.total_params()
    if name in ("tail", "limode"):  # adapters only: every pre-trained weight is unchanged
        state = learner.policy.state_dict()
        for key, old in frozen_before.items():
            if key.rsplit(".", 1)[-1] in ("A_old", "B_old", "A_new", "B_new", "router"):
                continue  # the lifelong experts themselves
            new_key = key if key in state else key.replace(".weight", ".base.weight").replace(".bias", ".base.bias")
            torch.testing.assert_close(state[new_key], old, msg=f"{name} changed pre-trained weight {key}")
        kind = TaskLoRA if name == "tail" else LiMoEAM
        assert all(b.n_experts == 2 for b in banks(learner.policy, kind))
        assert learner.trainable_params() < learner.total_params() / 2
    if name in ("er", "limode"):
        rb = learner.replay_bytes_per_task()
        assert len(rb) == 2 and all(b > 0 for b in rb)


def _fit(learner, data, k, epochs=3, seed=0):
    """Task k's training epochs, without end_task."""
    learner.start_task(k, data)
    rng = np.random.default_rng(seed)
    for epoch in range(1, epochs + 1):
        learner.start_epoch(epoch)
        for batch in data.epoch(8, rng):
            learner.observe(batch)


def _train(learner, data, k, epochs=3, seed=0):
    _fit(learner, data, k, epochs, seed)
    learner.end_task(k, data)


def test_ewc_penalty_pulls_towards_the_old_weights():
    ds = [demos(i) for i in range(2)]
    lang = np.eye(3, dtype=np.float32)[:2]
    ewc, c = make("ewc")
    c.learners["ewc"].weight = 1e4
    data0 = ewc.training_data(0, ds, lang, 3, list(SHAPES))
    _train(ewc, data0, 0)
    assert float(ewc.penalty().detach()) == 0.0  # at the anchor
    assert all(bool((f >= 0).all()) for f in ewc.fisher.values()) and any(float(f.sum()) > 0 for f in ewc.fisher.values())
    # its gradient points back to the anchor wherever the Fisher is non-zero
    name, p = next((n, p) for n, p in ewc.policy.named_parameters() if float(ewc.fisher[n].max()) > 0)
    with torch.no_grad():
        p.add_(0.1)
    ewc.policy.zero_grad()
    ewc.penalty().backward()
    nz = ewc.fisher[name] > 0
    assert bool((p.grad[nz] > 0).all())  # descent moves p down, towards anchor = p - 0.1
    with torch.no_grad():
        p.sub_(0.1)
    # from the same start, task 1 moves the important weights less under EWC than under SeqFT
    seq = make_learner("seqft", copy.deepcopy(ewc.policy), c)
    anchor, fisher = ewc.anchor, ewc.fisher
    data1 = ewc.training_data(1, ds, lang, 3, list(SHAPES))
    torch.manual_seed(1)
    _train(ewc, data1, 1)
    torch.manual_seed(1)
    _train(seq, data1, 1)

    def moved(pol):
        return sum(float((fisher[n] * (q.detach() - anchor[n]) ** 2).sum()) for n, q in pol.named_parameters())

    assert moved(ewc.policy) < 0.5 * moved(seq.policy)


def test_packnet_old_tasks_outputs_stay_bit_identical():
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    pn, c = make("packnet")
    batch = WindowDataset([ds[0]], lang[:1], 3, list(SHAPES)).batch(np.arange(10))
    outs = []
    for k in range(3):
        _train(pn, pn.training_data(k, ds, lang, 3, list(SHAPES)), k, epochs=2, seed=k)
        with torch.no_grad():
            outs.append(pn.policy_for_task(0).eval().distribution(batch["obs"], batch["lang"]))
        owned = sum(int((o == k + 1).sum()) for o in pn.owner.values())
        free_before = sum(int((o == 0).sum()) + int((o == k + 1).sum()) for o in pn.owner.values())
        # 75 % of the task's weights freed again (more when weights it never moved tie at 0)
        assert 0 < owned / free_before <= 0.26 and (k > 0 or abs(owned / free_before - 0.25) < 0.01)
    for later in outs[1:]:
        for x, y in zip(outs[0], later):
            assert torch.equal(x, y)  # task 0 as it was learned, after tasks 1 and 2
    with torch.no_grad():  # the full network (every task's weights) is not what task 0 was evaluated with
        full = pn.policy.eval().distribution(batch["obs"], batch["lang"])
    assert not torch.equal(full[0], outs[0][0])


def test_packnet_checkpoint_rebuilds_every_tasks_network(tmp_path):
    """The task masks travel in the checkpoint: `select_task` on the loaded policy gives each
    task's network as the learner evaluated it (what `limode eval` and `limode serve` run)."""
    from limode.checkpoint import checkpoint_learner, load_checkpoint, save_checkpoint

    ds = [demos(i) for i in range(2)]
    lang = np.eye(3, dtype=np.float32)
    pn, c = make("packnet")
    for k in range(2):
        _train(pn, pn.training_data(k, ds, lang, 3, list(SHAPES)), k, epochs=1, seed=k)
    save_checkpoint(pn.policy, tmp_path, pn.adapter_spec(), tasks=["a", "b"])
    policy, spec = load_checkpoint(tmp_path)
    learner = checkpoint_learner(spec)
    assert learner.needs_task_id() and spec["adapters"]["kind"] == "packnet"
    select_task = learner.select_task
    batch = WindowDataset([ds[1]], lang[1:2], 3, list(SHAPES)).batch(np.arange(8))
    with torch.no_grad():
        for j in range(2):
            want = pn.policy_for_task(j).eval().distribution(batch["obs"], batch["lang"])
            got = select_task(policy, j).eval().distribution(batch["obs"], batch["lang"])
            for x, y in zip(want, got):
                assert torch.equal(x, y)
        a = select_task(policy, 0).distribution(batch["obs"], batch["lang"])[0]
        assert not torch.equal(a, select_task(policy, 1).distribution(batch["obs"], batch["lang"])[0])


def test_l2m_selects_its_key_from_the_instruction_alone():
    import io

    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    l2m, c = make("l2m")
    for k in range(3):
        _train(l2m, l2m.training_data(k, ds, lang, 3, list(SHAPES)), k, epochs=2, seed=k)
    # every task's instruction picks that task's modulator; policy_for_task ignores the id
    assert [l2m.selected(lang[j]) for j in range(3)] == [0, 1, 2]
    near = lang[1] + 0.3 * lang[2]  # an instruction nearest task 1's
    assert l2m.selected(near) == 1
    batch = WindowDataset([ds[2]], lang[2:3], 3, list(SHAPES)).batch(np.arange(6))
    pol = l2m.policy_for_task(0).eval()
    with torch.no_grad():
        got = pol.distribution(batch["obs"], batch["lang"])
        assert all(b.active == 2 for b in l2m.banks)  # chosen by the query, not by the id passed
        for b in l2m.banks:
            b.active = 0
        l2m.selector.force = 0
        forced = pol.distribution(batch["obs"], batch["lang"])
        l2m.selector.force = None
    assert not torch.equal(got[0], forced[0])
    buf = io.BytesIO()  # rollout workers receive the pickled policy: it selects there too
    torch.save(pol, buf)
    buf.seek(0)
    other = torch.load(buf, weights_only=False)
    with torch.no_grad():
        torch.testing.assert_close(other.distribution(batch["obs"], batch["lang"])[0], got[0], rtol=0, atol=0)


def test_l2m_checkpoint_rebuilds_with_its_keys(tmp_path):
    """The keys travel in the checkpoint: the loaded policy picks each task's modulator from the
    instruction alone, as the learner does (no task id: `limode eval` / `limode serve` need none)."""
    from limode.checkpoint import checkpoint_learner, load_checkpoint, save_checkpoint

    ds = [demos(i) for i in range(2)]
    lang = np.eye(3, dtype=np.float32)
    l2m, c = make("l2m")
    for k in range(2):
        _train(l2m, l2m.training_data(k, ds, lang, 3, list(SHAPES)), k, epochs=1, seed=k)
    save_checkpoint(l2m.policy, tmp_path, l2m.adapter_spec(), tasks=["a", "b"])
    policy, spec = load_checkpoint(tmp_path)
    learner = checkpoint_learner(spec)
    assert not learner.needs_task_id() and learner.per_instruction and spec["adapters"]["kind"] == "l2m"
    torch.testing.assert_close(policy.l2m_keys.keys, l2m.keys().detach())
    pol = l2m.policy_for_task(0).eval()
    policy.eval()
    with torch.no_grad():
        for j in range(2):
            batch = WindowDataset([ds[j]], lang[j:j + 1], 3, list(SHAPES)).batch(np.arange(6))
            want = pol.distribution(batch["obs"], batch["lang"])
            got = policy.distribution(batch["obs"], batch["lang"])
            for x, y in zip(want, got):
                assert torch.equal(x, y)


def test_multitask_trains_on_the_union():
    learner, c = make("multitask")
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    assert len(learner.training_data(2, ds, lang, 3, list(SHAPES))) == 3 * 3 * 12
    assert len(make_learner("seqft", learner.policy, c).training_data(2, ds, lang, 3, list(SHAPES))) == 3 * 12


def _limode_two_tasks(replay_epochs, perturb=False, epochs=3, post_replay_epochs=0, replay_split=False):
    """LiMoDE over two tasks; returns (learner, task-0 drift after task 1, outputs before/after end_task)."""
    learner, c = make("limode")
    c.learners["limode"].replay_split = replay_split
    c.learners["limode"].replay_epochs = replay_epochs
    c.learners["limode"].post_replay_epochs = post_replay_epochs
    c.learners["limode"].replay_batch = 4  # mini-batches of 4 of the 16 stored rows: 4 replay steps an epoch
    ds = [demos(i) for i in range(2)]
    lang = np.eye(3, dtype=np.float32)[:2]
    outs = []
    for k in range(2):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        learner.start_task(k, data)
        rng = np.random.default_rng(k)
        for epoch in range(1, epochs + 1):
            learner.start_epoch(epoch)
            if k == 1 and perturb and epoch == 1:
                with torch.no_grad():  # start task 2 with its query pulling task 0's tokens away
                    for b in learner.banks:
                        b.router[:, 1].add_(b.memory[0][0].float().mean(0) * 0.5)
            for batch in data.epoch(8, rng):
                info = learner.observe(batch)
            assert ("l_rs" in info) == (k == 1 and epoch <= replay_epochs)  # L_RS only in the replay epochs
        learner.policy.eval()
        batch = data.batch(np.arange(len(data)))
        state = {n: t.clone() for n, t in learner.policy.state_dict().items()}
        with torch.no_grad():
            before = learner.policy.distribution(batch["obs"], batch["lang"])
            learner.end_task(k, data)
            after = learner.policy.distribution(batch["obs"], batch["lang"])
        for n, t in learner.policy.state_dict().items():
            if not post_replay_epochs or k == 0 or not n.endswith("router"):
                assert torch.equal(t, state[n]), f"end_task changed {n}"
        outs.append((before, after))
    return learner, learner.router_drift(), outs


def test_limode_end_task_without_after_task_replay_only_stores_memory():
    """With limode.post_replay_epochs=0 the selected checkpoint is what later rows evaluate."""
    learner, drift, outs = _limode_two_tasks(replay_epochs=3)
    for before, after in outs:
        for x, y in zip(before, after):
            torch.testing.assert_close(x, y, rtol=0, atol=0)
    assert all(len(b.memory) == 2 for b in learner.banks)
    assert len(drift["coef_dist"]) == 2 and len(drift["own_in_topk"]) == 2
    assert drift["coef_dist"][1] < 1e-2 and drift["own_in_topk"][1] == 1.0  # task 2 just recorded (fp16 memory)


def test_after_task_replay_trains_only_the_routers_and_keeps_the_lowest_loss_epoch():
    """The after-task replay (paper: 10 epochs after each task) moves only router queries, over
    the memory of every task so far, and keeps the epoch whose L_RS on the whole memory is lowest:
    it pulls task 0's coefficients back after task 1 moved them, and task 1's stay near their
    stored values."""
    _, without, _ = _limode_two_tasks(replay_epochs=0, perturb=True, epochs=10)
    learner, with_post, _ = _limode_two_tasks(replay_epochs=0, perturb=True, epochs=10, post_replay_epochs=20)
    losses = with_post["post_replay_loss"]
    assert len(losses) == 20 and losses[-1] < 0.5 * losses[0] and learner.post_replay_losses == [losses]  # task 0 alone: one expert, nothing to do
    assert float(learner.replay_loss().detach()) == pytest.approx(min(losses), rel=1e-5)
    assert with_post["coef_dist"][0] < 0.5 * without["coef_dist"][0]
    assert with_post["coef_dist"][1] < 0.2 and with_post["own_in_topk"][1] >= 0.9


def test_memory_holds_one_router_input_per_training_window_that_reaches_the_loss():
    """The default memory: every training window gives one router input per layer (the paper's
    memory, not a sample); replay_tokens caps it; replay_windows stores a share of the windows."""
    learner, c = make("limode")
    c.learners["limode"].replay_tokens = 0
    ds = [demos(0)]
    data = learner.training_data(0, ds, np.eye(3, dtype=np.float32)[:1], 3, list(SHAPES))
    learner.start_task(0, data)
    learner.end_task(0, data)
    assert learner.banks[0].memory_sizes() == [len(data)] and len(data) == 36
    c.learners["limode"].replay_windows = 0.5
    c.learners["limode"].replay_tokens_per_window = 2
    assert all(x.shape[0] == 36 for x, _, _ in learner.router_inputs(data))  # 18 windows x 2 tokens
    c.learners["limode"].replay_tokens = 10
    assert all(x.shape[0] == 10 for x, _, _ in learner.router_inputs(data))


def test_replay_picks_per_task_or_split_over_the_stored_tasks():
    from limode.learners.limode import replay_picks

    rng = np.random.default_rng(0)
    sizes = [500, 3, 700, 900]
    # the default draws what LiMoDE drew before the option existed, and leaves the generator alike
    before = np.random.default_rng(7)
    expected = [torch.from_numpy(before.integers(0, m, 256)) if m > 256 else None for m in sizes]
    after = np.random.default_rng(7)
    got = replay_picks(sizes, 256, False, after)
    assert all((a is None and b is None) or torch.equal(a, b) for a, b in zip(got, expected))
    assert before.integers(0, 10 ** 9) == after.integers(0, 10 ** 9)
    per_task = replay_picks(sizes, 256, False, rng)  # the default: 256 rows from each task
    assert per_task[1] is None and [len(p) for i, p in enumerate(per_task) if i != 1] == [256] * 3
    for batch in (256, 6, 2):  # split: batch rows in all, batch // 4 or one more per task
        for _ in range(20):
            picks = replay_picks(sizes, batch, True, rng)
            counts = [sizes[i] if p is None else len(p) for i, p in enumerate(picks)]
            assert sum(counts) == batch or (picks[1] is None and sum(counts) <= batch)
            assert all(batch // 4 <= c <= batch // 4 + 1 for i, c in enumerate(counts) if picks[i] is not None)
            assert all(int(p.max()) < m for p, m in zip(picks, sizes) if p is not None and len(p))
    # every task is drawn alike: over many steps each gets its share of the odd rows
    got = np.zeros(4)
    for _ in range(400):
        got += [len(p) for p in replay_picks([10 ** 4] * 4, 2, True, rng)]
    assert got.sum() == 800 and got.min() > 150


def test_replay_epochs_count_from_each_tasks_first_epoch():
    _limode_two_tasks(replay_epochs=1, epochs=3)  # asserts L_RS in epoch 1 of task 2 only


def test_coefficient_replay_keeps_old_tasks_routing_while_the_next_task_trains():
    _, with_replay, _ = _limode_two_tasks(replay_epochs=10, perturb=True, epochs=10)
    _, without, _ = _limode_two_tasks(replay_epochs=0, perturb=True, epochs=10)
    assert without["coef_dist"][0] > 0.05  # the perturbation moved task 0's coefficients
    assert with_replay["coef_dist"][0] < 0.5 * without["coef_dist"][0]
    # split with one stored task draws the per-task mini-batch, the same rows: the same run
    learner, split, _ = _limode_two_tasks(replay_epochs=10, perturb=True, epochs=10, replay_split=True)
    assert split["coef_dist"] == with_replay["coef_dist"]
    assert [len(p) for p in learner.replay_picks()] == [2, 2]  # two tasks stored: 4 rows in all


def test_task_query_init_reads_the_old_models_router_inputs():
    """q_n is set from the inputs the model had before task n's query existed: it points along
    their mean, and on a token of median projection its logit tops the 90th percentile of the
    old experts' best logits, so the new expert is in the top-2 on most of its task's tokens."""
    learner, c = make("limode")
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(2):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        learner.start_task(k, data)
        for batch in data.epoch(8, np.random.default_rng(k)):
            learner.observe(batch)
        learner.end_task(k, data)
    data2 = learner.training_data(2, ds, lang, 3, list(SHAPES))
    learner.task = 2
    expected = learner.router_inputs(data2)
    learner.start_task(2, data2)
    for b, (x, _, _) in zip(learner.banks, expected):
        assert b.n_experts == 3
        mu = x.mean(0) / x.mean(0).norm()
        q = b.router[:, 2].detach()
        torch.testing.assert_close(q / q.norm(), mu, rtol=1e-4, atol=1e-5)
        best_old = (x @ b.router[:, :2].detach()).max(-1).values
        target = torch.quantile(best_old, 0.9).clamp(min=0)
        pos = x @ mu > 1e-6  # tokens on the mean's side; the median one's new logit tops the target
        assert (x[pos] @ q).median() >= target - 1e-5
        assert (b.coefficients(x)[:, 2] > 0).float().mean() >= 0.5


def test_observation_of_the_wrong_size_is_refused():
    pol = Policy(PolicyConfig(embed_dim=16, n_layers=2, n_heads=2, history=3, language="onehot"), SHAPES, 4, 3)
    obs = {"proprio": torch.zeros(1, 3, 4), "object": torch.zeros(1, 3, 30)}
    with pytest.raises(ValueError, match=r"observation 'object' has shape \(30,\) per step; the policy expects \(35,\)"):
        pol.select_action(obs, torch.zeros(1, 3))
    with pytest.raises(ValueError, match="observation key 'object' missing"):
        pol.select_action({"proprio": torch.zeros(1, 3, 4)}, torch.zeros(1, 3))


def test_limode_top_any_routing_trains_replays_and_rebuilds():
    """LiMoDE with limode.routing=top_any: the transformer's and head's layers route on the
    windows' dynamics (their thresholds train), the replay memory keeps each token's dynamics
    with its router input, and the checkpoint spec rebuilds the same layers."""
    from limode.policy.adapters import adapter_spec, rebuild_adapters

    c = cfg()
    c.learners["limode"].routing = "top_any"
    pcfg = PolicyConfig(**{**c.policy.__dict__, "moe": DyMoESConfig()})
    torch.manual_seed(0)
    learner = make_learner("limode", Policy(pcfg, SHAPES, 4, 3), c)
    ds = [demos(i) for i in range(2)]
    lang = np.eye(3, dtype=np.float32)[:2]
    for k in range(2):
        data = learner.training_data(k, ds, lang, c.policy.history, list(SHAPES))
        learner.start_task(k, data)
        before = {id(b): b.threshold.weight.detach().clone() for b in learner.banks}
        for batch in data.epoch(8, np.random.default_rng(k)):
            info = learner.observe(batch)
            assert np.isfinite(info["loss"])
        learner.end_task(k, data)
    moved = [b for b in learner.banks if not torch.equal(b.threshold.weight, before[id(b)])]
    in_transformer = [b for n, b in learner.policy.named_modules() if isinstance(b, LiMoEAM) and not n.startswith("encoders")]
    assert moved and {id(b) for b in moved} <= {id(b) for b in in_transformer}  # encoders route top-k
    with_dyn = [b for b in learner.banks if b.memory[0][1] is not None]
    assert {id(b) for b in with_dyn} == {id(b) for b in in_transformer}
    assert all(b.memory[1][1].shape == (b.memory[1][0].shape[0], c.policy.embed_dim) for b in with_dyn)
    assert float(learner.replay_loss().detach()) > 0  # task 2 moved the router: replay has work to do
    spec = adapter_spec(learner.policy)
    assert spec["routing"] == "top_any"
    fresh = Policy(pcfg, SHAPES, 4, 3)
    rebuild_adapters(fresh, spec)
    fresh.load_state_dict(learner.policy.state_dict())
    batch = next(data.epoch(8, np.random.default_rng(0)))
    learner.policy.eval()
    fresh.eval()
    with torch.no_grad():
        torch.testing.assert_close(fresh(batch)[0], learner.policy(batch)[0])


def test_er_memory_keeps_each_tasks_first_windows_as_libero_does():
    """er.memory=first (the default) stores a finished task's first memories_per_task windows,
    LIBERO's TruncatedSequenceDataset; er.memory=random draws them over all its windows."""
    ds = [demos(0)]
    lang = np.eye(3, dtype=np.float32)[:1]
    stored = {}
    for memory in ("first", "random"):
        learner, c = make("er")
        learner.config.memory = memory
        data = learner.training_data(0, ds, lang, 3, list(SHAPES))
        learner.end_task(0, data)
        stored[memory] = learner.memory
        first = data.batch(np.arange(8))
        same = torch.equal(learner.memory["actions"], first["actions"])
        assert same == (memory == "first")
    assert stored["random"]["actions"].shape == stored["first"]["actions"].shape


def test_forgetting_probe_restores_routing_group_by_group():
    """limode.probe_forgetting: with every layer group's routing put back to its state after
    task j the policy is exactly the one task j ended with (only routers change after a task);
    one group restored changes only that group; the routers are as before once the probe ends."""
    learner, c = make("limode")
    c.learners["limode"].probe_forgetting = True
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    data_of = lambda j: learner.training_data(j, ds, lang, 3, list(SHAPES))  # noqa: E731
    outputs = []
    probe_batch = data_of(0).batch(np.arange(12))
    for k in range(3):
        _train(learner, data_of(k), k, epochs=2, seed=k)
        learner.policy.eval()
        with torch.no_grad():
            outputs.append(learner.policy.distribution(probe_batch["obs"], probe_batch["lang"])[0].clone())
    assert len(learner.router_states) == 3
    before = {n: t.clone() for n, t in learner.policy.state_dict().items()}
    with torch.no_grad():
        with learner.routing_as_after(0):
            torch.testing.assert_close(learner.policy.distribution(probe_batch["obs"], probe_batch["lang"])[0], outputs[0])
        now = learner.policy.distribution(probe_batch["obs"], probe_batch["lang"])[0]
        assert not torch.allclose(now, outputs[0])
        with learner.routing_as_after(0, ["head"]):
            partly = learner.policy.distribution(probe_batch["obs"], probe_batch["lang"])[0]
        assert not torch.allclose(partly, now) and not torch.allclose(partly, outputs[0])
    for n, t in learner.policy.state_dict().items():
        assert torch.equal(t, before[n]), n
    calls = []
    probe = learner.probe(2, lambda j: calls.append(j) or 0.5, data_of)
    groups = set(learner.bank_groups)
    assert probe["after_task"] == 2 and [e["task"] for e in probe["old"]] == [0, 1]
    assert set(probe["old"][0]["group_restored"]) == groups == set(probe["old"][0]["input_drift"])
    assert len(calls) == 2 * (2 + len(groups))
    assert all(v >= 0 for e in probe["old"] for v in e["input_drift"].values())
    # the probe redraws the windows and tokens a task stored: with nothing moved since, no drift
    c.learners["limode"].post_replay_epochs = 0
    _train(learner, data_of(0), 3, epochs=1, seed=3)
    learner.task = 3
    now = learner.router_inputs(data_of(0))
    for b, (x, _, _) in zip(learner.banks, now):
        torch.testing.assert_close(x.half(), b.memory[3][0], rtol=0, atol=0)


def test_limode_plus_keeps_old_queries_frozen_through_training_and_after_task_replay():
    """limode_plus with old_queries=frozen: once a task ends its query never moves again (the
    task's epochs, the after-task replay, AdamW's decay); the new task's query does."""
    learner, c = make("limode_plus")
    assert learner.config.old_queries == "frozen" and learner.replay_kind == "ce"
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(3):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        old = [None if b.router is None else b.router.detach().clone() for b in learner.banks]  # after task k-1
        learner.start_task(k, data)
        new = [b.router[:, k].detach().clone() for b in learner.banks]
        rng = np.random.default_rng(k)
        for epoch in (1, 2):
            learner.start_epoch(epoch)
            for batch in data.epoch(8, rng):
                learner.observe(batch)
        learner.end_task(k, data)  # the after-task replay included
        if k:
            for b, o in zip(learner.banks, old):
                assert torch.equal(b.router[:, :k], o), "an old query moved"
            assert any(not torch.equal(b.router[:, k], q) for b, q in zip(learner.banks, new))  # the new one trains
    assert learner.post_replay_losses and all(np.isfinite(v) for h in learner.post_replay_losses for v in h)


def test_cross_entropy_replay_reaches_an_expert_outside_the_top_k():
    """The paper's L_RS (MSE on top-k coefficients) gives no gradient to a query whose expert has
    left the top-k; the cross-entropy on the dense softmax pulls it back."""
    torch.manual_seed(0)
    b = LiMoEAM(torch.nn.Linear(8, 8), rank=2, top_k=2)
    for _ in range(3):
        b.add_expert()
    e = torch.randn(64, 8) + 3.0  # inputs along one direction, as a task's are
    d = e.mean(0) / e.mean(0).norm()
    with torch.no_grad():
        b.router.copy_(torch.randn(8, 3) * 0.1)
        b.router[:, 0] = d  # expert 0 leads on the stored task's inputs
    b.remember(e)  # its coefficients over 3 experts, top-2 each
    with torch.no_grad():  # expert 0 now loses every top-2 place on the stored inputs
        b.router[:, 0] = -d
    assert (b.coefficients(e)[:, 0] == 0).all()
    grads = {}
    for kind in ("mse", "ce"):
        b.router.grad = None
        b.replay_loss(kind=kind).backward()
        grads[kind] = b.router.grad[:, 0].norm().item()
    assert grads["mse"] == 0.0 and grads["ce"] > 1e-3


def test_limode_plus_worst_task_keep_rule_never_ends_worse_than_the_task_left_it():
    """replay_keep=worst_task: the after-task replay ends in the state (the routers as the task
    left them, or an epoch's) whose worst task keeps the largest share of its stored routing, so
    that share never falls below the starting state's."""
    learner, c = make("limode_plus")
    learner.config.replay_keep = "worst_task"
    learner.config.post_replay_epochs = 4
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(3):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        _fit(learner, data, k, epochs=2, seed=k)
        if k:
            # what the replay starts from: the memory stored, the routers as training left them
            for b, (inputs, dyn, ctx) in zip(learner.banks, learner.router_inputs(data)):
                b.remember(inputs, dyn, ctx)
            start = -learner.replay_epoch_score(0.0)
            learner.post_replay()
            assert -learner.replay_epoch_score(0.0) >= start - 1e-9
            for b in learner.banks:
                b.memory.pop()  # end_task stores it again
                b.memory_instruction.pop()
        learner.end_task(k, data)


def test_limode_plus_instruction_routing_separates_tasks_by_their_instruction(tmp_path):
    """router_context=instruction: every LiMoEAM router reads W^T x + V^T l; V trains and its old
    columns freeze with the queries; the memory stores each task's instruction once; the
    checkpoint rebuilds the same layers and a cached-window rollout gives select_action's action;
    a batch of two instructions routes each sample by its own."""
    from limode.checkpoint import load_checkpoint, save_checkpoint
    from limode.policy.adapters import adapter_spec
    from limode.policy.rollout import RolloutPolicy

    learner, c = make("limode_plus")
    pcfg = PolicyConfig(**{**c.policy.__dict__, "moe": DyMoESConfig()})
    assert learner.config.router_context == "instruction"  # LiMoDE+'s default
    c.learners["limode_plus"].router_context = "none"
    assert make_learner("limode_plus", Policy(pcfg, SHAPES, 4, 3), c).banks[0].context_router is None  # LiMoDE's routing
    c.learners["limode_plus"].router_context = "instruction"
    torch.manual_seed(0)
    learner = make_learner("limode_plus", Policy(pcfg, SHAPES, 4, 3), c)
    assert all(b.context_dim == 3 for b in learner.banks)
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(3):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        old = [b.context_router.detach().clone() if b.context_router is not None else None for b in learner.banks]
        _train(learner, data, k, epochs=2, seed=k)
        assert all(b.context_router.shape == (3, k + 1) for b in learner.banks)
        if k:
            assert all(torch.equal(b.context_router[:, :k], o) for b, o in zip(learner.banks, old))
            assert any(b.context_router[:, k].abs().sum() > 0 for b in learner.banks)  # the new column trains
    b0 = learner.banks[0]
    assert len(b0.memory_instruction) == 3
    torch.testing.assert_close(b0.memory_instruction[2].float(), torch.tensor(lang[2]))
    assert np.isfinite(float(learner.replay_loss().detach()))
    spec = adapter_spec(learner.policy)
    assert spec["context_dim"] == 3
    save_checkpoint(learner.policy, tmp_path / "ck", spec)
    pol, _ = load_checkpoint(tmp_path / "ck")
    obs = {k: torch.randn(2, 3, *s) for k, s in SHAPES.items()}
    two = torch.as_tensor(lang[[0, 2]])
    with torch.no_grad():
        want = learner.policy.eval().select_action(obs, two)
        torch.testing.assert_close(pol.select_action(obs, two), want)
        for i in range(2):  # each sample of the batch routed by its own instruction
            one = {k: v[i:i + 1] for k, v in obs.items()}
            torch.testing.assert_close(pol.select_action(one, two[i:i + 1])[0], want[i], rtol=1e-5, atol=1e-6)
        rp = RolloutPolicy(pol, two)
        rp.observe({k: v[:, 0] for k, v in obs.items()})
        for t in (1, 2):
            rp.observe({k: v[:, t] for k, v in obs.items()})
        torch.testing.assert_close(rp.act(), want, rtol=1e-5, atol=1e-6)
        with pytest.raises(RuntimeError, match="routes on the instruction"):
            pol.act_from_tokens(rp.window)  # no instruction given: a clear error, not a silent default


def test_limode_plus_context_replay_moves_only_the_new_instruction_column():
    """replay_params=context: the after-task replay trains the new task's column of V alone, so
    no query moves in it (the new task's routing of its own tokens changes by one constant per
    instruction); the setting needs the instruction in the router."""
    from limode.learners.limode_plus import LiMoDEPlusConfig

    with pytest.raises(ValueError, match="needs router_context='instruction'"):
        LiMoDEPlusConfig(replay_params="context", router_context="none")
    learner, c = make("limode_plus")
    pcfg = PolicyConfig(**{**c.policy.__dict__, "moe": DyMoESConfig()})
    c.learners["limode_plus"].router_context = "instruction"
    c.learners["limode_plus"].replay_params = "context"
    c.learners["limode_plus"].post_replay_epochs = 3
    torch.manual_seed(0)
    learner = make_learner("limode_plus", Policy(pcfg, SHAPES, 4, 3), c)
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(3):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        _fit(learner, data, k, epochs=2, seed=k)
        queries = [b.router.detach().clone() for b in learner.banks]
        V = [b.context_router.detach().clone() for b in learner.banks]
        learner.end_task(k, data)
        assert all(torch.equal(b.router, q) for b, q in zip(learner.banks, queries)), "a query moved in the replay"
        assert all(torch.equal(b.context_router[:, :k], v[:, :k]) for b, v in zip(learner.banks, V))
        if k:  # the replay ran and moved the new column
            assert len(learner.post_replay_losses) == k
            assert any(not torch.equal(b.context_router[:, k], v[:, k]) for b, v in zip(learner.banks, V))


def _two_tasks_then_start_third(learner, epochs=2):
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(2):
        data = learner.training_data(k, ds, lang, 3, list(SHAPES))
        _fit(learner, data, k, epochs=epochs, seed=k)
        learner.end_task(k, data)
    return learner.training_data(2, ds, lang, 3, list(SHAPES))


def test_limode_plus_transfer_init_copies_the_old_expert_the_new_task_routes_to_most():
    """expert_init=transfer: in every layer the new expert starts as a copy of the old expert with
    the largest mean coefficient on the new task's router inputs (computed before the new expert
    existed); the zero init leaves it the zero map."""
    learner, c = make("limode_plus")
    learner.config.expert_init = "transfer"
    data = _two_tasks_then_start_third(learner)
    learner.task = 2  # the inputs start_task reads (router_inputs draws its windows by the task)
    inputs = learner.router_inputs(data)
    picks = []
    for b, (x, d, ctx) in zip(learner.banks, inputs):
        with torch.no_grad():
            picks.append(int(b.coefficients(x.float(), d, ctx).mean(0).argmax()))
    learner.start_task(2, data)
    for b, j in zip(learner.banks, picks):
        A, B = b.expert(j)
        assert b.n_experts == 3 and torch.equal(b.A_new, A) and torch.equal(b.B_new, B)
        assert B.abs().sum() > 0  # a trained expert, not the zero map
    learner, c = make("limode_plus")  # the default: the zero map
    data = _two_tasks_then_start_third(learner)
    learner.start_task(2, data)
    assert all(b.B_new.abs().sum() == 0 for b in learner.banks)


def test_limode_plus_new_share_starts_the_new_query_that_much_higher_in_every_layer():
    """new_share s: a new task's query in every layer is LiMoDE's init from the same inputs and old
    queries (computed here by its formula: the task's mean direction, scaled so that the token of
    median projection tops the 90 % quantile of the old experts' best logits, x 1.05) plus
    log(s / (1 - s)) / that median projection along it; the default 0.5 is LiMoDE's init bit for
    bit; a share outside (0, 1), or one no query init would apply, is refused."""
    import math

    from limode.learners.limode_plus import LiMoDEPlusConfig

    for share in (0.9, 0.5):
        learner, c = make("limode_plus")
        if share != 0.5:
            learner.config.new_share = share
        data = _two_tasks_then_start_third(learner)
        learner.task = 2  # the inputs start_task reads
        inputs = learner.router_inputs(data)
        learner.start_task(2, data)
        m = math.log(share / (1 - share))
        for b, (x, _, ctx) in zip(learner.banks, inputs):
            n, x = b.n_experts, x.float()
            mu = x.mean(0)
            mu = mu / mu.norm().clamp(min=1e-8)
            proj = x @ mu
            old = x @ b.router[:, : n - 1].detach()
            if ctx is not None:
                old = old + ctx.float() @ b.context_router[:, : n - 1].detach()
            med = proj[proj > 1e-6].median()
            scale = (torch.quantile(old.max(-1).values, 0.9).clamp(min=0.0) / med).clamp(min=1e-3)
            plain = mu * scale * 1.05  # LiMoDE's query, as computed before new_share existed
            got = b.router[:, -1].detach()
            if share == 0.5:
                assert torch.equal(got, plain)
            else:
                torch.testing.assert_close(got, plain + mu * (m / med), rtol=1e-5, atol=1e-7)
                assert (x @ got - x @ plain)[(proj - med).abs().argmin()] == pytest.approx(m, rel=1e-4)
    for bad in (0.0, 1.0):
        with pytest.raises(ValueError, match="new_share"):
            LiMoDEPlusConfig(new_share=bad)
    with pytest.raises(ValueError, match="query_init"):
        LiMoDEPlusConfig(new_share=0.9, query_init="random")


def test_limode_plus_expert_lr_ratio_puts_the_new_experts_b_in_its_own_group():
    """expert_lr_ratio (LoRA+): the new expert's B trains at ratio x lr, everything else at lr;
    ratio 1 is LiMoDE's single-group optimiser."""
    learner, c = make("limode_plus")
    learner.config.expert_lr_ratio = 16.0
    ds, lang = [demos(0)], np.eye(3, dtype=np.float32)
    data = learner.training_data(0, ds, lang, 3, list(SHAPES))
    learner.start_task(0, data)
    slow, fast = learner.opt.param_groups
    lr = c.lifelong.lr
    assert slow["lr"] == lr and fast["lr"] == 16.0 * lr
    assert {id(p) for p in fast["params"]} == {id(b.B_new) for b in learner.banks}
    assert not ({id(p) for p in slow["params"]} & {id(p) for p in fast["params"]})
    before = [b.B_new.detach().clone() for b in learner.banks]
    learner.observe(next(iter(data.epoch(8, np.random.default_rng(0)))))
    assert any(not torch.equal(b.B_new, o) for b, o in zip(learner.banks, before))
    default, _ = make("limode_plus")  # LiMoDE+'s default ratio, 4
    default.start_task(0, default.training_data(0, ds, lang, 3, list(SHAPES)))
    assert [g["lr"] for g in default.opt.param_groups] == [lr, 4.0 * lr]
    plain, _ = make("limode_plus")
    plain.config.expert_lr_ratio = 1.0  # LiMoDE's: one group
    plain.start_task(0, plain.training_data(0, ds, lang, 3, list(SHAPES)))
    assert len(plain.opt.param_groups) == 1


def test_replay_task_weights_weigh_each_tasks_mean_loss():
    """L_RS with task weights is the weighted mean of the tasks' own mean losses (weights
    normalised over the tasks present); equal weights give the unweighted loss bit for bit."""
    torch.manual_seed(0)
    b = LiMoEAM(torch.nn.Linear(8, 8), rank=2, top_k=2)
    for m in (10, 30, 5):
        b.add_expert()
        b.remember(torch.randn(m, 8))
    b.add_expert()
    with torch.no_grad():
        b.router.add_(torch.randn_like(b.router))
    for kind in ("mse", "ce"):
        per_task = []
        for t in range(3):
            picks = [torch.tensor([], dtype=torch.long)] * 3
            picks[t] = None
            per_task.append(b.replay_loss(picks, kind))
        w = [1.0, 1.0, 4.0]
        got = b.replay_loss(b.replay_rows(None, w), kind)
        torch.testing.assert_close(got, sum(wi * li for wi, li in zip(w, per_task)) / sum(w))
        assert torch.equal(b.replay_loss(b.replay_rows(None, [1.0] * 3), kind), b.replay_loss(None, kind))
    with pytest.raises(ValueError, match="expected 3 non-negative weights"):
        b.replay_rows(None, [1.0, 2.0])


def test_limode_plus_new_task_weight_in_the_after_task_replay():
    """replay_new_weight: the after-task replay's L_RS weighs the task just learned that many times
    an old task (the weights it uses), and the loss it keeps is that weighted loss."""
    learner, c = make("limode_plus")
    learner.config.replay_new_weight = 3.0
    learner.config.post_replay_epochs = 2
    data = _two_tasks_then_start_third(learner)
    assert learner.post_replay_task_weights() == [1.0, 3.0]
    weighted = float(learner.replay_loss(None, [1.0, 3.0]).detach())
    assert weighted == pytest.approx(min(learner.post_replay_losses[-1]), rel=1e-5)
    assert weighted != pytest.approx(float(learner.replay_loss().detach()), rel=1e-6)
    plain, _ = make("limode_plus")
    assert plain.post_replay_task_weights() is None


def test_diagnostics_are_protocols_of_the_learners_that_have_them():
    """The base learner has no diagnostics; ER and LiMoDE report their replay memory, LiMoDE (and
    LiMoDE+) its routing; the loop asks only those (the records of the others say none)."""
    from limode.learners.base import Learner, ReplayMemory, RoutingDiagnostics, replay_bytes

    assert not hasattr(Learner, "router_drift") and not hasattr(Learner, "probe")
    has = {name: (isinstance(make(name)[0], ReplayMemory), isinstance(make(name)[0], RoutingDiagnostics))
           for name in available()}
    assert has["er"] == (True, False) and has["limode"] == (True, True) and has["limode_plus"] == (True, True)
    assert has["seqft"] == (False, False) and has["tail"] == (False, False)
    assert replay_bytes(make("seqft")[0]) == []


def test_limode_plus_replay_anchor_adds_the_new_tasks_bc_loss_to_each_replay_step():
    """replay_anchor: an after-task replay step minimises L_RS plus anchor x the BC loss of a batch
    of the task just learned (drawn from the learner's generator); with a strong anchor the replay
    leaves the new task's BC loss lower than the plain replay does; 0 is LiMoDE's step."""
    from limode.engine.lifelong import bc_nll

    ds, lang = [demos(0), demos(1)], np.eye(3, dtype=np.float32)
    after = {}
    for anchor in (0.0, 100.0):
        learner, c = make("limode_plus")
        learner.config.replay_anchor = anchor
        learner.config.post_replay_epochs = 4
        for k in range(2):
            data = learner.training_data(k, ds, lang, 3, list(SHAPES))
            _fit(learner, data, k, epochs=3, seed=k)
            if k == 1:
                picks = learner.replay_picks()
                plain = learner.post_replay_step_loss(picks, None)
                learner._anchor = data
                learner.policy.eval()  # (no dropout masks: the two forwards below must be the same)
                state = learner.rng.bit_generator.state
                got = learner.post_replay_step_loss(picks, None)
                learner.rng.bit_generator.state = state
                idx = learner.rng.choice(len(data), size=min(c.lifelong.batch_size, len(data)), replace=False)
                want = learner.replay_loss(picks, None) + anchor * learner.policy(data.batch(idx))[0]
                torch.testing.assert_close(got, want)
                if anchor == 0.0:
                    assert torch.equal(got, plain)
                learner._anchor = None
                learner.policy.train()
            learner.end_task(k, data)
        assert all(p.grad is None for p in learner.policy.parameters())  # the anchor's gradients are dropped
        assert learner._anchor is None
        after[anchor] = bc_nll(learner.policy_for_task(1), data)
    assert after[100.0] < after[0.0]
    with pytest.raises(ValueError, match="replay_anchor"):
        RunConfig(learners={"limode_plus": {"replay_anchor": -1.0}})


def test_limode_plus_rollout_keep_rule_keeps_only_states_that_keep_the_new_task():
    """replay_keep=rollout: the replay's start (the routers as the task left them) and every
    replay_check_every-th epoch that lowers the replay loss are rolled out on the check layouts;
    a state whose check falls below the start's is never kept, so with every check below it the
    routers end as the task left them, and with none below the replay moves them."""
    ds, lang = [demos(0), demos(1)], np.eye(3, dtype=np.float32)
    for verdict in ("below", "level"):
        learner, c = make("limode_plus")
        learner.config.replay_keep = "rollout"
        learner.config.post_replay_epochs = 6
        learner.config.replay_check_every = 2
        learner.config.replay_check_episodes = 3
        calls = []

        def check(j, episodes, calls=calls, verdict=verdict):
            calls.append((j, episodes))
            return 0.6 if len(calls) == 1 or verdict == "level" else 0.4

        learner.check = check
        for k in range(2):
            data = learner.training_data(k, ds, lang, 3, list(SHAPES))
            _fit(learner, data, k, epochs=2, seed=k)
            before = [p.detach().clone() for p in learner.post_replay_parameters()]
            learner.end_task(k, data)
        after = learner.post_replay_parameters()
        moved = any(not torch.equal(a, b) for a, b in zip(after, before))
        assert moved == (verdict == "level")
        report = learner.router_drift()["replay_check"]
        assert report["start"] == 0.6 and all(e["epoch"] in (2, 4, 6) for e in report["epochs"])
        assert calls[0] == (1, 3) and len(calls) == 1 + len(report["epochs"]) >= 2  # task 1 only: one expert before
        losses = learner.post_replay_losses[-1]
        assert [e["loss"] for e in report["epochs"]] == [losses[e["epoch"] - 1] for e in report["epochs"]]
    learner.check = None
    with pytest.raises(ValueError, match="check"):
        learner.end_task(1, data)
    with pytest.raises(ValueError, match="replay_check_every"):
        RunConfig(learners={"limode_plus": {"replay_check_every": 0}})
    with pytest.raises(ValueError, match="never be kept"):  # no epoch on the cadence: refused, not a silent no-op
        RunConfig(learners={"limode_plus": {"replay_keep": "rollout", "post_replay_epochs": 3, "replay_check_every": 4}})
