"""Stage 2: LIBERO's lifelong loop over a `Learner`, top to bottom, writing nothing.

For each task k of the sequence: the learner trains on it for `epochs`, its success is measured
after epochs 0, eval_every, ... (the curve), the best checkpoint is restored (LIBERO's rule), the
learner's end-of-task step runs (memories, replay, pruning), then every task seen so far is rolled
out: row k of the success matrix. `learn_sequence` yields after each task so that its caller (a
run's job, `limode.engine.run`) can save state and log; the loop itself does neither.
"""
from __future__ import annotations

import time
from typing import Callable, Iterator

import numpy as np
import torch

from limode.data import WindowDataset
from limode.learners.base import RoutingDiagnostics
from limode.utils import NonFiniteLoss, to_device


def new_rows(K: int) -> dict:
    """What the loop fills in, task by task: the success matrix S (row k: after task k), the
    curves, each task's selected success and its index in the curve, the router drift."""
    return {"S": [[None] * K for _ in range(K)], "curves": [], "selected": [], "selected_epoch": [], "drift": []}


def learn_sequence(learner, tasks: list[str], demo_list, lang, history: int, tc, rng, evaluate: Callable,
                   rows: dict, spent: dict, heldout: dict | None = None,
                   on_epoch: Callable | None = None) -> Iterator[int]:
    """LIBERO's protocol from the first task `rows` has no curve for; yields k after each task k
    with `rows` (and `spent`: train_s, eval_s) updated. `evaluate(j)` rolls out task j on
    `learner.policy_for_task(j)`; `heldout` (task -> Demos, `data.heldout_demos`) adds each task's
    BC fit to rows["fit"]; `on_epoch(k, event)` receives every epoch's loss (and success)."""
    S, curves, selected, drift = rows["S"], rows["curves"], rows["selected"], rows["drift"]
    selected_epoch = rows.setdefault("selected_epoch", [])
    keys = list(learner.policy.obs_shapes)
    for k in range(len(curves), len(tasks)):
        data = training_windows(learner, k, demo_list, lang, history, keys)
        fit: dict = {}

        def measure_fit(when: str, k=k, data=data, fit=fit):
            """The task's BC NLL on its training windows and held-out demos (data.heldout_demos)."""
            pol = learner.policy_for_task(k)
            fit[f"train_nll_{when}"] = bc_nll(pol, data)
            test = WindowDataset([heldout[tasks[k]]], lang[k:k + 1], history, keys)
            fit[f"heldout_nll_{when}"] = bc_nll(pol, with_features(learner, test))

        curve, (at, best), unchanged = learn_task(
            learner, k, data, tc, rng, evaluate, spent, measure=measure_fit if heldout else None,
            on_epoch=None if on_epoch is None else (lambda event, k=k: on_epoch(k, event)))
        S[k][:k + 1] = evaluate_row(k, best, unchanged, evaluate)
        curves.append(curve)
        selected.append(best)  # the restored checkpoint's success, before end_task
        selected_epoch.append(at)  # its index in the curve (0: before training)
        routed = isinstance(learner, RoutingDiagnostics)
        drift.append(learner.router_drift() if routed else None)
        if heldout:
            rows.setdefault("fit", []).append(fit)
        probe = learner.probe(k, evaluate, lambda j: training_windows(learner, j, demo_list, lang, history, keys)) \
            if routed else None
        if probe is not None:
            rows.setdefault("probes", []).append(probe)
        yield k


def learn_task(learner, k: int, data, tc, rng, evaluate, spent: dict, measure=None,
               on_epoch: Callable | None = None) -> tuple[list[float], tuple[int, float], bool]:
    """Train `learner` on task k for tc.epochs, evaluating after epochs 0, eval_every, ... and the
    last; the best checkpoint is restored (LIBERO's rule: replaced only on a strict improvement,
    so on ties the earliest), then end_task runs. Returns the success curve, (the restored
    checkpoint's index in the curve, its success) and whether end_task left its weights as they
    were. Training time (start_task, the epochs, end_task) is added to spent["train_s"].
    `measure(when)`, if given, runs on the restored checkpoint ("selected") and after end_task
    ("after"); it changes no weights and draws no random numbers. `on_epoch(event)` gets each
    epoch's {"epoch", "loss"[, "success"]}."""
    t = time.time()
    learner.start_task(k, data)  # LiMoDE: a forward over the task's windows for its new query
    spent["train_s"] += time.time() - t
    evals = tc.eval_epochs()
    curve = [evaluate(k)]  # epoch 0
    best, at, snap = curve[0], 0, learner.snapshot()
    for epoch in range(1, tc.epochs + 1):
        learner.start_epoch(epoch)
        t = time.time()
        losses = []
        for batch in data.epoch(tc.batch_size, rng, tc.max_steps_per_epoch):
            try:
                info = learner.observe(batch)
            except NonFiniteLoss as e:
                raise NonFiniteLoss(f"task {k + 1}, epoch {epoch}: {e}; no results written") from None
            losses.append(info["loss"])
        spent["train_s"] += time.time() - t
        event = {"epoch": epoch, "loss": float(np.mean(losses))}
        if epoch in evals:
            sr = evaluate(k)
            curve.append(sr)
            event["success"] = sr
            if sr > best:  # LIBERO's `prev_success_rate < success_rate`: ties keep the earliest
                best, at, snap = sr, len(curve) - 1, learner.snapshot()
        if on_epoch is not None:
            on_epoch(event)
    learner.restore(snap)
    if measure is not None:
        measure("selected")
    t, checked = time.time(), spent.get("check_s", 0.0)
    learner.end_task(k, data)  # memories; LiMoDE's after-task replay, PackNet's pruning and fine-tuning
    spent["train_s"] += time.time() - t - (spent.get("check_s", 0.0) - checked)  # its rollouts are not training
    if measure is not None:
        measure("after")
    return curve, (at, best), learner.same_as(snap)


def evaluate_row(k: int, best: float, unchanged: bool, evaluate) -> list[float]:
    """Row k of the success matrix: every task so far on the policy after task k. Rollouts are
    deterministic, so when end_task left the restored weights as they were, task k's entry is the
    success just measured on them; the other entries (and a changed task k) are rolled out."""
    return [best if (j == k and unchanged) else evaluate(j) for j in range(k + 1)]


def training_windows(learner, k: int, demo_list, lang, history: int, keys) -> WindowDataset:
    """The windows task k trains on (the learner's choice); with `policy.frozen_vision` their
    frames replaced by the frozen tower's features, computed once per frame."""
    return with_features(learner, learner.training_data(k, demo_list, lang, history, keys))


def with_features(learner, data: WindowDataset) -> WindowDataset:
    """`data` with its frames replaced by the frozen tower's features (`policy.frozen_vision`)."""
    for key in learner.policy.feature_shapes():
        data.obs[key] = learner.policy.frame_features(key, data.obs[key], data.lang[torch.from_numpy(data.task)])
    return data


@torch.no_grad()
def bc_nll(policy, data: WindowDataset, chunk: int = 256) -> float:
    """The behaviour-cloning NLL per valid timestep over every window of `data` (eval mode)."""
    was = policy.training
    policy.eval()
    device = next(policy.parameters()).device
    total = count = 0.0
    try:
        for s in range(0, len(data), chunk):
            batch = to_device(data.batch(np.arange(s, min(s + chunk, len(data)))), device)
            valid = float(batch["valid"].float().sum())
            total += float(policy(batch)[0]) * valid
            count += valid
    finally:
        policy.train(was)
    return total / max(count, 1.0)
