import pytest
import torch
import torch.distributions as D

from limode.eval.metrics import lifelong_metrics
from limode.policy import GMMHead


def test_gmm_log_prob_matches_torch_distributions():
    torch.manual_seed(0)
    head = GMMHead(16, 4, modes=5, min_std=1e-4)
    h, a = torch.randn(7, 3, 16), torch.rand(7, 3, 4) * 2 - 1
    means, stds, logits = head(h)
    ref = D.MixtureSameFamily(D.Categorical(logits=logits), D.Independent(D.Normal(means, stds), 1)).log_prob(a)
    torch.testing.assert_close(GMMHead.log_prob(means, stds, logits, a), ref, rtol=1e-5, atol=1e-5)
    assert means.abs().max() < 1 and stds.min() >= 1e-4


def test_mode_action_is_mean_of_heaviest_component():
    means = torch.tensor([[[0.1, 0.2], [0.5, -0.5], [0.9, 0.9]]])
    logits = torch.tensor([[0.0, 3.0, 1.0]])
    torch.testing.assert_close(GMMHead.mode_action(means, torch.ones_like(means), logits), torch.tensor([[0.5, -0.5]]))


def test_lifelong_metrics_hand_computed():
    S = [[0.8, None, None], [0.6, 0.9, None], [0.4, 0.7, 1.0]]
    curves = [[0.2, 0.8, 0.6], [0.0, 0.9, 0.5], [0.5, 1.0, 1.0]]
    m = lifelong_metrics(S, curves)
    # held curves: [.2,.8,.8] [0,.9,.9] [.5,1,1] -> means .6 .6 .8333
    assert m["fwt"] == pytest.approx((0.6 + 0.6 + 5 / 6) / 3)
    # NBT: task0 mean(.8-.6, .8-.4)=.3, task1 .9-.7=.2, task2 0
    assert m["nbt"] == pytest.approx(0.5 / 3)
    # AUC: (.6+.6+.4)/3, (.6+.7)/2, .8333/1
    assert m["auc"] == pytest.approx((1.6 / 3 + 0.65 + 5 / 6) / 3)


def test_metrics_beyond_libero_see_the_drop_after_selection():
    # the curves select 0.8 / 0.9 / 1.0; each diagonal entry is measured after end_task and lower
    S = [[0.7, None, None], [0.6, 0.5, None], [0.4, 0.7, 0.9]]
    curves = [[0.2, 0.8, 0.6], [0.0, 0.9, 0.5], [0.5, 1.0, 1.0]]
    m = lifelong_metrics(S, curves)
    assert m["final"] == pytest.approx((0.4 + 0.7 + 0.9) / 3)
    # against S[k][k]: task0 mean(.7-.6, .7-.4) = .2, task1 .5-.7 = -.2, task2 0
    assert m["nbt"] == pytest.approx(0.0)
    # against the selected checkpoint: task0 mean(.8-.6, .8-.4) = .3, task1 .9-.7 = .2, task2 0
    assert m["nbt_selected"] == pytest.approx(0.5 / 3)
    # drops below the selected success right after each task: .1, .4, .1
    assert m["replay_drop"] == pytest.approx(0.4)
    # where end_task changes nothing the diagonal is the selected success: no drop, both NBTs agree
    same = lifelong_metrics([[0.8, None], [0.6, 0.9]], [[0.2, 0.8], [0.0, 0.9]])
    assert same["replay_drop"] == 0.0 and same["nbt_selected"] == pytest.approx(same["nbt"])


def test_lifelong_metrics_rejects_incomplete_matrix():
    with pytest.raises(ValueError, match=r"success_matrix\[1\]\[0\]"):
        lifelong_metrics([[1.0, None], [None, 1.0]], [[1.0], [1.0]])


def test_seeds_are_aggregated_as_mean_and_std():
    from limode.eval.report import aggregate

    def record(s00, s11, curve0):
        S = [[s00, None], [0.5, s11]]
        curves = [curve0, [0.0, s11]]
        return {"tasks": ["a", "b"], "success_matrix": S, "curves": curves, "selected": [max(curve0), s11],
                "router_drift": None, "metrics": lifelong_metrics(S, curves),
                "trainable_params": 10, "total_params": 20, "replay_bytes_per_task": [4, 4], "wall_s": 1.0}

    runs = [record(1.0, 0.8, [0.0, 1.0]), record(0.6, 0.4, [0.2, 0.6])]
    rec = aggregate(runs, [0, 1])
    for m in ("fwt", "nbt", "auc", "final", "nbt_selected", "replay_drop"):
        vals = [r["metrics"][m] for r in runs]
        assert rec["metrics"][m] == pytest.approx(sum(vals) / 2)
        assert rec["metrics_std"][m] == pytest.approx(abs(vals[0] - vals[1]) / 2)  # population std (ddof 0)
    assert rec["success_matrix"] == [[pytest.approx(0.8), None], [pytest.approx(0.5), pytest.approx(0.6)]]
    assert [r["seed"] for r in rec["per_seed"]] == [0, 1]
    assert rec["selected"] == [pytest.approx(0.8), pytest.approx(0.6)]  # mean over seeds, per task
    assert [r["selected"] for r in rec["per_seed"]] == [[1.0, 0.8], [0.6, 0.4]]
