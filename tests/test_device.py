"""The training device (RunConfig.device, `--device`): "cpu" is today's code path, digit for digit;
the GPU path's moves are exercised on torch's "meta" device (no GPU needed: a CPU tensor meeting a
meta one is an error, as it would be on a GPU); "cuda" without a GPU is one line naming the
setting; scripts/gpu_evidence.sh runs end to end in its tiny CPU mode."""
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch

from limode.cli import main
from limode.config import DyMoESConfig, PolicyConfig, RunConfig, apply_set, get_preset
from limode.data.hdf5 import Demos, Episode
from limode.learners import available, get_learner, make_learner
from limode.policy import Policy
from limode.utils import resolve_device, to_device

ROOT = Path(__file__).resolve().parent.parent
META = torch.device("meta")
SHAPES = {"proprio": (4,), "object": (6,)}
no_gpu = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the machine without a GPU")


@no_gpu
def test_auto_is_the_cpu_here_and_cuda_is_a_one_line_error_naming_the_setting():
    assert resolve_device("auto") == resolve_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError) as e:
        resolve_device("cuda")
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith("device=cuda (RunConfig.device, --device)") and "no CUDA device" in msg
    with pytest.raises(ValueError, match="RunConfig.device"):
        RunConfig(device="gpu")
    cfg = get_preset("smoke")
    with pytest.raises(ValueError, match="--set device=gpu: RunConfig.device"):
        apply_set(cfg, "device=gpu")
    assert cfg.device == "cpu"
    apply_set(cfg, "device=cuda")  # a config may name cuda anywhere (a GPU run's results.json): checked at run time
    assert RunConfig.from_dict(cfg.to_dict()).device == "cuda"


@no_gpu
@pytest.mark.parametrize("cmd", ["run", "pretrain", "lifelong"])
def test_device_cuda_without_a_gpu_stops_each_training_command_before_any_work(cmd, tmp_path, capsys):
    out = tmp_path / "r"
    assert main([cmd, "--preset", "smoke", "--device", "cuda", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"limode {cmd}: error: device=cuda (RunConfig.device, --device)")
    assert not out.exists()  # nothing laid out, no demos recorded


def test_resume_takes_the_device_from_the_run(tmp_path, capsys):
    assert main(["run", "--resume", str(tmp_path / "r"), "--device", "cpu"]) == 2
    assert "drop --device" in capsys.readouterr().err


def test_to_device_is_the_value_itself_on_the_cpu_and_moves_every_tensor_elsewhere():
    batch = {"obs": {"proprio": torch.zeros(2, 3, 4)}, "actions": torch.zeros(2, 3, 4), "lang": torch.zeros(2, 3),
             "memory": [(torch.zeros(1), None, torch.zeros(2, dtype=torch.float16))], "task": 3, "name": "x"}
    assert to_device(batch, torch.device("cpu")) is batch  # today's path: no copy, not even a new dict
    moved = to_device(batch, META)
    assert moved["obs"]["proprio"].is_meta and moved["actions"].is_meta and moved["lang"].is_meta
    (a, none, c), = moved["memory"]
    assert isinstance(moved["memory"][0], tuple) and a.is_meta and none is None and c.is_meta and c.dtype == torch.float16
    assert moved["task"] == 3 and moved["name"] == "x" and not batch["actions"].is_meta


def test_the_evaluator_ships_a_cpu_policy_itself():
    from limode.eval.evaluator import cpu_policy

    pol = Policy(PolicyConfig(embed_dim=8, n_layers=1, n_heads=2, history=2, language="onehot"), SHAPES, 4, 3)
    assert cpu_policy(pol) is pol


# ------------------------------------------------------------------ the device path, on "meta"
def _demos(seed: int) -> Demos:
    rng = np.random.default_rng(seed)
    eps = [Episode({k: rng.normal(size=(12, *s)).astype(np.float32) for k, s in SHAPES.items()},
                   rng.uniform(-1, 1, size=(12, 4)).astype(np.float32)) for _ in range(2)]
    return Demos(f"task{seed}", f"do task {seed}", eps)


SMALL = {"rank": 2, "replay_tokens": 16, "replay_epochs": 2, "post_replay_epochs": 1, "replay_batch": 16,
         "query_init": "random"}  # "task" reads data-dependent values, which meta tensors do not have


def _learner(name: str, device: torch.device, extra: dict):
    pcfg = PolicyConfig(embed_dim=16, n_layers=2, n_heads=2, history=3, language="onehot", dropout=0.0)
    c = RunConfig(policy=pcfg, learners={"limode": SMALL, "limode_plus": SMALL, "l2m": {"rank": 2}, "tail": {"rank": 2},
                                         "er": {"memories_per_task": 8}, "packnet": {"post_prune_epochs": 1}})
    for key, value in extra.items():
        setattr(c.learners[name], key, value)
    if get_learner(name).backbone != "dense":
        pcfg = PolicyConfig(**{**pcfg.__dict__, "moe": DyMoESConfig()})
    torch.manual_seed(0)
    policy = Policy(pcfg, SHAPES, 4, 3)
    if device.type != "cpu":
        policy.to(device)  # as the lifelong job does, before the learner attaches anything
    return make_learner(name, policy, c)


def _not_on(device, value, path="state") -> list[str]:
    """The tensors of a nested value that are not on `device`."""
    if isinstance(value, torch.Tensor):
        return [] if value.device == device else [path]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in _not_on(device, v, f"{path}.{k}")]
    if isinstance(value, (list, tuple)):
        return [p for i, v in enumerate(value) for p in _not_on(device, v, f"{path}.{i}")]
    return []


def _task(learner, k: int, ds, lang, end: bool = True) -> None:
    data = learner.training_data(k, ds, lang, 3, list(SHAPES))
    learner.start_task(k, data)
    for batch in data.epoch(8, np.random.default_rng(k), 2):  # CPU batches, as WindowDataset makes them
        learner.observe(batch)
    snap = learner.snapshot()
    learner.restore(snap)
    if end:
        learner.end_task(k, data)


@pytest.fixture
def meta_values(monkeypatch):
    """What meta tensors lack, stubbed: a value (float(), bool(), item(), torch.equal), an autocast
    state, and the fused optimiser's step (which refuses them); the rest of every step runs as on a GPU."""
    import limode.learners.base
    import limode.learners.limode

    f, b, i = torch.Tensor.__float__, torch.Tensor.__bool__, torch.Tensor.item
    monkeypatch.setattr(torch.Tensor, "__float__", lambda t: 0.0 if t.is_meta else f(t))
    monkeypatch.setattr(torch.Tensor, "__bool__", lambda t: True if t.is_meta else b(t))
    monkeypatch.setattr(torch.Tensor, "item", lambda t: 0 if t.is_meta else i(t))
    autocast, equal = torch.is_autocast_enabled, torch.equal
    monkeypatch.setattr(torch, "is_autocast_enabled", lambda *a: False if a and a[0] == "meta" else autocast(*a))
    monkeypatch.setattr(torch, "equal", lambda x, y: True if x.is_meta else equal(x, y))

    def step(opt, loss, grad_clip):
        opt.zero_grad(set_to_none=True)
        loss.backward()
        return float(loss.detach())

    for mod in (limode.learners.base, limode.learners.limode):
        monkeypatch.setattr(mod, "optimizer_step", step)


# every learner, and the routings whose layers hold more than experts and queries
VARIANTS = [(n, {}) for n in available()] + [("limode", {"routing": "top_any"}),
                                              ("limode_plus", {"router_context": "instruction"})]


@pytest.mark.parametrize("name,extra", VARIANTS, ids=[n + "".join(f"-{v}" for v in e.values()) for n, e in VARIANTS])
def test_every_learner_trains_and_resumes_with_its_tensors_on_the_policy_device(name, extra, meta_values):
    """A task trained on the CPU, its saved state (CPU tensors) loaded into a learner on the device,
    then the next task there: training batches, memories (ER's windows, LiMoEAM's router inputs),
    EWC's Fisher, PackNet's masks, L2M's keys and the snapshots all on the policy's device."""
    ds, lang = [_demos(i) for i in range(2)], np.eye(3, dtype=np.float32)
    cpu = _learner(name, torch.device("cpu"), extra)
    _task(cpu, 0, ds, lang)
    state = cpu.state_dict()
    assert not _not_on(torch.device("cpu"), state)

    dev = _learner(name, META, extra)
    assert dev.device == META
    dev.load_state_dict(to_device(state, META))  # as a resumed job loads its saved state
    assert not _not_on(META, dev.state_dict())
    _task(dev, 1, ds, lang, end=name != "packnet")  # PackNet's pruning reads weight values
    assert not _not_on(META, dev.state_dict()), name
    assert not _not_on(META, dict(dev.policy.state_dict()))
    extra = {"er": lambda: dev.memory, "ewc": lambda: (dev.fisher, dev.anchor),
             "l2m": lambda: (dev.old_keys, dev.key)}.get(name)
    if extra is not None:
        assert not _not_on(META, extra())


# ------------------------------------------------------------------ the CPU path is today's
def _tiny(out: Path, *extra: str) -> list[str]:
    return ["run", "--preset", "smoke", "--methods", "er", "--episodes", "1", "--workers", "1", "--threads", "1",
            "--set", "data.demos_per_task=2", "--set", "pretrain.max_steps_per_epoch=2", "--set", "pretrain.epochs=1",
            "--set", "lifelong.epochs=2", "--set", "lifelong.eval_every=1", "--set", "lifelong.max_steps_per_epoch=2",
            "--set", "eval.max_steps=10", *extra, "--out", str(out)]


@no_gpu
def test_a_run_with_device_auto_equals_the_default_run_digit_for_digit(tmp_path):
    a, b = tmp_path / "default", tmp_path / "auto"
    assert main(_tiny(a)) == 0
    assert main(_tiny(b, "--device", "auto")) == 0
    timing = ("wall_s", "train_s", "eval_s")
    recs = [{k: v for k, v in json.loads((d / "records" / "er-seed0.json").read_text()).items()
             if k not in timing + ("fingerprint",)} for d in (a, b)]
    assert recs[0] == recs[1]
    for ck in ("pretrain/dense-seed0/model.safetensors", "er/seed0/model.safetensors"):
        assert (a / ck).read_bytes() == (b / ck).read_bytes(), ck
    res = [json.loads((d / "results.json").read_text()) for d in (a, b)]
    assert res[0]["config"]["device"] == "cpu" and res[1]["config"]["device"] == "auto"


# ------------------------------------------------------------------ scripts/gpu_evidence.sh
def test_gpu_evidence_script_tiny_cpu_mode_end_to_end(tmp_path):
    out = tmp_path / "ev"
    env = {**os.environ, "DEVICE": "cpu", "TINY": "1", "METHODS": "er", "MUJOCO_GL": "egl"}
    r = subprocess.run(["bash", str(ROOT / "scripts" / "gpu_evidence.sh"), str(out)], capture_output=True, text=True,
                       env=env, timeout=300)
    assert r.returncode == 0, (r.stdout[-3000:], r.stderr[-3000:])
    t = json.loads((out / "timings.json").read_text())
    assert t["finished"] and t["device"] == "cpu" and t["methods"] == ["er"] and t["reductions"]
    stages = t["stages"]
    assert stages["demos_s"] > 0 and "dense-seed0" in stages["pretrain"]
    job = stages["lifelong"]["er-seed0"]
    assert job["tasks"] == 1 and job["wall_s_per_task"] >= job["train_s_per_task"]
    res = json.loads((out / "results.json").read_text())
    assert list(res["methods"]) == ["er"] and res["config"]["device"] == "cpu"
