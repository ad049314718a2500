"""The sections of a RunConfig: the policy, a training stage, the demonstrations, the evaluation,
serving.

Typed dataclasses that every layer may read (the policy reads PolicyConfig, a learner its
TrainConfig); `limode.config` composes them with the learners' own sections into `RunConfig` and
holds the presets, above the learner and benchmark registries. `limode.config` re-exports these
names, so `from limode.config import PolicyConfig` works as well.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field, fields

from limode.moe.dymoes import DyMoESConfig
from limode.typed import at_least, check_choice, positive, range_text, Typed


@dataclass
class PolicyConfig(Typed):
    """TAIL/LIBERO-style transformer policy.

    Fields:
        obs_mode: "state" (proprio + object state vectors) or "image" (camera images + proprio).
        embed_dim: token width C.
        n_layers / n_heads: temporal transformer depth and heads.
        history: history window T (paper: 10).
        dropout: dropout inside the transformer.
        language: "minilm" (all-MiniLM-L6-v2 sentence embeddings, cached) or "onehot" (tests).
        image_size: side of the square camera images in image mode.
        vision: image encoder in image mode: "conv" (small CNN trained from scratch, the CPU
            default) or "clip" (CLIP ViT through transformers: the paper's backbone).
        clip: CLIP weights for vision="clip": a local folder / cached model id, or "random-B/32",
            "random-B/16" (same sizes, random weights) or "tiny" (tests). See limode.policy.clip.
        clip_frozen: keep the CLIP tower frozen in pre-training (TAIL trains FiLM, the temporal
            decoder and the head on top of CLIP).
        clip_blocks_adapted: how many of the last CLIP layers get adapters in stage 2 (TAIL's
            "later layers").
        frozen_vision: stage 2 keeps the conv image encoder's tower (convs, their FiLM layers,
            keypoints) as stage 1 left it, for every learner, and trains on its per-frame features,
            computed once per demonstration frame (exact: nothing in front of them trains); the
            projection to tokens and everything after it train as before. No adapters go inside
            the tower. What makes image-regime runs affordable on a CPU (docs/speed.md).
        gmm_modes / gmm_min_std: GMM head (paper/TAIL: 5 modes, min std 1e-4).
        moe: DyMoES in every other block; None gives the dense backbone.
    """

    obs_mode: str = "state"
    embed_dim: int = 128
    n_layers: int = 4
    n_heads: int = 4
    history: int = 10
    dropout: float = 0.1
    language: str = "minilm"
    image_size: int = 64
    vision: str = "conv"
    clip: str = "tiny"
    clip_frozen: bool = True
    clip_blocks_adapted: int = 4
    frozen_vision: bool = False
    gmm_modes: int = 5
    gmm_min_std: float = 1e-4
    moe: DyMoESConfig | None = None

    def validate(self):
        for name in ("embed_dim", "n_layers", "n_heads", "history", "image_size", "gmm_modes"):
            at_least(self, name, 1)
        at_least(self, "clip_blocks_adapted", 0)
        positive(self, "gmm_min_std")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"PolicyConfig.dropout must be in [0, 1), got {self.dropout}")
        check_choice("PolicyConfig.obs_mode", self.obs_mode, ("state", "image"))
        check_choice("PolicyConfig.language", self.language, ("minilm", "onehot"))
        check_choice("PolicyConfig.vision", self.vision, ("conv", "clip"))
        if self.embed_dim % self.n_heads:
            raise ValueError(f"PolicyConfig.embed_dim ({self.embed_dim}) must divide by n_heads ({self.n_heads})")


@dataclass
class TrainConfig(Typed):
    """Optimisation of one stage (paper stage 2: AdamW 1e-4, batch 32, 10 epochs, eval every 2)."""

    epochs: int = 10
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 100.0
    eval_every: int = 2
    max_steps_per_epoch: int | None = None  # cap on batches per epoch (None = full pass)

    def validate(self):
        for name, low in (("epochs", 0), ("batch_size", 1), ("weight_decay", 0), ("eval_every", 0)):
            at_least(self, name, low)
        at_least(self, "max_steps_per_epoch", 1, optional=True)
        positive(self, "lr")
        positive(self, "grad_clip", allow_inf=True)  # inf: no clipping

    def eval_epochs(self) -> list[int]:
        """The epochs after which a lifelong task's success is measured: 0, eval_every, ..., the last."""
        return sorted(set(range(0, self.epochs + 1, self.eval_every or self.epochs or 1)) | {self.epochs})


@dataclass
class DataConfig(Typed):
    """Demonstrations.

    Fields:
        demos_per_task: successful scripted-expert episodes kept per task.
        data_dir: folder of demo hdf5 files (or a LeRobot dataset) to read, as given; only `limode
            demos` records into it (None: limode's cache, $LIMODE_CACHE/demos/<benchmark>).
        extra_steps: steps recorded after the first success (the policy must learn to hold).
        action_noise: std of the Gaussian noise added to the executed pose actions while
            recording, labels kept the expert's clean actions (DART); 0 records clean demos.
            None: the benchmark's `demo_action_noise`, 0.1 on LIBERO and on Meta-World.
        heldout_demos: demos per lifelong task recorded beyond `demos_per_task` (the expert's
            next layouts) and never trained on; > 0 measures, at the end of each task, the
            behaviour-cloning NLL of the task's policy on its training windows and on these
            (results' `fit`: does a method underfit, or fit as well and roll out worse?).
    """

    demos_per_task: int = 20
    data_dir: str | None = None
    extra_steps: int = 5
    action_noise: float | None = None
    heldout_demos: int = 0

    def validate(self):
        at_least(self, "demos_per_task", 1)
        at_least(self, "heldout_demos", 0)
        at_least(self, "extra_steps", 0)
        at_least(self, "action_noise", 0, optional=True)


@dataclass
class EvalConfig(Typed):
    """Rollout evaluation on held-out seeded layouts.

    Fields:
        episodes: episodes per task per evaluation.
        max_steps: step cap per episode (None: the benchmark's own cap, 500 on Meta-World).
        max_steps_factor: if set, a task's cap is this factor times its mean demo length (at most
            max_steps), like LIBERO's per-suite caps set from demo lengths.
        workers: parallel rollout / demo worker processes.
    """

    episodes: int = 10
    max_steps: int | None = None
    max_steps_factor: float | None = None
    workers: int = 2

    def validate(self):
        at_least(self, "episodes", 1)
        at_least(self, "workers", 1)
        at_least(self, "max_steps", 1, optional=True)
        at_least(self, "max_steps_factor", 0, optional=True)  # 0 or None: the benchmark's cap


API_KEY_ENV = "LIMODE_API_KEY"


def api_key_from_env(given: str | None) -> str | None:
    return given if given is not None else (os.environ.get(API_KEY_ENV) or None)


def _opt(default, help: str, low: int | None = None, high: int | None = None):
    """A serving setting: its default, its `limode serve --flag` help, its allowed integer range."""
    return field(default=default, metadata={"help": help, "range": (low, high)})


@dataclass
class ServeConfig:
    """`limode serve`'s settings (its flags are made from these fields)."""
    host: str = _opt("127.0.0.1", "address to listen on")
    port: int = _opt(8000, "port (0 picks a free one)", 0, 65535)
    task: str | None = _opt(None, "task of connections that name none")
    api_key: str | None = _opt(None, "require this key (header 'Authorization: Api-Key KEY'); "
                               f"default: ${API_KEY_ENV}, none if unset")
    max_batch: int = _opt(32, "observations per batched forward", 1)
    batch_window_ms: float = _opt(2.0, "how long a batch waits for more clients' observations (ms)")
    max_queue: int = _opt(256, "pending observations before clients wait", 1)
    max_message_bytes: int = _opt(4 << 20, "larger frames close their connection", 1)
    max_connections: int = _opt(256, "more are refused with 503", 1)
    threads: int = _opt(1, "torch threads of the inference thread", 1)

    def __post_init__(self):
        for f in fields(self):
            low, high = f.metadata["range"]
            v = getattr(self, f.name)
            if (low is not None and v < low) or (high is not None and v > high):
                raise ValueError(f"--{f.name.replace('_', '-')} must be {range_text(low, high)}, got {v}")


__all__ = ["PolicyConfig", "TrainConfig", "DataConfig", "EvalConfig", "DyMoESConfig", "ServeConfig", "API_KEY_ENV",
           "api_key_from_env"]
