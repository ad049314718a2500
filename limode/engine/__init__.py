"""The engine, by what it does:

* `demos`: the demonstrations a run trains on (recorded or read, cached; held-out demos).
* `pretrain`: stage 1, multi-task pre-training of a backbone.
* `lifelong`: stage 2, LIBERO's lifelong loop over a `Learner`, writing nothing.
* `run`: the jobs of `limode run` / `limode lifelong`, one scheduler, resume, reuse, results.
"""
