"""The Transformer baseline (paper Table I): same inputs, window and evidential head; window mode only.

Normalization, up-projection, a learned positional embedding, post-norm encoder layers
(multi-head self-attention over the window, GELU feed-forward), the NIG head on the last token.
Attention is written with Linear/MatMul/Softmax so the ONNX graph has no fused or Einsum ops.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .mamba import N_INPUTS
from .nig import nig_from_raw


class EncoderLayer(nn.Module):
    def __init__(self, d_model, n_heads, d_ff, dropout=0.0):
        super().__init__()
        assert d_model % n_heads == 0
        self.n_heads = n_heads
        self.qkv = nn.Linear(d_model, 3 * d_model)
        self.proj = nn.Linear(d_model, d_model)
        self.norm1 = nn.LayerNorm(d_model, eps=1e-5)
        self.ff1 = nn.Linear(d_model, d_ff)
        self.ff2 = nn.Linear(d_ff, d_model)
        self.norm2 = nn.LayerNorm(d_model, eps=1e-5)
        self.drop = nn.Dropout(dropout)

    def forward(self, h):
        B, L, d = h.shape
        H = self.n_heads
        dh = d // H
        q, k, v = self.qkv(h).reshape(-1, L, 3, H, dh).permute(2, 0, 3, 1, 4)  # each [B, H, L, dh]
        att = torch.softmax(torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(dh)), dim=-1)
        o = torch.matmul(att, v).transpose(1, 2).reshape(-1, L, d)
        h = self.norm1(h + self.drop(self.proj(o)))
        return self.norm2(h + self.drop(self.ff2(F.gelu(self.ff1(h)))))


class TransformerVS(nn.Module):
    architecture = "transformer"

    def __init__(self, d_model: int = 64, n_layers: int = 2, n_heads: int = 4, d_ff: int = 128,
                 window: int = 250, dropout: float = 0.0, n_inputs: int = N_INPUTS):
        super().__init__()
        self.register_buffer("norm_mean", torch.zeros(n_inputs))
        self.register_buffer("norm_std", torch.ones(n_inputs))
        self.register_buffer("out_scale", torch.ones(2))
        self.register_buffer("out_offset", torch.zeros(2))
        self.up = nn.Linear(n_inputs, d_model)
        self.pos = nn.Parameter(torch.randn(window, d_model) * 0.02)
        self.layers = nn.ModuleList(EncoderLayer(d_model, n_heads, d_ff, dropout) for _ in range(n_layers))
        self.head = nn.Linear(d_model, 8)
        self.window = window
        self.hyper = {"d_model": d_model, "n_layers": n_layers, "n_heads": n_heads, "d_ff": d_ff,
                      "dropout": dropout}

    def hidden(self, osd):
        L = osd.shape[1]
        h = self.up((osd - self.norm_mean) / self.norm_std) + self.pos[self.window - L:]
        for layer in self.layers:
            h = layer(h)
        return h

    def forward(self, osd):
        """Window [B, 250, 9] raw SI -> physical NIG [B, 8] (last token)."""
        return nig_from_raw(self.head(self.hidden(osd)[:, -1]), self.out_scale, self.out_offset)
