"""Every registered learner's state round-trips through the run directory's format (safetensors +
JSON, no pickle): a fresh learner on the same backbone given the saved state trains the next task
exactly as the learner it was saved from."""
import json

import numpy as np
import pytest
import torch

from limode import rundir
from limode.config import DyMoESConfig, PolicyConfig, RunConfig
from limode.learners import available, get_learner, make_learner
from limode.policy import Policy
from limode.utils import pack
from test_learners import SHAPES, cfg, demos

SMALL = {"rank": 2, "replay_tokens": 16, "replay_epochs": 1, "post_replay_epochs": 2, "replay_batch": 16}


def make(name):
    """test_learners' `make`, LiMoDE+ and the after-task replay small too: the same backbone each call."""
    base = cfg()
    c = RunConfig(policy=base.policy, lifelong=base.lifelong, learners={
        "limode": SMALL, "limode_plus": SMALL, "l2m": {"rank": 2}, "tail": {"rank": 2}, "er": {"memories_per_task": 8},
        "packnet": {"post_prune_epochs": 1}})
    cls = get_learner(name)
    pcfg = c.policy if cls.backbone == "dense" else PolicyConfig(**{**c.policy.__dict__, "moe": DyMoESConfig()})
    torch.manual_seed(0)
    return make_learner(name, Policy(pcfg, SHAPES, 4, 3), c), c


def _task(learner, k, ds, lang, c, seed):
    """Task k briefly (start_task, one epoch, end_task) from fixed RNG states; its losses."""
    torch.manual_seed(seed)
    data = learner.training_data(k, ds, lang, c.policy.history, list(SHAPES))
    learner.start_task(k, data)
    rng = np.random.default_rng(seed)
    losses = [learner.observe(b)["loss"] for b in data.epoch(8, rng)]
    learner.end_task(k, data)
    return losses


def _flat(learner):
    tensors = {}
    doc = pack(learner.state_dict(), "learner", tensors)
    return tensors, json.dumps(doc)


@pytest.mark.parametrize("name", available())
def test_learner_state_round_trips_and_the_next_task_trains_identically(name, tmp_path):
    learner, c = make(name)
    ds = [demos(i) for i in range(3)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(2):
        _task(learner, k, ds, lang, c, seed=k)
    path = tmp_path / "state" / "job"
    rundir.save_state(path, {"learner": learner.state_dict()})
    assert sorted(f.name for f in path.iterdir()) == ["state.json", "tensors.safetensors"]
    assert json.loads((path / "state.json").read_text())["schema"] == rundir.STATE_SCHEMA
    rundir.save_state(path, {"learner": learner.state_dict()})  # over an existing state
    assert sorted(f.name for f in path.parent.iterdir()) == ["job"]

    fresh, _ = make(name)  # the same backbone, as a resumed job builds it
    fresh.load_state_dict(rundir.load_state(path)["learner"])
    (a, ja), (b, jb) = _flat(learner), _flat(fresh)
    assert ja == jb and a.keys() == b.keys()
    for n in a:
        assert a[n].dtype == b[n].dtype and torch.equal(a[n], b[n]), n

    want, got = (_task(x, 2, ds, lang, c, seed=7) for x in (learner, fresh))
    assert got == want
    (a, ja), (b, jb) = _flat(learner), _flat(fresh)
    assert ja == jb and a.keys() == b.keys()
    for n in a:
        assert torch.equal(a[n], b[n]), f"{name}: {n} differs after the third task"
    obs = {key: torch.zeros(1, 3, *s) for key, s in SHAPES.items()}
    for j in range(3):
        torch.manual_seed(0)
        x = learner.policy_for_task(j).select_action(obs, torch.as_tensor(lang[j:j + 1]))
        torch.manual_seed(0)
        y = fresh.policy_for_task(j).select_action(obs, torch.as_tensor(lang[j:j + 1]))
        assert torch.equal(x, y)


def test_limoeam_replay_memory_round_trips_with_its_dtypes(tmp_path):
    learner, c = make("limode")
    ds = [demos(i) for i in range(2)]
    lang = np.eye(3, dtype=np.float32)
    for k in range(2):
        _task(learner, k, ds, lang, c, seed=k)
    rundir.save_state(tmp_path / "s", {"learner": learner.state_dict()})
    fresh, _ = make("limode")
    fresh.load_state_dict(rundir.load_state(tmp_path / "s")["learner"])
    for a, b in zip(learner.banks, fresh.banks):
        assert len(a.memory) == len(b.memory) == 2 and a.memory_instruction == b.memory_instruction
        for ea, eb in zip(a.memory, b.memory):
            assert isinstance(eb, tuple) and len(ea) == len(eb) == 3
            for x, y in zip(ea, eb):
                assert (x is None) == (y is None)
                if x is not None:
                    assert x.dtype == y.dtype == torch.float16 and torch.equal(x, y)


def test_a_state_of_another_schema_or_structure_is_refused(tmp_path):
    learner, _ = make("tail")
    rundir.save_state(tmp_path / "s", {"learner": learner.state_dict()})
    doc = json.loads((tmp_path / "s" / "state.json").read_text())
    (tmp_path / "s" / "state.json").write_text(json.dumps({**doc, "schema": 99}))
    with pytest.raises(ValueError, match="schema 99"):
        rundir.load_state(tmp_path / "s")
    grown, c = make("tail")
    ds, lang = [demos(0)], np.eye(3, dtype=np.float32)
    _task(grown, 0, ds, lang, c, seed=0)
    state = grown.state_dict()
    state["adapters"] = {**state["adapters"], "rank": 5}
    with pytest.raises(ValueError, match="do not match"):
        make("tail")[0].load_state_dict(state)


def test_job_state_rng_and_recovery_and_an_old_pickle(tmp_path):
    """The job's RNG states come back as they were; a kill between save_state's two renames leaves
    the previous state found aside; an old run's pickle (`state/<job>.pt`) reads as the same values
    and the next save replaces it by the new format."""
    import random

    from limode.utils import (generator_from, generator_state, legacy_numpy_from, legacy_numpy_state,
                              python_random_from, python_random_state)

    learner, _ = make("seqft")
    out = tmp_path / "run"
    rng = np.random.default_rng(3)
    rng.random(5)
    np.random.seed(1)
    random.seed(2)
    torch.manual_seed(4)
    state = {"fingerprint": "f", "next_task": 1, "rows": {"S": [[0.5, None]], "curves": [[0.0, 1.0]]},
             "learner": learner.state_dict(), "rng": generator_state(rng), "torch_rng": torch.get_rng_state(),
             "numpy_rng": legacy_numpy_state(np.random.get_state()),
             "python_rng": python_random_state(random.getstate())}
    legacy = rundir.legacy_state_path(out, "seqft", 0)
    legacy.parent.mkdir(parents=True)
    torch.save({**state, "learner": learner, "rng": rng, "numpy_rng": np.random.get_state(),
                "python_rng": random.getstate()}, legacy)
    assert rundir.find_state(out, "seqft", 0) == legacy
    for path in (legacy, None):
        if path is None:
            rundir.save_state(rundir.state_path(out, "seqft", 0), state)
            assert not legacy.exists()
            path = rundir.find_state(out, "seqft", 0)
            assert path == rundir.state_path(out, "seqft", 0)
        got = rundir.load_state(path)
        assert got["rows"] == state["rows"] and got["fingerprint"] == "f"
        assert generator_from(got["rng"]).random() == generator_from(state["rng"]).random()
        assert torch.equal(got["torch_rng"], state["torch_rng"])
        np.random.set_state(legacy_numpy_from(got["numpy_rng"]))
        random.setstate(python_random_from(got["python_rng"]))
        a, b = np.random.random(), random.random()
        np.random.set_state(legacy_numpy_from(state["numpy_rng"]))
        random.setstate(python_random_from(state["python_rng"]))
        assert (a, b) == (np.random.random(), random.random())
        fresh, _ = make("seqft")
        fresh.load_state_dict(got["learner"])
        assert all(torch.equal(v, learner.policy.state_dict()[k]) for k, v in fresh.policy.state_dict().items())
    path = rundir.state_path(out, "seqft", 0)
    path.rename(path.parent / f".{path.name}.old")  # killed between the renames
    assert rundir.find_state(out, "seqft", 0) == path.parent / f".{path.name}.old"
    rundir.save_state(path, state)
    assert sorted(p.name for p in path.parent.iterdir()) == ["seqft-seed0"]
