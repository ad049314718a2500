"""The CLIP backbone on a tiny randomly initialised CLIP configuration (no weights needed)."""
import pytest
import torch

from limode.config import DyMoESConfig, PolicyConfig, RunConfig
from limode.learners import make_learner
from limode.moe import LiMoEAM, TaskLoRA, banks
from limode.policy.clip import CLIPEncoder, load_clip_vision
from limode.policy.model import Policy

SHAPES = {"proprio": (15,), "agentview_rgb": (40, 40, 3)}


def clip_policy(moe=None):
    torch.manual_seed(0)
    cfg = PolicyConfig(obs_mode="image", vision="clip", clip="tiny", embed_dim=32, n_layers=2, n_heads=2, history=3,
                       language="onehot", image_size=40, clip_blocks_adapted=1, moe=moe)
    return Policy(cfg, SHAPES, 7, 5)


def batch(B=2, T=3):
    obs = {"proprio": torch.randn(B, T, 15), "agentview_rgb": torch.randint(0, 255, (B, T, 40, 40, 3), dtype=torch.uint8)}
    return {"obs": obs, "lang": torch.eye(5)[:B], "actions": torch.rand(B, T, 7) * 2 - 1,
            "valid": torch.ones(B, T, dtype=torch.bool)}


def test_clip_policy_trains_with_the_tower_frozen():
    pol = clip_policy()
    assert isinstance(pol.encoders["agentview_rgb"], CLIPEncoder)
    assert not any(p.requires_grad for p in pol.encoders["agentview_rgb"].vision.parameters())
    loss, _ = pol(batch())
    loss.backward()
    enc = pol.encoders["agentview_rgb"]
    assert enc.proj.weight.grad.abs().sum() > 0  # FiLM / projection on top of CLIP learn
    assert pol.select_action(batch()["obs"], torch.eye(5)[:2]).shape == (2, 7)


@pytest.mark.parametrize("method,kind", [("tail", TaskLoRA), ("limode", LiMoEAM)])
def test_adapters_go_into_the_last_clip_layers_only(method, kind):
    pol = clip_policy(DyMoESConfig() if method == "limode" else None)
    cfg = RunConfig(policy=pol.cfg)
    learner = make_learner(method, pol, cfg)
    learner.start_task(0)
    layers = pol.encoders["agentview_rgb"].vision.vision_model.encoder.layers
    assert not banks(layers[0], kind)  # earlier CLIP layers stay untouched
    adapted = {n for n, m in layers[-1].named_modules() if isinstance(m, kind)}
    assert adapted == {"self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj", "self_attn.out_proj",
                       "mlp.fc1", "mlp.fc2"}
    loss, _ = pol(batch())
    loss.backward()
    assert layers[-1].self_attn.q_proj.A_new.grad is not None


def test_missing_clip_weights_say_how_to_provide_them(tmp_path):
    with pytest.raises(FileNotFoundError, match="policy.clip=random-B/32"):
        load_clip_vision(str(tmp_path / "no-such-clip"))
