"""The TAIL/LIBERO-style policy, top to bottom.

Per timestep t of the history window the policy builds `n_tok` tokens:
    [action query, visual_1 .. visual_V, proprio]
where visual tokens come from camera images (ConvEncoder) or, in state mode, from the object-state
vector (StateEncoder); both are FiLM-conditioned on the instruction embedding, which is how the
language enters (paper: "FiLM fuses vision and language tokens; the fused embedding is
concatenated with proprioception tokens"). A block-causal
transformer mixes them over time; the output at the action-query token of each timestep feeds the
GMM head. DyMoES layers receive the visual temporal difference of each timestep (mean visual
token at t minus the one at the window's oldest step).

Batch contract (what `limode.data` yields and what rollouts build):
    obs:     {key: (B, T, *shape)}  float state vectors, uint8 images (H, W, 3)
    lang:    (B, D_lang)            instruction embedding
    actions: (B, T, A)              in [-1, 1]           (training only)
    valid:   (B, T) bool            False on start-of-episode padding (training only)
"""
from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn

from limode.sections import PolicyConfig
from limode.moe.routing import RoutingInputs
from limode.policy.encoders import ConvEncoder, StateEncoder
from limode.policy.gmm import GMMHead
from limode.policy.transformer import TemporalTransformer

PROPRIO = "proprio"


class Policy(nn.Module):
    def __init__(self, cfg: PolicyConfig, obs_shapes: dict[str, tuple[int, ...]], action_dim: int, lang_dim: int):
        super().__init__()
        if PROPRIO not in obs_shapes:
            raise ValueError(f"obs_shapes must contain {PROPRIO!r}, got keys {sorted(obs_shapes)}")
        self.cfg, self.action_dim, self.lang_dim = cfg, action_dim, lang_dim
        self.obs_shapes = {k: tuple(v) for k, v in obs_shapes.items()}
        C = cfg.embed_dim
        self.visual_keys = sorted(k for k in obs_shapes if k != PROPRIO)
        if not self.visual_keys:
            raise ValueError("the policy needs at least one visual/object observation besides proprio")
        enc = {}
        for k in self.visual_keys:
            shape = self.obs_shapes[k]
            if len(shape) == 1:
                enc[k] = StateEncoder(shape[0], C, lang_dim)
            elif cfg.vision == "clip":
                from limode.policy.clip import CLIPEncoder

                enc[k] = CLIPEncoder(C, lang_dim, cfg.clip)
                if cfg.clip_frozen:
                    enc[k].vision.requires_grad_(False)
            else:
                enc[k] = ConvEncoder(C, lang_dim)
        enc[PROPRIO] = StateEncoder(self.obs_shapes[PROPRIO][0], C)
        self.encoders = nn.ModuleDict(enc)
        self.action_query = nn.Parameter(torch.zeros(C))
        self.n_tok = 2 + len(self.visual_keys)
        self.transformer = TemporalTransformer(C, cfg.n_layers, cfg.n_heads, cfg.history, self.n_tok,
                                               cfg.dropout, cfg.moe)
        self.head = GMMHead(C, action_dim, cfg.gmm_modes, cfg.gmm_min_std)
        # state normaliser, fitted on the pre-training data and saved inside the policy
        for k, shape in self.obs_shapes.items():
            if len(shape) == 1:
                self.register_buffer(f"mean_{k}", torch.zeros(shape))
                self.register_buffer(f"std_{k}", torch.ones(shape))

    # ------------------------------------------------------------------ normaliser
    def set_normalizer(self, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Fit on the pre-training data. Dimensions that never vary there (e.g. a second object
        absent from every base task) keep unit scale: dividing by a ~0 std would blow up the
        values a later task puts there."""
        for k, (mean, std) in stats.items():
            std = torch.as_tensor(std, dtype=torch.float32)
            getattr(self, f"mean_{k}").copy_(torch.as_tensor(mean))
            getattr(self, f"std_{k}").copy_(torch.where(std < 1e-3, torch.ones_like(std), std))

    # ------------------------------------------------------------------ frozen image tower (stage 2)
    def frozen_towers(self) -> list[nn.Module]:
        """With `cfg.frozen_vision`: the conv image encoders' towers, which stage 2 neither trains nor
        adapts (every learner); empty otherwise."""
        return [m for k in self._frozen_keys() for m in self.encoders[k].tower()]

    def _frozen_keys(self) -> list[str]:
        """The visual keys whose conv tower `cfg.frozen_vision` freezes in stage 2."""
        return [k for k in self.visual_keys if self.cfg.frozen_vision and isinstance(self.encoders[k], ConvEncoder)]

    def freeze_vision(self) -> None:
        for m in self.frozen_towers():
            m.requires_grad_(False)

    def feature_shapes(self) -> dict[str, tuple[int]]:
        """Per-step shape of the observation keys a batch may carry as tower features instead of images."""
        return {k: (self.encoders[k].feature_dim,) for k in self._frozen_keys()}

    @torch.no_grad()
    def frame_features(self, key: str, frames: np.ndarray, lang: torch.Tensor, chunk: int = 512) -> np.ndarray:
        """The frozen tower of `key` on frames (N, H, W, 3) uint8 with their instructions lang (N, D)
        -> (N, feature_dim) float32, in chunks (a task's frames at once would not fit a cache)."""
        enc = self.encoders[key]
        dev = self.action_query.device  # .to / .cpu: no-ops on the CPU
        out = [enc.features(torch.from_numpy(frames[i:i + chunk]).to(dev), lang[i:i + chunk].to(dev)).cpu().numpy()
               for i in range(0, len(frames), chunk)]
        return np.concatenate(out).astype(np.float32, copy=False)

    def check_obs(self, obs: dict[str, torch.Tensor]) -> None:
        feats = self.feature_shapes()
        for k, shape in self.obs_shapes.items():
            if k not in obs:
                raise ValueError(f"observation key {k!r} missing; the policy expects {sorted(self.obs_shapes)}")
            if k in feats and tuple(obs[k].shape[2:]) == feats[k]:
                continue  # precomputed tower features (frozen_vision)
            if tuple(obs[k].shape[2:]) != shape:
                raise ValueError(f"observation {k!r} has shape {tuple(obs[k].shape[2:])} per step; "
                                 f"the policy expects {shape}")

    # ------------------------------------------------------------------ model
    def encode_frames(self, obs: dict[str, torch.Tensor], lang: torch.Tensor) -> torch.Tensor:
        """Per-frame tokens: obs {key: (N, *shape)}, lang (N, D) -> (N, n_tok, C).

        A frame's tokens depend on that frame and the instruction only, so a rollout encodes each
        new frame once and keeps the window's earlier tokens (`act_from_tokens`)."""
        routing = RoutingInputs(lang=lang)  # for adapted linears that route on the instruction

        def run(k):
            x = obs[k]
            if len(self.obs_shapes[k]) == 1:
                x = (x.float() - getattr(self, f"mean_{k}")) / getattr(self, f"std_{k}")
            return self.encoders[k](x, lang, routing)  # (N, C)

        visual = torch.stack([run(k) for k in self.visual_keys], dim=1)  # (N, V, C)
        proprio = run(PROPRIO).unsqueeze(1)  # (N, 1, C)
        N, _, C = visual.shape
        return torch.cat([self.action_query.expand(N, 1, C), visual, proprio], dim=1)

    @staticmethod
    def dynamics(tokens: torch.Tensor) -> torch.Tensor:
        """f_o - f_{o-T} per timestep from the window's tokens (B, T, n_tok, C) -> (B, T, C): the mean
        visual token at each step minus the one at the window's oldest step."""
        f = tokens[:, :, 1:-1].mean(2)  # (B, T, C); token layout [query, visual..., proprio]
        return f - f[:, :1]

    def encode(self, obs: dict[str, torch.Tensor], lang: torch.Tensor):
        """-> tokens (B, T, n_tok, C), dyn (B, T, C)."""
        self.check_obs(obs)
        B, T = obs[PROPRIO].shape[:2]
        flat = {k: obs[k].reshape(B * T, *obs[k].shape[2:]) for k in self.obs_shapes}
        tokens = self.encode_frames(flat, lang.repeat_interleave(T, dim=0)).reshape(B, T, self.n_tok, -1)
        return tokens, self.dynamics(tokens)

    def distribution(self, obs, lang, last_only: bool = False, all_tokens: bool = False):
        return self._head(*self.encode(obs, lang), last_only, all_tokens, lang)

    def _head(self, tokens, dyn, last_only: bool, all_tokens: bool = False, lang: torch.Tensor | None = None):
        """The GMM of every timestep (B, T, ...) or of the newest (B, 1, ...). The transformer
        computes only the action-query outputs the head reads, unless `all_tokens` (every token
        through every block: for hooks and routing statistics that look at all tokens). `lang`
        (B, D) goes to layers that route on the instruction."""
        if all_tokens:
            h = self.transformer(tokens, dyn, lang=lang)[:, :, 0]  # (B, T, C) outputs at the action-query tokens
            h = h[:, -1:] if last_only else h
        else:
            h = self.transformer(tokens, dyn, "last" if last_only else "actions", lang=lang)  # (B, T or 1, C)
        keep = torch.tensor([dyn.shape[1] - 1], device=dyn.device) if last_only else None
        # the head's top-any LiMoEAM layers route on these steps' dynamics
        return self.head(h, RoutingInputs(dyn, keep, lang))

    def forward(self, batch: dict, all_tokens: bool = False, valid_total=None) -> tuple[torch.Tensor, dict]:
        """Behaviour-cloning NLL over valid timesteps -> (loss, info). `valid_total` replaces the
        batch's own count of valid timesteps as the denominator (data-parallel ranks: the global
        count over ranks, so the ranks' averaged gradients are the global batch's)."""
        means, stds, logits = self.distribution(batch["obs"], batch["lang"], all_tokens=all_tokens)
        logp = GMMHead.log_prob(means, stds, logits, batch["actions"])  # (B, T)
        valid = batch["valid"].float()
        denom = valid.sum().clamp(min=1.0) if valid_total is None else valid_total
        nll = -(logp * valid).sum() / denom
        return nll, {"nll": float(nll.detach())}

    @torch.no_grad()
    def select_action(self, obs: dict[str, torch.Tensor], lang: torch.Tensor) -> torch.Tensor:
        """Action for the newest step of each window: obs {key: (B, T, ...)}, lang (B, D) -> (B, A)."""
        means, stds, logits = self.distribution(obs, lang, last_only=True)
        return GMMHead.mode_action(means[:, -1], stds[:, -1], logits[:, -1])

    @torch.no_grad()
    def act_from_tokens(self, tokens: torch.Tensor, all_tokens: bool = False, lang: torch.Tensor | None = None) -> torch.Tensor:
        """Action for the newest step from a window of cached frame tokens (B, T, n_tok, C) -> (B, A);
        equals `select_action` on the frames those tokens came from (and their instructions lang
        (B, D), which only layers that route on the instruction need)."""
        means, stds, logits = self._head(tokens, self.dynamics(tokens), True, all_tokens, lang)
        return GMMHead.mode_action(means[:, -1], stds[:, -1], logits[:, -1])

    def rdr_loss(self) -> torch.Tensor:
        layers = self.transformer.moe_layers()
        if not layers:
            return self.action_query.new_zeros(())
        return torch.stack([m.rdr_loss() for m in layers]).sum()
