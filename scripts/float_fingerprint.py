"""Whether this machine computes the floats another one did: a short, fixed computation of each
kind a run does, hashed. Different hashes mean different trajectories (results comparable in
distribution, not equal: the same code and seed train along another path). Equal hashes are
necessary for equal records, not sufficient: they cover the small presets' policy on one thread
(state observations, 64 wide), not the paper-scale or image policies, LIBERO's physics or a GPU.
A few seconds on 2 cores.

    python scripts/float_fingerprint.py [--json FILE]

- `train`: the small presets' DyMoES policy (seed 0) trained 20 AdamW steps on a fixed random
  batch, then LiMoDE with 10 lifelong experts on it 10 steps with coefficient replay over 9
  stored tasks, then one control step in evaluation mode (the fused inference path): a hash of
  every parameter's bytes and of the action.
- `env`: Meta-World push-wall from one held-out layout, 150 steps of the scripted expert's
  actions: a hash of the observations' bytes (MuJoCo's physics, no torch).

It prints the CPU, torch's vector kernels (`cpu_capability`), the versions the hashes depend on
and the environment variables that choose kernels (MKL_CBWR, MKL_ENABLE_INSTRUCTIONS,
ATEN_CPU_CAPABILITY, ONEDNN_MAX_CPU_ISA, DNNL_MAX_CPU_ISA) it was run under.
"""
from __future__ import annotations

import hashlib
import json
import os
import sys
import time

import numpy as np

from _cli import BadInput, Parser, fail, output_file

ENV_VARS = ("MKL_CBWR", "MKL_ENABLE_INSTRUCTIONS", "ATEN_CPU_CAPABILITY", "ONEDNN_MAX_CPU_ISA", "DNNL_MAX_CPU_ISA")


def _digest(arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()[:16]


def train_hash() -> str:
    import torch

    from limode.learners.limode import replay_picks
    from limode.tools import bench as B

    s = B.setup("small")
    gen = torch.Generator().manual_seed(0)  # the stored router inputs
    torch.manual_seed(0)
    pol = B._policy(s.cfg, s.shapes, s.action_dim, "dymoes")
    batch = B._train_batch(s, 8, "cpu")  # drawn from the global generator, seeded above
    opt = torch.optim.AdamW(pol.parameters(), lr=1e-3)
    pol.train()
    for _ in range(20):
        loss = pol(batch)[0]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    pol, banks = B._adapted("limode", s.cfg, pol, 10)
    pol.train()
    for b in banks:
        for _ in range(9):
            b.remember(torch.randn(64, b.base.in_features, generator=gen))
    opt = torch.optim.AdamW([p for p in pol.parameters() if p.requires_grad], lr=1e-3)
    rng = np.random.default_rng(0)
    for _ in range(10):
        rows = banks[0].replay_rows(replay_picks(banks[0].memory_sizes(), 16, False, rng))
        loss = pol(batch)[0] + torch.stack([b.replay_loss(rows) for b in banks]).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    pol.eval()
    with torch.no_grad():
        action = pol.select_action({k: v[:1] for k, v in batch["obs"].items()}, batch["lang"][:1])
    return _digest([*(v.detach().float().numpy() for v in pol.state_dict().values()), np.asarray(action)])


def env_hash(task: str = "push-wall-v3", steps: int = 150) -> str:
    from limode.benchmarks import get_benchmark

    bench = get_benchmark("metaworld")
    env = bench.make_env(task, "state")
    try:
        expert, out = bench.expert(task), []
        obs = env.reset(bench.eval_seed(task, 0))
        for _ in range(steps):
            out.extend(obs[k] for k in sorted(obs))
            obs, _ = env.step(expert(env))
        return _digest(out)
    finally:
        env.close()


def main(argv: list[str]) -> int:
    ap = Parser(__file__, __doc__)
    ap.add_argument("--json", metavar="FILE", help="also write the result to this file (a new file, or this "
                    "script's earlier output)")
    args = ap.parse_args(argv)
    try:  # before the work: a path that cannot be written is one line, not a traceback at the end
        out = output_file(args.json, "--json", ("train", "env")) if args.json else None
    except BadInput as e:
        return fail(ap.prog, e)
    import torch

    torch.set_num_threads(1)  # the presets' setting (another thread count splits sums otherwise)
    from limode.utils import provenance

    t0 = time.perf_counter()
    prov = provenance()  # the hashes hold for this code: the commit is part of the answer
    from importlib.metadata import version

    versions = {"numpy": np.__version__, "mujoco": version("mujoco"), "metaworld": version("metaworld"),
                "python": prov.get("python")}
    res = {**{k: prov.get(k) for k in ("cpu", "cpu_capability", "torch", "commit", "dirty")}, **versions,
           "env_vars": {k: os.environ.get(k) for k in ENV_VARS}, "train": train_hash(), "env": env_hash()}
    res["seconds"] = round(time.perf_counter() - t0, 1)
    print(json.dumps(res, indent=1))
    if out:
        from limode.utils import write_json_atomic

        write_json_atomic(out, res)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
