"""Checkpoints written by earlier code (tests/golden/, one per learner, made by
tests/golden/make_golden.py) load with today's code and give the outputs they gave then."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from limode.checkpoint import checkpoint_learner, load_checkpoint
from limode.learners import available

GOLDEN = Path(__file__).parent / "golden"
_spec = importlib.util.spec_from_file_location("make_golden", GOLDEN / "make_golden.py")
make_golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(make_golden)


def test_every_learner_has_a_golden_checkpoint():
    assert {d.name for d in GOLDEN.iterdir() if d.is_dir() and not d.name.startswith("_")} == set(available())


@pytest.mark.parametrize("name", sorted(d.name for d in GOLDEN.iterdir() if (d / "config.json").exists()))
def test_golden_checkpoint_loads_and_gives_its_outputs(name):
    policy, spec = load_checkpoint(GOLDEN / name)
    assert spec["method"] == name
    want = load_file(str(GOLDEN / name / "expected.safetensors"))
    for j in range(make_golden.TASKS):
        got = make_golden.outputs(policy, j, checkpoint_learner(spec).select_task)
        for key, value in got.items():
            torch.testing.assert_close(value, want[key], rtol=1e-5, atol=1e-6, msg=f"{name} {key}")
