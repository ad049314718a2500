"""The paper's tools around a run: ablation rows on a run's checkpoints (`ablations`), routing
while a policy acts (`analyze`), grids of config changes on Ray (`sweep`) and the efficiency
figures (`bench`). Each is a `limode` command; none is imported by the training code."""
