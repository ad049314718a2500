"""Rollouts encode each frame once and keep the window's tokens: same actions as the full window."""
import pytest
import torch

from limode.config import DyMoESConfig, PolicyConfig
from limode.policy.model import Policy


def test_cached_frame_tokens_give_the_full_window_action():
    torch.manual_seed(0)
    shapes = {"proprio": (4,), "object": (35,)}
    pol = Policy(PolicyConfig(embed_dim=32, n_layers=2, n_heads=2, history=5, moe=DyMoESConfig(), language="onehot"),
                 shapes, 4, 6).eval()
    B, T = 3, 5
    obs = {k: torch.randn(B, T, *s) for k, s in shapes.items()}
    lang = torch.randn(B, 6)
    with torch.no_grad():
        full = pol.select_action(obs, lang)
        frames = [pol.encode_frames({k: v[:, t] for k, v in obs.items()}, lang) for t in range(T)]  # (B, n_tok, C)
        cached = pol.act_from_tokens(torch.stack(frames, dim=1))
    torch.testing.assert_close(cached, full, rtol=1e-5, atol=1e-6)


def test_normaliser_keeps_small_real_variation_and_unit_scales_constant_dims():
    """LIBERO's gripper fingers vary by ~4 mm (std ~0.004) and must stay visible to the policy;
    a dimension that never varies gets unit scale so a later task's values there stay finite."""
    pol = Policy(PolicyConfig(embed_dim=16, n_layers=1, n_heads=2, history=2), {"proprio": (3,), "object": (2,)}, 4, 8)
    mean, std = torch.tensor([0.1, 0.0, 0.5]), torch.tensor([0.004, 1e-7, 0.2])
    pol.set_normalizer({"proprio": (mean, std), "object": (torch.zeros(2), torch.ones(2))})
    torch.testing.assert_close(pol.std_proprio, torch.tensor([0.004, 1.0, 0.2]))


def test_last_block_computes_only_the_outputs_the_head_reads():
    """outputs="actions" / "last" (the training loss / a control step) equal the matching slices of
    the full forward, for the dense, DyMoES and LiMoEAM-adapted policies, in value and gradient."""
    from limode.policy.adapters import attach_adapters

    torch.manual_seed(0)
    shapes = {"proprio": (4,), "object": (35,)}
    B, T = 3, 5
    obs = {k: torch.randn(B, T, *s) for k, s in shapes.items()}
    lang = torch.randn(B, 6)
    batch = {"obs": obs, "lang": lang, "actions": torch.rand(B, T, 4) * 1.8 - 0.9,
             "valid": torch.rand(B, T) > 0.2}
    for moe, adapt in ((None, False), (DyMoESConfig(), False), (DyMoESConfig(), True),
                       (DyMoESConfig(token_wise=False), False)):  # the sequence-level router too
        pol = Policy(PolicyConfig(embed_dim=32, n_layers=3, n_heads=2, history=T, moe=moe, language="onehot", dropout=0.0),
                     shapes, 4, 6)
        if adapt:
            banks = attach_adapters(pol, "limoeam", ("encoders", "transformer", "head"), ("qkv", "proj", "fc1", "fc2"),
                                    rank=4, top_k=2)
            for _ in range(3):
                for b in banks:
                    b.add_expert()
            with torch.no_grad():
                for b in banks:
                    b.B_old.normal_(0, 0.1)
                    b.B_new.normal_(0, 0.1)
        tokens, dyn = pol.encode(obs, lang)
        full = pol.transformer(tokens, dyn)  # (B, T, n_tok, C)
        torch.testing.assert_close(pol.transformer(tokens, dyn, "actions"), full[:, :, 0], rtol=1e-5, atol=1e-6)
        torch.testing.assert_close(pol.transformer(tokens, dyn, "last"), full[:, -1:, 0], rtol=1e-5, atol=1e-6)
        grads = []
        for all_tokens in (False, True):
            pol.zero_grad()
            loss, _ = pol(batch, all_tokens=all_tokens)
            loss.backward()
            grads.append((loss.detach(), [p.grad.clone() for p in pol.parameters() if p.grad is not None]))
        torch.testing.assert_close(grads[0][0], grads[1][0], rtol=1e-5, atol=1e-6)
        assert len(grads[0][1]) == len(grads[1][1]) > 0
        for a, b in zip(grads[0][1], grads[1][1]):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
        with torch.no_grad():
            pol.eval()
            torch.testing.assert_close(pol.act_from_tokens(tokens), pol.act_from_tokens(tokens, all_tokens=True),
                                       rtol=1e-5, atol=1e-6)


def test_rollout_policy_windows_equal_the_full_window_action():
    """RolloutPolicy (eval, analyze, serve, bench): starting an episode repeats its first frame,
    sliding some rows leaves the others alone, a fresh row restarts; each row's action equals
    `select_action` on the frames its window holds."""
    from limode.policy.rollout import RolloutPolicy

    torch.manual_seed(0)
    shapes = {"proprio": (4,), "object": (35,)}
    T, n, steps = 3, 4, 5
    pol = Policy(PolicyConfig(embed_dim=32, n_layers=2, n_heads=2, history=T, moe=DyMoESConfig(), language="onehot"),
                 shapes, 4, 6).eval()
    lang = torch.randn(n, 6)
    frames = [{k: torch.randn(n, *s) for k, s in shapes.items()} for _ in range(steps)]
    rp = RolloutPolicy(pol, lang)
    with pytest.raises(ValueError, match="before observe"):
        rp.act()
    rp.observe(frames[0])
    history = [[{k: v[i] for k, v in frames[0].items()}] * T for i in range(n)]  # per row: its window's T frames

    def want(i):
        obs = {k: torch.stack([f[k] for f in history[i]])[None] for k in shapes}
        return pol.select_action(obs, lang[i:i + 1])[0]

    rows = torch.tensor([0, 2, 3])
    for t in range(1, steps):
        got = rp.act(rows)
        for j, i in enumerate(rows.tolist()):
            torch.testing.assert_close(got[j], want(i), rtol=1e-5, atol=1e-6)
        sub = {k: v[rows] for k, v in frames[t].items()}
        fresh = torch.tensor([False, t == 3, False])  # row 2 starts a new episode at step 3
        rp.observe(sub, rows=rows, fresh=fresh)
        for j, i in enumerate(rows.tolist()):
            one = {k: v[i] for k, v in frames[t].items()}
            history[i] = [one] * T if fresh[j] else history[i][1:] + [one]
    frames_1 = {k: torch.stack([f[k] for f in history[1]])[None] for k in shapes}
    torch.testing.assert_close(rp.act()[1], pol.select_action(frames_1, lang[1:2])[0], rtol=1e-5, atol=1e-6)
    assert torch.equal(rp.window[1], rp.window[1, :1].expand(T, -1, -1))  # row 1 never moved: its first frame x T
