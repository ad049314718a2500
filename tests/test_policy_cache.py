"""Rollouts encode each frame once and keep the window's tokens: same actions as the full window."""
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
    from limode.moe import attach_adapters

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
