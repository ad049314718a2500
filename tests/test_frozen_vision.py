"""`policy.frozen_vision` (the image regime's stage 2): training on the frozen tower's cached
per-frame features is the same computation as training on the frames, no adapter goes inside the
tower, and a whole image run with it works end to end on real renders."""
import json

import numpy as np
import pytest
import torch

from limode.benchmarks import get_benchmark
from limode.checkpoint import load_checkpoint
from limode.cli import main
from limode.config import DyMoESConfig, PolicyConfig
from limode.data import WindowDataset, read_demos
from limode.learners.tail import TAIL, TAILConfig
from limode.policy import Policy
from limode.recording import record_task
from limode.sections import TrainConfig


@pytest.fixture(scope="module")
def windows(tmp_path_factory):
    bench = get_benchmark("metaworld")
    shapes = bench.obs_shapes("image", 24)
    p = tmp_path_factory.mktemp("demo") / "reach.hdf5"
    record_task("metaworld", "reach-v3", 1, str(p), obs_mode="image", image_size=24, extra_steps=1)
    return shapes, WindowDataset([read_demos(p, shapes, 4)], np.eye(8, dtype=np.float32)[:1], 4, list(shapes))


def _policy(shapes, ds, frozen: bool, seed=0) -> Policy:
    cfg = PolicyConfig(obs_mode="image", image_size=24, embed_dim=32, n_layers=2, n_heads=2, history=4,
                       language="onehot", moe=DyMoESConfig(), frozen_vision=frozen, dropout=0.0)
    torch.manual_seed(seed)
    pol = Policy(cfg, shapes, 4, 8)
    pol.set_normalizer({k: (torch.as_tensor(m), torch.as_tensor(s)) for k, (m, s) in ds.normalizer().items()})
    pol.freeze_vision()
    return pol


def test_cached_features_train_as_the_frames_do(windows):
    shapes, ds = windows
    key = "corner_rgb"
    frames, cached = _policy(shapes, ds, True), _policy(shapes, ds, True)
    tower = [p for m in frames.frozen_towers() for p in m.parameters()]
    assert tower and not any(p.requires_grad for p in tower)
    idx = np.arange(min(len(ds), 24))
    batch = ds.batch(idx)
    feats = cached.frame_features(key, ds.obs[key], ds.lang[torch.from_numpy(ds.task)])
    assert feats.shape == (len(ds), cached.encoders[key].feature_dim) and feats.dtype == np.float32
    # the windows' padding repeats the episode's first frame: index the features as the frames are
    win = np.where(batch["valid"].numpy(), idx[:, None] + np.arange(-3, 1), ds.start[idx][:, None])
    fbatch = {**batch, "obs": {**batch["obs"], key: torch.from_numpy(feats[win])}}
    opts = [torch.optim.AdamW([p for p in m.parameters() if p.requires_grad], lr=1e-3) for m in (frames, cached)]
    for _ in range(3):
        losses = []
        for m, opt, b in ((frames, opts[0], batch), (cached, opts[1], fbatch)):
            loss, _ = m(b)
            opt.zero_grad()
            loss.backward()
            opt.step()
            losses.append(loss.item())
        assert losses[0] == pytest.approx(losses[1], rel=1e-5, abs=1e-5)
    for (n, a), (_, b) in zip(frames.named_parameters(), cached.named_parameters()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5, msg=n)
    # the tower did not move, the projection after it did
    torch.testing.assert_close(frames.encoders[key].convs[0].weight, _policy(shapes, ds, True).encoders[key].convs[0].weight)
    assert not torch.equal(frames.encoders[key].out.weight, _policy(shapes, ds, True).encoders[key].out.weight)


def test_no_adapter_goes_inside_a_frozen_tower(windows):
    shapes, ds = windows
    from limode.moe import ExpertBank

    def films_adapted(frozen):
        pol = _policy(shapes, ds, frozen)
        TAIL(pol, TrainConfig(), TAILConfig(rank=2))
        enc = pol.encoders["corner_rgb"]
        return [isinstance(f.proj, ExpertBank) for f in enc.films], isinstance(enc.out, ExpertBank)

    assert films_adapted(False) == ([True] * 4, True)
    assert films_adapted(True) == ([False] * 4, True)  # the projection after the tower still adapts


def test_an_image_run_with_frozen_vision_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "--preset", "smoke", "--obs-mode", "image", "--set", "policy.image_size=16",
                 "--set", "policy.frozen_vision=true", "--set", "data.demos_per_task=3", "--set", "lifelong.epochs=2",
                 "--set", "lifelong.eval_every=2", "--episodes", "1", "--workers", "1", "--methods", "limode,er",
                 "--out", str(out)]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["policy"]["frozen_vision"] and res["config"]["policy"]["obs_mode"] == "image"
    er = res["methods"]["er"]
    # ER's memory holds the tower's features of its windows (64 keypoint coordinates a frame), not frames
    n = 64  # smoke's er.memories_per_task (each task has more windows)
    feat, frame = 64 * 4, 16 * 16 * 3  # per stored step: 64 float32 features against a 16 x 16 frame
    assert all(n * 4 * feat <= b < n * 4 * frame for b in er["replay_bytes_per_task"])  # frames alone exceed it
    for m in ("limode", "er"):
        pol, spec = load_checkpoint(out / m / "seed0")  # adapters rebuilt where the run placed them
        assert pol.cfg.frozen_vision and len(res["methods"][m]["success_matrix"]) == 2
