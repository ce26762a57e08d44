"""The Transformer controllers (root trajectory, velocity factor) and their FC ablation.

The layers are the standard post-norm Transformer ones (Vaswani et al.: multi-head attention,
ReLU feed-forward, residual add and layer norm after each), written out here rather than taken
from ``torch.nn.TransformerEncoderLayer``, whose per-call overhead dominates on windows of
u = 7 tokens; the attention itself is ``F.scaled_dot_product_attention`` (``Attention.fused``;
the written-out softmax is kept as the reference path).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


def sinusoidal_encoding(length: int, dim: int) -> torch.Tensor:
    """(length, dim) fixed positional encoding of Vaswani et al."""
    pos = torch.arange(length, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(length, dim)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)[:, : dim // 2]
    return pe


class Attention(nn.Module):
    # True: torch's F.scaled_dot_product_attention; False: the same maths written out (the plain
    # reference path, kept for the equivalence test and the convergence benchmark's baseline).
    fused = True

    def __init__(self, d_model: int, heads: int):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(d_model, d_model)
        self.kv = nn.Linear(d_model, 2 * d_model)
        self.proj = nn.Linear(d_model, d_model)

    def forward(self, x: torch.Tensor, memory: torch.Tensor | None = None, kv: torch.Tensor | None = None) -> torch.Tensor:
        """Attend from x (B, Lq, D) to memory (B, Lk, D), or to its projection ``kv``
        (B, Lk, 2D) = ``self.kv(memory)`` computed beforehand."""
        B, Lq, D = x.shape
        h = self.heads
        q = self.q(x).reshape(B, Lq, h, D // h).transpose(1, 2)  # (B, h, Lq, hd)
        kv = self.kv(memory) if kv is None else kv
        k, v = kv.reshape(B, kv.shape[1], 2, h, D // h).permute(2, 0, 3, 1, 4)
        if self.fused:
            out = F.scaled_dot_product_attention(q, k, v)
        else:
            att = torch.softmax(q @ k.transpose(-1, -2) / math.sqrt(D // h), dim=-1)  # (B, h, Lq, Lk)
            out = att @ v
        return self.proj(out.transpose(1, 2).reshape(B, Lq, D))


class Block(nn.Module):
    """Post-norm Transformer layer: self-attention, optional cross-attention, feed-forward."""

    def __init__(self, d_model: int, heads: int, ff: int, cross: bool):
        super().__init__()
        self.self_att = Attention(d_model, heads)
        self.norm1 = nn.LayerNorm(d_model)
        self.cross_att = Attention(d_model, heads) if cross else None
        self.norm2 = nn.LayerNorm(d_model) if cross else None
        self.ff = nn.Sequential(nn.Linear(d_model, ff), nn.ReLU(), nn.Linear(ff, d_model))
        self.norm3 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, memory_kv: torch.Tensor | None = None, only: int | None = None) -> torch.Tensor:
        """memory_kv: the cross-attention's key/value projection of the encoder memory.
        only: compute the output of that token alone (B, 1, D); every token's output depends on
        the others only through attention keys and values, so this is the same number."""
        q = x if only is None else x[:, only:only + 1]
        x = self.norm1(q + self.self_att(q, x))
        if self.cross_att is not None:
            x = self.norm2(x + self.cross_att(x, kv=memory_kv))
        return self.norm3(x + self.ff(x))


class TransformerController(nn.Module):
    """Encoder on the target window, decoder on the mixture window (cross-attending to the
    encoder: the encoder-to-decoder skip connections), final linear on the centre token.

    The encoder half sees only given controls, so ``encode`` runs once for every time step of
    a transition before the recurrent loop, together with each decoder layer's key/value
    projection of it (the same maths as projecting inside every step, in one batched call);
    ``decode`` runs per step.
    """

    def __init__(self, in_dim: int, window: int, d_model: int, heads: int, ff: int, layers: int, out: int):
        super().__init__()
        self.window = window
        self.embed_target = nn.Linear(in_dim, d_model)
        self.embed_mixture = nn.Linear(in_dim, d_model)
        self.register_buffer("pe", sinusoidal_encoding(window, d_model), persistent=False)
        self.encoder = nn.ModuleList([Block(d_model, heads, ff, cross=False) for _ in range(layers)])
        self.decoder = nn.ModuleList([Block(d_model, heads, ff, cross=True) for _ in range(layers)])
        self.out = nn.Linear(d_model, out)

    def encode(self, target: torch.Tensor) -> torch.Tensor:
        """(B, N, u, in) target windows of every step -> (B, N, layers, u, 2d): each decoder
        layer's key/value projection of the encoder memory."""
        B, N, u, _ = target.shape
        x = self.embed_target(target).reshape(B * N, u, -1) + self.pe
        for layer in self.encoder:
            x = layer(x)
        memory = x.reshape(B, N, u, -1)
        return torch.stack([layer.cross_att.kv(memory) for layer in self.decoder], 2)

    def decode(self, mixture: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """(B, u, in) mixture window, (B, layers, u, 2d) ``encode`` output of this step -> (B, out)."""
        y = self.embed_mixture(mixture) + self.pe
        last = len(self.decoder) - 1
        for i, layer in enumerate(self.decoder):
            y = layer(y, memory[:, i], only=self.window // 2 if i == last else None)
        return self.out(y[:, -1] if self.decoder else y[:, self.window // 2])


class FCController(nn.Module):
    """The "Condition-FC" ablation: two fully connected layers on both windows."""

    def __init__(self, in_dim: int, window: int, hidden: int, out: int):
        super().__init__()
        self.window = window
        self.net = nn.Sequential(nn.Linear(2 * window * in_dim, hidden), nn.PReLU(), nn.Linear(hidden, out))

    def encode(self, target: torch.Tensor) -> torch.Tensor:
        return target.flatten(-2)  # (B, N, u*in)

    def decode(self, mixture: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([mixture.flatten(-2), memory], -1))
