"""The policy as a rollout runs it: a window of cached frame tokens per episode.

A frame's tokens depend on that frame and the instruction only, so a rollout encodes each new
frame once and keeps the window's earlier tokens; the transformer and the head run on the window
for the newest step's action (equal to `Policy.select_action` on the same frames). Evaluation,
`limode analyze`, the policy server and `limode bench` all step a policy through this class:

    rp = RolloutPolicy(policy, lang)          # lang (n, D): one row per episode
    rp.observe(first_obs)                     # the episode start repeats its first frame, as in training
    actions = rp.act()                        # (n, A)
    rp.observe(next_obs, rows=idx)            # slide the windows of rows idx by one frame
"""
from __future__ import annotations

import torch


class RolloutPolicy:
    """`policy` stepped through cached frame-token windows, `lang` (n, D) one instruction row per
    episode. `window` (n, T, n_tok, C), None before the first `observe`, may be set from windows
    kept elsewhere (the server keeps one per connection). `all_tokens`: every token through every
    block (routing statistics of every token, `limode analyze`)."""

    def __init__(self, policy, lang: torch.Tensor, window: torch.Tensor | None = None, all_tokens: bool = False):
        self.policy, self.lang, self.window, self.all_tokens = policy, lang, window, all_tokens
        self.T = policy.cfg.history
        self.encode_frames, self.act_from_tokens = policy.encode_frames, policy.act_from_tokens

    def compile(self, **options) -> "RolloutPolicy":
        """The encoder pass and the window's forward through `torch.compile` (`limode bench --compile`)."""
        self.encode_frames = torch.compile(self.encode_frames, **options)
        self.act_from_tokens = torch.compile(self.act_from_tokens, **options)
        return self

    @torch.no_grad()
    def encode(self, obs: dict[str, torch.Tensor], rows: torch.Tensor | None = None) -> torch.Tensor:
        """Tokens of one new frame per row: obs {key: (m, *shape)} -> (m, n_tok, C)."""
        lang = self.lang if rows is None else self.lang[rows]
        return self.encode_frames(obs, lang)

    @torch.no_grad()
    def observe(self, obs: dict[str, torch.Tensor], rows: torch.Tensor | None = None,
                fresh: torch.Tensor | None = None) -> None:
        """Add the new frames obs {key: (m, *shape)} of `rows` (m of the n episodes; all by default).
        Rows in `fresh` (a bool (m,) mask; every row before a window exists) start an episode: their
        window is the frame repeated T times; the others slide by one frame."""
        tok = self.encode(obs, rows).unsqueeze(1)  # (m, 1, n_tok, C)
        if self.window is None:
            if rows is not None:
                raise ValueError("RolloutPolicy.observe: the first frames must cover every row")
            self.window = tok.repeat(1, self.T, 1, 1)
            return
        old = self.window if rows is None else self.window[rows]  # (m, T, n_tok, C)
        new = torch.cat([old[:, 1:], tok], dim=1)
        if fresh is not None:
            new = torch.where(fresh.to(new.device)[:, None, None, None], tok.expand_as(new), new)
        if rows is None:
            self.window = new
        else:
            self.window[rows] = new

    @torch.no_grad()
    def act(self, rows: torch.Tensor | None = None) -> torch.Tensor:
        """The newest step's action of `rows` (all by default) -> (m, A)."""
        if self.window is None:
            raise ValueError("RolloutPolicy.act before observe: no frame in the window yet")
        window, lang = (self.window, self.lang) if rows is None else (self.window[rows], self.lang[rows])
        return self.act_from_tokens(window, self.all_tokens, lang)
