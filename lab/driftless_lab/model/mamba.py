"""EVC-Mamba (paper section III-B): normalization, up-projection, n_k post-norm Mamba blocks, NIG head.

Parameter names are the bundle contract (docs/model-bundle.md): the Rust native backend
reads `weights.safetensors` by these names and must reproduce `forward` exactly.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .nig import nig_from_raw
from .scan import DEFAULT_CHUNK, selective_ssm

N_INPUTS = 9


class MambaMixer(nn.Module):
    """The reference mamba_simple mixer (no fused kernels), with explicit recurrent state."""

    def __init__(self, d_model: int, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: int | None = None, dt_min: float = 1e-3, dt_max: float = 0.1):
        super().__init__()
        self.d_model, self.d_state, self.d_conv = d_model, d_state, d_conv
        self.d_inner = expand * d_model
        self.dt_rank = dt_rank if dt_rank is not None else math.ceil(d_model / 16)
        di, N, R = self.d_inner, d_state, self.dt_rank
        self.in_proj = nn.Linear(d_model, 2 * di, bias=False)
        self.conv1d = nn.Conv1d(di, di, kernel_size=d_conv, groups=di, bias=True)
        self.x_proj = nn.Linear(di, R + 2 * N, bias=False)
        self.dt_proj = nn.Linear(R, di, bias=True)
        self.out_proj = nn.Linear(di, d_model, bias=False)
        # reference initialization
        nn.init.uniform_(self.dt_proj.weight, -R ** -0.5, R ** -0.5)
        dt = torch.exp(torch.rand(di) * (math.log(dt_max) - math.log(dt_min)) + math.log(dt_min)).clamp(min=1e-4)
        with torch.no_grad():
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))
        self.A_log = nn.Parameter(torch.log(torch.arange(1, N + 1, dtype=torch.float32)).repeat(di, 1))
        self.D = nn.Parameter(torch.ones(di))

    def _ssm_inputs(self, x):
        """delta [.., di], B [.., N], C [.., N] from the conv output x [.., di]."""
        R, N = self.dt_rank, self.d_state
        dbc = self.x_proj(x)
        dt, Bm, Cm = dbc[..., :R], dbc[..., R:R + N], dbc[..., R + N:]
        delta = F.softplus(self.dt_proj(dt))
        return delta, Bm, Cm

    def forward(self, h, conv_state=None, ssm_state=None, chunk: int = DEFAULT_CHUNK):
        """h [B, L, d] -> (out [B, L, d], conv_state_out [B, di, d_conv-1], ssm_state_out [B, di, N]).

        States None = zero state (the start of a window)."""
        Bsz, L, _ = h.shape
        xz = self.in_proj(h)
        x, z = xz[..., :self.d_inner], xz[..., self.d_inner:]
        xt = x.transpose(1, 2)  # [B, di, L]
        if conv_state is None:
            xt_pad = F.pad(xt, (self.d_conv - 1, 0))
        else:
            xt_pad = torch.cat([conv_state, xt], dim=2)
        conv_out_state = xt_pad[:, :, xt_pad.shape[2] - (self.d_conv - 1):]
        x = F.silu(F.conv1d(xt_pad, self.conv1d.weight, self.conv1d.bias, groups=self.d_inner)).transpose(1, 2)
        delta, Bm, Cm = self._ssm_inputs(x)
        A = -torch.exp(self.A_log)  # [di, N]
        y, h_last = selective_ssm(delta, A, Bm, Cm, x, ssm_state, chunk)
        y = (y + x * self.D) * F.silu(z)
        return self.out_proj(y), conv_out_state, h_last

    def step(self, h, conv_state, ssm_state):
        """One sample: h [B, d], conv_state [B, di, d_conv-1] (oldest first), ssm_state [B, di, N]."""
        xz = self.in_proj(h)
        x, z = xz[..., :self.d_inner], xz[..., self.d_inner:]
        conv_in = torch.cat([conv_state, x.unsqueeze(-1)], dim=2)  # [B, di, d_conv]
        x = (conv_in * self.conv1d.weight.squeeze(1)).sum(-1) + self.conv1d.bias
        x = F.silu(x)
        delta, Bm, Cm = self._ssm_inputs(x)
        A = -torch.exp(self.A_log)
        ssm = torch.exp(delta.unsqueeze(-1) * A) * ssm_state + (delta * x).unsqueeze(-1) * Bm.unsqueeze(1)
        y = torch.matmul(ssm, Cm.unsqueeze(-1)).squeeze(-1) + x * self.D
        y = y * F.silu(z)
        return self.out_proj(y), conv_in[:, :, 1:], ssm


class MambaBlock(nn.Module):
    """H_{k+1} = LN(H_k + Mamba(H_k)) (post-norm, paper eq. mamba)."""

    def __init__(self, d_model, **kw):
        super().__init__()
        self.mixer = MambaMixer(d_model, **kw)
        self.norm = nn.LayerNorm(d_model, eps=1e-5)

    def forward(self, h, conv_state=None, ssm_state=None, chunk=DEFAULT_CHUNK):
        y, cs, ss = self.mixer(h, conv_state, ssm_state, chunk)
        return self.norm(h + y), cs, ss

    def step(self, h, conv_state, ssm_state):
        y, cs, ss = self.mixer.step(h, conv_state, ssm_state)
        return self.norm(h + y), cs, ss


class EVCMamba(nn.Module):
    """Raw SI OSD [B, L, 9] -> physical NIG parameters [B, 8] at the last step."""

    architecture = "evc-mamba"

    def __init__(self, d_model: int = 64, n_layers: int = 2, d_state: int = 16, d_conv: int = 4, expand: int = 2,
                 dt_rank: int | None = None, n_inputs: int = N_INPUTS):
        super().__init__()
        self.register_buffer("norm_mean", torch.zeros(n_inputs))
        self.register_buffer("norm_std", torch.ones(n_inputs))
        self.register_buffer("out_scale", torch.ones(2))
        self.register_buffer("out_offset", torch.zeros(2))
        self.up = nn.Linear(n_inputs, d_model)
        self.layers = nn.ModuleList(
            MambaBlock(d_model, d_state=d_state, d_conv=d_conv, expand=expand, dt_rank=dt_rank)
            for _ in range(n_layers))
        self.head = nn.Linear(d_model, 8)
        m = self.layers[0].mixer
        self.hyper = {"d_model": d_model, "n_layers": n_layers, "d_state": d_state, "d_conv": d_conv,
                      "expand": expand, "d_inner": m.d_inner, "dt_rank": m.dt_rank}

    # -- shapes of the recurrent state
    def zero_state(self, batch: int, device=None):
        h = self.hyper
        return (torch.zeros(h["n_layers"], batch, h["d_inner"], h["d_conv"] - 1, device=device),
                torch.zeros(h["n_layers"], batch, h["d_inner"], h["d_state"], device=device))

    def hidden(self, osd, state=None, chunk=DEFAULT_CHUNK):
        """Last layer's hidden states [B, L, d] for all steps and the state after the last step."""
        h = self.up((osd - self.norm_mean) / self.norm_std)
        cs_out, ss_out = [], []
        for k, layer in enumerate(self.layers):
            cs = None if state is None else state[0][k]
            ss = None if state is None else state[1][k]
            h, cs, ss = layer(h, cs, ss, chunk)
            cs_out.append(cs)
            ss_out.append(ss)
        return h, (torch.stack(cs_out), torch.stack(ss_out))

    def nig(self, h):
        return nig_from_raw(self.head(h), self.out_scale, self.out_offset)

    def raw(self, h):
        return self.head(h)

    def forward(self, osd):
        """Window mode: from zero state, the NIG parameters at the window's last sample."""
        h, _ = self.hidden(osd)
        return self.nig(h[:, -1])

    def forward_seq(self, osd, state=None, chunk=DEFAULT_CHUNK):
        """Streaming with the parallel scan: NIG at every step [B, L, 8] and the final state."""
        h, st = self.hidden(osd, state, chunk)
        return self.nig(h), st

    def step(self, osd, conv_state, ssm_state):
        """One raw sample [B, 9] and the state -> (nig [B, 8], conv_state_out, ssm_state_out)."""
        h = self.up((osd - self.norm_mean) / self.norm_std)
        cs_out, ss_out = [], []
        for k, layer in enumerate(self.layers):
            h, cs, ss = layer.step(h, conv_state[k], ssm_state[k])
            cs_out.append(cs)
            ss_out.append(ss)
        return self.nig(h), torch.stack(cs_out), torch.stack(ss_out)


class StepModule(nn.Module):
    """The step graph's signature (for ONNX export)."""

    def __init__(self, model: EVCMamba):
        super().__init__()
        self.model = model

    def forward(self, osd, conv_state, ssm_state):
        return self.model.step(osd, conv_state, ssm_state)
