"""Checkpoints: weights as safetensors, everything needed to rebuild the policy as JSON.

    DIR/model.safetensors   the state dict
    DIR/config.json         {"policy": PolicyConfig, "obs_shapes", "action_dim", "lang_dim",
                             "adapters": null | {"kind": "limoeam"|"tasklora", "n_experts", ...},
                             "benchmark", "tasks", ...}
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

from safetensors.torch import load_file, save_file

from limode.config import PolicyConfig, from_dict
from limode.policy.model import Policy
from limode.utils import atomic_write, read_json, write_json_atomic


def save_checkpoint(policy: Policy, directory: Path, adapters: dict | None = None, **meta) -> Path:
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().cpu().contiguous().clone() for k, v in policy.state_dict().items()}  # a GPU policy's too
    with atomic_write(directory / "model.safetensors") as tmp:
        save_file(state, str(tmp))
    spec = {"policy": dataclasses.asdict(policy.cfg), "obs_shapes": {k: list(v) for k, v in policy.obs_shapes.items()},
            "action_dim": policy.action_dim, "lang_dim": policy.lang_dim, "adapters": adapters, **meta}
    write_json_atomic(directory / "config.json", spec)
    return directory


def read_spec(directory: Path) -> dict:
    path = Path(directory) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: a checkpoint directory holds config.json and model.safetensors")
    spec = read_json(path)
    for key in ("policy", "obs_shapes", "action_dim", "lang_dim"):
        if key not in spec:
            raise ValueError(f"{path}: missing key {key!r}")
    return spec


def build_policy(spec: dict, source: str = "config") -> Policy:
    try:
        cfg = from_dict(PolicyConfig, spec["policy"])
    except (TypeError, ValueError) as e:
        raise ValueError(f"{source}: bad 'policy' section ({e})") from None
    policy = Policy(cfg, {k: tuple(v) for k, v in spec["obs_shapes"].items()}, spec["action_dim"], spec["lang_dim"])
    ad = spec.get("adapters")
    if ad:
        try:
            checkpoint_learner(spec).rebuild(policy, ad)
        except (ValueError, TypeError) as err:
            raise ValueError(f"{source}: {err}") from None
    return policy


def checkpoint_learner(spec: dict):
    """The learner class that rebuilds and runs the checkpoint of `spec` (its `select_task`,
    `needs_task_id()`, `per_instruction`)."""
    from limode.learners import for_checkpoint

    return for_checkpoint(spec.get("adapters"))


def check_spec(directory: Path, spec: dict, expect: dict) -> None:
    """A checkpoint's spec against what a run expects of it (obs_shapes / action_dim / lang_dim):
    the first key that differs is an error naming the file."""
    for key, want in expect.items():
        have = spec.get(key)
        if key == "obs_shapes":
            have = {k: tuple(v) for k, v in (have or {}).items()}
            want = {k: tuple(v) for k, v in want.items()}
        if have != want:
            raise ValueError(f"{Path(directory) / 'config.json'}: {key} is {have}, but this run expects {want}")


def load_checkpoint(directory: Path, expect: dict | None = None) -> tuple[Policy, dict]:
    """Rebuild and load a policy. `expect` (obs_shapes/action_dim/lang_dim) guards against
    loading a checkpoint made for another configuration."""
    directory = Path(directory)
    spec = read_spec(directory)
    check_spec(directory, spec, expect or {})
    policy = build_policy(spec, str(directory / "config.json"))
    weights = directory / "model.safetensors"
    if not weights.exists():
        raise FileNotFoundError(f"{weights} not found")
    try:
        state = load_file(str(weights))
    except Exception as e:  # safetensors raises its own error types on corrupt files
        raise ValueError(f"{weights}: unreadable safetensors file ({e})") from None
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(v.isfinite().all())]
    if bad:
        raise ValueError(f"{weights}: {len(bad)} of {len(state)} tensors hold NaN or inf values (first: {bad[0]}); "
                         f"a diverged checkpoint is not loaded")
    try:
        missing, unexpected = policy.load_state_dict(state, strict=False)
    except RuntimeError as e:  # shape mismatches
        first = str(e).split("\n\t")[1] if "\n\t" in str(e) else str(e)
        raise ValueError(f"{weights} does not match {directory / 'config.json'}: {first.strip()}") from None
    if missing or unexpected:
        raise ValueError(f"{weights} does not match {directory / 'config.json'}: missing keys {missing[:5]}, "
                         f"unexpected keys {unexpected[:5]}")
    return policy.eval(), spec
