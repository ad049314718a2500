"""Image observations end to end on real renders: demo -> windows -> policy loss and action."""
import numpy as np
import torch

from limode.benchmarks import get_benchmark
from limode.config import DyMoESConfig, PolicyConfig
from limode.data import WindowDataset, read_demos
from limode.recording import record_task
from limode.policy import Policy


def test_image_mode_policy_trains_on_rendered_demos(tmp_path):
    bench = get_benchmark("metaworld")
    shapes = bench.obs_shapes("image", 32)
    p = tmp_path / "reach.hdf5"
    record_task("metaworld", "reach-v3", 1, str(p), obs_mode="image", image_size=32, extra_steps=1)
    demos = read_demos(p, shapes, 4)
    img = demos.episodes[0].obs["corner_rgb"]
    assert img.dtype == np.uint8 and img.shape[1:] == (32, 32, 3)
    assert not np.array_equal(img[0], img[-1])  # the arm moved between frames
    ds = WindowDataset([demos], np.eye(50, dtype=np.float32)[:1], 4, list(shapes))
    cfg = PolicyConfig(obs_mode="image", image_size=32, embed_dim=32, n_layers=2, n_heads=2, history=4,
                       language="onehot", moe=DyMoESConfig())
    torch.manual_seed(0)
    pol = Policy(cfg, shapes, 4, 50)
    pol.set_normalizer({k: (torch.as_tensor(m), torch.as_tensor(s)) for k, (m, s) in ds.normalizer().items()})
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-3)
    batch = ds.batch(np.arange(len(ds)))
    first = None
    for _ in range(15):
        loss, _ = pol(batch)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < first
    assert pol.encoders["corner_rgb"].convs[0].weight.grad is not None
    # the visual dynamics the DyMoES threshold sees are non-zero on moving images
    _, dyn = pol.encode(batch["obs"], batch["lang"])
    assert dyn[:, -1].abs().sum() > 0
    a = pol.select_action({k: v[:1] for k, v in batch["obs"].items()}, batch["lang"][:1])
    assert a.shape == (1, 4) and a.abs().max() <= 1
