"""Causal temporal transformer (nanoGPT-style) with a pluggable FFN per block.

Tokens are laid out time-major, `n_tok` tokens per timestep; a token may attend to every token
of its own and earlier timesteps (block-causal mask). Blocks 1, 3, 5, ... ("every other block")
use DyMoES as their FFN when a DyMoES config is given.
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from limode.sections import DyMoESConfig
from limode.moe.dymoes import FFN, DyMoES
from limode.moe.routing import RoutingInputs, routed


class Attention(nn.Module):
    def __init__(self, dim: int, n_heads: int, dropout: float):
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor, mask: torch.Tensor, keep: torch.Tensor | None = None,
                routing: RoutingInputs | None = None) -> torch.Tensor:
        """x (B, L, C), mask (L, L) -> (B, L, C); with `keep` (Lq,) token indices, only those tokens'
        outputs (B, Lq, C): keys and values still come from every token. `routing` goes to
        adapted linears (LiMoEAM)."""
        B, L, C = x.shape
        q, k, v = routed(self.qkv, x, routing).split(C, dim=-1)  # (B, L, C) each
        if keep is not None:
            q, mask = q[:, keep], mask[keep]
        Lq = q.shape[1]
        q = q.reshape(B, Lq, self.n_heads, C // self.n_heads).transpose(1, 2)  # (B, nh, Lq, hs)
        k, v = (t.view(B, L, self.n_heads, C // self.n_heads).transpose(1, 2) for t in (k, v))  # (B, nh, L, hs)
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0)
        return routed(self.proj, y.transpose(1, 2).reshape(B, Lq, C), routing)


class Block(nn.Module):
    def __init__(self, dim: int, n_heads: int, dropout: float, moe: DyMoESConfig | None):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, n_heads, dropout)
        self.ffn = DyMoES(dim, 4 * dim, moe, dropout) if moe is not None else FFN(dim, 4 * dim, dropout)
        self.drop = nn.Dropout(dropout)

    def forward(self, x, mask, dyn, keep=None, routing: RoutingInputs | None = None):
        """With `keep` (token indices), only those tokens' outputs: (B, len(keep), C)."""
        h = self.drop(self.attn(self.ln1(x), mask, keep, routing))
        if keep is not None:
            x, dyn = x[:, keep], (None if dyn is None else dyn[:, keep])
        x = x + h
        return x + self.ffn(self.ln2(x), dyn, routing)


class TemporalTransformer(nn.Module):
    def __init__(self, dim: int, n_layers: int, n_heads: int, history: int, n_tok: int, dropout: float,
                 moe: DyMoESConfig | None = None):
        super().__init__()
        self.n_tok = n_tok
        self.time_emb = nn.Parameter(torch.zeros(history, 1, dim))
        self.type_emb = nn.Parameter(torch.zeros(1, n_tok, dim))
        nn.init.normal_(self.time_emb, std=0.02)
        nn.init.normal_(self.type_emb, std=0.02)
        self.blocks = nn.ModuleList(
            Block(dim, n_heads, dropout, moe if (moe is not None and i % 2 == 1) else None) for i in range(n_layers))
        self.ln = nn.LayerNorm(dim)

    def forward(self, tokens: torch.Tensor, dyn: torch.Tensor | None = None, outputs: str = "all",
                lang: torch.Tensor | None = None) -> torch.Tensor:
        """tokens (B, T, n_tok, C), dyn (B, T, C) per-timestep visual dynamics, lang (B, D) the
        instructions (for adapted linears that route on them) ->
            outputs="all":     (B, T, n_tok, C), every token
            outputs="actions": (B, T, C), the action-query token (the first) of every timestep
            outputs="last":    (B, 1, C), the action-query token of the newest timestep
        The last block computes only the requested tokens (the others reach no output through it);
        their values equal those of "all"."""
        B, T, n, C = tokens.shape
        x = (tokens + self.time_emb[:T] + self.type_emb).reshape(B, T * n, C)  # (B, L, C) time-major
        t_idx = torch.arange(T, device=x.device).repeat_interleave(n)  # (L,)
        mask = t_idx[:, None] >= t_idx[None, :]  # (L, L) block-causal
        d = None if dyn is None else dyn.unsqueeze(2).expand(B, T, n, C).reshape(B, T * n, C)
        if outputs == "all":
            keep = None
        elif outputs == "actions":
            keep = torch.arange(0, T * n, n, device=x.device)  # (T,)
        elif outputs == "last":
            keep = torch.tensor([(T - 1) * n], device=x.device)  # (1,)
        else:
            raise ValueError(f"outputs must be 'all', 'actions' or 'last', got {outputs!r}")
        last = len(self.blocks) - 1
        ffn = self.blocks[last].ffn
        # a sequence-level router ("Shared MoE" ablation) averages every token: no subset there
        subset = keep if not (isinstance(ffn, DyMoES) and not ffn.cfg.token_wise) else None
        for i, blk in enumerate(self.blocks):
            keep_i = subset if i == last else None
            x = blk(x, mask, d, keep_i, RoutingInputs(d, keep_i, lang))  # routing: for adapted linears
        if keep is not None and subset is None:
            x = x[:, keep]
        return self.ln(x).reshape(B, T, n, C) if keep is None else self.ln(x)

    def moe_layers(self) -> list[DyMoES]:
        return [b.ffn for b in self.blocks if isinstance(b.ffn, DyMoES)]
