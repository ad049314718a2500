"""`limode analyze CHECKPOINT --task T`: how a DyMoES / LiMoDE policy routes while it acts (paper Sec. IV-E).

Episodes of each task are rolled out in this process (held-out layouts, the benchmark's step cap)
and, at every control step, the newest timestep's routing is read from the policy:
* DyMoES (every MoE layer): the threshold sigma(M), the number K of active experts per token, the
  pre-sign routing scores h = sigma(s) - (1 - sigma(M)) per expert, and the visual-dynamics
  magnitude |f_o - f_{o-T}| that M is computed from;
* LiMoEAM (the temporal transformer's adapted linears, when the policy has them): the top-k
  coefficients per token type and expert.

Phases are segments of constant gripper command (the sign of the action's last dimension: open
or closed), numbered in order; phase p of every episode is pooled. Figures (PNG) and the numbers
behind them (`routing.json`) go to the output folder:
    threshold.png   sigma(M) over the first episode's timesteps, phases shaded, mean K per phase
    activation.png  token-wise DyMoES expert activation (share of layers) over the first episode
    coefficients.png LiMoEAM mean coefficient per task (rows) and expert (columns), and per token type
    phase_scores.png mean pre-sign score per expert in each phase
    k_vs_dynamics.png K against |f_o - f_{o-T}| over every step, with Pearson r
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from limode.moe import LiMoEAM, banks
from limode.utils import write_json_atomic


class _Recorder:
    """Forward hooks that keep the newest timestep's LiMoEAM coefficients of the transformer's banks."""

    def __init__(self, policy):
        self.n_tok = policy.n_tok
        self.coef: list[torch.Tensor] = []  # per call: (n_tok, n_experts)
        self.hooks = [b.register_forward_hook(self._keep, with_kwargs=True) for b in banks(policy.transformer, LiMoEAM)
                      if b.n_experts > 0]

    def _keep(self, mod, args, kwargs, out):
        x = args[0]
        if x.dim() != 3:
            return
        # what the router read besides x (top-any dynamics, LiMoDE+'s instruction), its rows as x's
        routing = args[1] if len(args) > 1 else kwargs.get("routing")
        dyn, ctx = mod.routing_rows(x.shape[0] * x.shape[1], routing)
        newest = x[0, -self.n_tok:].float()  # (n_tok, C_in): batch of one, newest timestep last
        pick = slice(x.shape[1] - self.n_tok, x.shape[1])
        self.coef.append(mod.coefficients(newest, None if dyn is None else dyn[pick].float(),
                                          None if ctx is None else ctx[pick].float()))

    def take(self) -> np.ndarray | None:
        if not self.coef:
            return None
        c = torch.stack(self.coef).mean(0).numpy()  # (n_tok, n_experts), mean over layers
        self.coef = []
        return c

    def close(self):
        for h in self.hooks:
            h.remove()


@torch.no_grad()
def record_episode(policy, bench, task: str, seed: int, lang: np.ndarray, max_steps: int) -> dict:
    """One episode; per step the newest timestep's routing (lists over steps)."""
    from limode.eval.evaluator import cached_envs

    policy.eval()
    env = cached_envs(bench, task, 1, policy.cfg.obs_mode, policy.cfg.image_size, keep_other_tasks=bench.light_envs)[0]
    from limode.policy.rollout import RolloutPolicy

    keys = list(policy.obs_shapes)
    moe = policy.transformer.moe_layers()
    rec = _Recorder(policy)
    rp = RolloutPolicy(policy, torch.as_tensor(lang, dtype=torch.float32)[None], all_tokens=True)  # routing of every token

    def frame(o):
        return {k: torch.from_numpy(np.asarray(o[k]))[None] for k in keys}

    steps = {"sigma_M": [], "K": [], "scores": [], "active": [], "dyn": [], "gripper": [], "coef": []}
    success = False
    try:
        rp.observe(frame(bench.to_policy_obs(env.reset(seed))))
        n = policy.n_tok
        for _ in range(max_steps):
            action = rp.act()[0].numpy()
            if moe:
                st = [m.last_stats for m in moe]  # tokens of the window; the newest step's are last
                steps["sigma_M"].append(float(np.mean([torch.sigmoid(s["M"][-n:]).mean() for s in st])))
                steps["K"].append(torch.stack([s["K"][-n:] for s in st]).mean(0).tolist())  # (n_tok,)
                steps["scores"].append(torch.stack([s["scores"][-n:] for s in st]).mean(0).tolist())  # (n_tok, E)
                steps["active"].append(torch.stack([s["active"][-n:] for s in st]).mean(0).tolist())  # (n_tok, E)
            steps["dyn"].append(float(policy.dynamics(rp.window)[0, -1].norm()))
            c = rec.take()
            steps["coef"].append(None if c is None else c.tolist())
            steps["gripper"].append(float(action[-1]))
            o, ok = env.step(action)
            rp.observe(frame(bench.to_policy_obs(o)))
            if ok:
                success = True
                break
    finally:
        rec.close()
    steps["success"] = success
    return steps


def phases(gripper: list[float]) -> list[int]:
    """Phase index per step: a new phase whenever the gripper command changes sign."""
    out, p = [], 0
    for i, g in enumerate(gripper):
        if i and (g > 0) != (gripper[i - 1] > 0):
            p += 1
        out.append(p)
    return out


def analyze(checkpoint: Path, tasks: list[str] | None, episodes: int, out: Path, max_steps: int | None = None) -> dict:
    from limode.benchmarks import get_benchmark
    from limode.checkpoint import load_checkpoint
    from limode.policy.language import task_embeddings

    policy, spec = load_checkpoint(Path(checkpoint))
    if not policy.transformer.moe_layers() and not banks(policy, LiMoEAM):
        raise ValueError(f"{checkpoint}: the policy has neither DyMoES nor LiMoEAM layers; nothing routes")
    bench = get_benchmark(spec.get("benchmark", "metaworld"))
    tasks = list(tasks or spec.get("tasks") or [])
    if not tasks:
        raise ValueError("no tasks: pass --task (the checkpoint's config.json names none)")
    lang = task_embeddings(bench, tasks, policy.cfg.language)
    runs = {}
    for t, l in zip(tasks, lang):
        cap = min(max_steps or bench.max_steps(t), bench.max_steps(t))
        runs[t] = [record_episode(policy, bench, t, bench.eval_seed(t, i), l, cap) for i in range(episodes)]
    summary = summarize(runs)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    figures(runs, summary, out)
    # last: `limode report --analyze` takes a folder with routing.json for a finished analysis
    write_json_atomic(out / "routing.json", {"checkpoint": str(checkpoint), "tasks": tasks, "episodes": episodes,
                                             "summary": summary, "episodes_per_task": runs})
    return summary


def summarize(runs: dict) -> dict:
    """The numbers behind the figures: per task the mean K per phase, K vs dynamics, coefficients."""
    out = {"tasks": {}}
    all_k, all_dyn = [], []
    for t, eps in runs.items():
        rec = {"success": float(np.mean([e["success"] for e in eps]))}
        if eps[0]["K"]:
            k_step = [float(np.mean(k)) for e in eps for k in e["K"]]  # mean over the step's tokens
            dyn = [d for e in eps for d in e["dyn"]]
            all_k += k_step
            all_dyn += dyn
            per_phase: dict[int, list] = {}
            score_phase: dict[int, list] = {}
            for e in eps:
                for p, k, s in zip(phases(e["gripper"]), e["K"], e["scores"]):
                    per_phase.setdefault(p, []).append(float(np.mean(k)))
                    score_phase.setdefault(p, []).append(np.mean(s, axis=0))
            rec["mean_K"] = float(np.mean(k_step))
            rec["K_per_phase"] = {p: float(np.mean(v)) for p, v in sorted(per_phase.items())}
            rec["scores_per_phase"] = {p: np.mean(v, axis=0).tolist() for p, v in sorted(score_phase.items())}
        coefs = [np.asarray(c) for e in eps for c in e["coef"] if c is not None]
        if coefs:
            n = max(c.shape[1] for c in coefs)
            padded = [np.pad(c, ((0, 0), (0, n - c.shape[1]))) for c in coefs]
            rec["coef_per_token"] = np.mean(padded, axis=0).tolist()  # (n_tok, n_experts)
            rec["coef_per_expert"] = np.mean(padded, axis=(0, 1)).tolist()
        out["tasks"][t] = rec
    if len(all_k) > 2 and np.std(all_k) > 0 and np.std(all_dyn) > 0:
        k, d = np.asarray(all_k), np.asarray(all_dyn)
        lo, hi = d <= np.quantile(d, 0.25), d >= np.quantile(d, 0.75)
        out["pearson_r_K_dynamics"] = float(np.corrcoef(k, d)[0, 1])
        out["mean_K_low_dynamics"] = float(k[lo].mean())  # lowest quarter of |f_o - f_{o-T}|
        out["mean_K_high_dynamics"] = float(k[hi].mean())  # highest quarter
    return out


def figures(runs: dict, summary: dict, out: Path) -> list[Path]:
    from limode.eval.plots import _plt, _save

    plt = _plt()
    made = []
    t0 = next(iter(runs))
    ep = runs[t0][0]
    if ep["K"]:
        ph = phases(ep["gripper"])
        fig, ax = plt.subplots(figsize=(7, 2.8))
        ax.plot(ep["sigma_M"], label="sigma(M)")
        for p in sorted(set(ph)):
            idx = [i for i, q in enumerate(ph) if q == p]
            ax.axvspan(idx[0], idx[-1] + 1, alpha=0.08 if p % 2 else 0.18, color="tab:gray")
            if len(idx) < max(5, len(ph) // 20):
                continue  # too short a phase for a readable label
            ax.text(idx[0], 1.02, f"K={np.mean([np.mean(ep['K'][i]) for i in idx]):.2f}", fontsize=7,
                    transform=ax.get_xaxis_transform())
        ax.set_xlabel(f"timestep ({t0}, episode 0)")
        ax.set_ylabel("sigma(M)")
        ax.set_ylim(0, 1)
        made.append(_save(fig, out / "threshold.png"))

        act = np.asarray(ep["active"])  # (steps, n_tok, E)
        S, n_tok, E = act.shape
        fig, ax = plt.subplots(figsize=(7, 0.35 * n_tok * E + 1))
        ax.imshow(act.transpose(1, 2, 0).reshape(n_tok * E, S), aspect="auto", vmin=0, vmax=1, cmap="magma")
        names = ["query"] + [f"visual {i}" for i in range(n_tok - 2)] + ["proprio"]
        ax.set_yticks(range(n_tok * E), [f"{names[i]} / e{j}" for i in range(n_tok) for j in range(E)], fontsize=6)
        ax.set_xlabel("timestep")
        ax.set_title("DyMoES expert activation (share of MoE layers)", fontsize=9)
        made.append(_save(fig, out / "activation.png"))

        fig, ax = plt.subplots(figsize=(6, 3))
        sp = summary["tasks"][t0]["scores_per_phase"]
        w = 0.8 / max(1, len(sp))
        for i, (p, s) in enumerate(sp.items()):
            ax.bar(np.arange(len(s)) + i * w, s, w, label=f"phase {p}")
        ax.set_xlabel("expert")
        ax.set_ylabel("mean pre-sign score")
        ax.legend(fontsize=7)
        made.append(_save(fig, out / "phase_scores.png"))

        ks = [float(np.mean(x)) for eps in runs.values() for e in eps for x in e["K"]]
        ds = [d for eps in runs.values() for e in eps for d in e["dyn"]]
        fig, ax = plt.subplots(figsize=(4.5, 3.2))
        ax.scatter(ds, ks, s=4, alpha=0.4)
        r = summary.get("pearson_r_K_dynamics")
        ax.set_title("K vs |f_o - f_(o-T)|" + (f", Pearson r = {r:.2f}" if r is not None else ""), fontsize=9)
        ax.set_xlabel("|f_o - f_(o-T)|")
        ax.set_ylabel("mean K per token")
        made.append(_save(fig, out / "k_vs_dynamics.png"))
    rows = [(t, r["coef_per_expert"]) for t, r in summary["tasks"].items() if "coef_per_expert" in r]
    if rows:
        n = max(len(c) for _, c in rows)
        mat = np.array([np.pad(c, (0, n - len(c))) for _, c in rows])
        tok = np.asarray(summary["tasks"][rows[0][0]]["coef_per_token"])
        fig, (a, b) = plt.subplots(1, 2, figsize=(9, 0.5 * len(rows) + 2.5))
        a.imshow(mat, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        a.set_yticks(range(len(rows)), [t for t, _ in rows], fontsize=7)
        a.set_xlabel("lifelong expert")
        a.set_title("mean LiMoEAM coefficient per task", fontsize=9)
        b.imshow(tok, vmin=0, vmax=1, cmap="viridis", aspect="auto")
        names = ["query"] + [f"visual {i}" for i in range(tok.shape[0] - 2)] + ["proprio"]
        b.set_yticks(range(tok.shape[0]), names, fontsize=7)
        b.set_xlabel("lifelong expert")
        b.set_title(f"per token type ({rows[0][0]})", fontsize=9)
        made.append(_save(fig, out / "coefficients.png"))
    return made


def format_summary(summary: dict) -> str:
    lines = []
    for t, r in summary["tasks"].items():
        s = f"{t:<26} success {r['success']:.2f}"
        if "mean_K" in r:
            s += f"  mean K {r['mean_K']:.2f}  K per phase " + " ".join(f"{v:.2f}" for v in r["K_per_phase"].values())
        if "coef_per_expert" in r:
            s += "  coefficients " + " ".join(f"{v:.2f}" for v in r["coef_per_expert"])
        lines.append(s)
    if "pearson_r_K_dynamics" in summary:
        lines.append(f"K vs |f_o - f_(o-T)|: Pearson r {summary['pearson_r_K_dynamics']:.2f}; mean K "
                     f"{summary['mean_K_low_dynamics']:.2f} (lowest quarter) -> {summary['mean_K_high_dynamics']:.2f} "
                     f"(highest quarter) (paper: r 0.47, K 1.55 -> 3.08)")
    return "\n".join(lines)


def analyze_missing(run_dirs, episodes: int) -> None:
    """`analyze` (episodes per task) on every final checkpoint of `run_dirs` with DyMoES or
    LiMoEAM layers that has no analysis yet (what `limode report --analyze N` shows)."""
    from limode.checkpoint import read_spec

    for d in run_dirs:
        for ck in sorted(Path(d).glob("*/seed*")):
            if not (ck / "model.safetensors").exists() or (ck / "analysis" / "routing.json").exists():
                continue
            spec = read_spec(ck)
            routes = (spec.get("adapters") or {}).get("kind") == "limoeam" or spec["policy"].get("moe")
            if routes:
                analyze(ck, None, episodes, ck / "analysis")


__all__ = ["analyze", "analyze_missing", "summarize", "phases", "format_summary", "record_episode"]
