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
