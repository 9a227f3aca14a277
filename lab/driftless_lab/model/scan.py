"""The selective scan h_t = a_t * h_{t-1} + u_t, vectorized in pure PyTorch.

`a` (the discretized decay exp(delta*A), in (0, 1]) and `u` (delta*B*x) are
[batch, L, d_inner, d_state]. The sequence is cut into chunks of `chunk` steps
and solved as a two-level scan: (1) every chunk's local end state and its
cumulative decay, computed for all chunks at once (a loop over the `chunk`
positions inside a chunk, each op vectorized over all chunks); (2) a short loop
over the chunks carries the state across chunk boundaries; (3) the states of
every chunk, all chunks at once, from their carried-in state. A sequence of L
steps takes ~2*chunk + L/chunk vectorized steps instead of L (a 36000-step drive
with chunk 64: ~690), every product is of factors in (0, 1], so nothing
overflows or underflows into NaN however long the sequence (no exp of a positive
cumulative sum, unlike a naive log-space cumsum). The work is O(L) (unlike
Hillis-Steele doubling, which costs log2(chunk) full passes and is 4x slower on a
memory-bound CPU).

`selective_ssm` fuses discretization, scan and read-out (y_t = C_t . h_t) into an
autograd Function whose backward is the adjoint recurrence g_t = dh_t + a_{t+1} g_{t+1}
run as the same scan reversed, so training stores only `a` and the states.
"""

from __future__ import annotations

import math

import torch

DEFAULT_CHUNK = 16


def _chunking(L: int, chunk: int) -> int:
    """Chunk length: about sqrt(L) for long sequences, never above L."""
    T = max(chunk, int(math.isqrt(max(L, 1))))
    return max(1, min(T, L))


def _scan_plain(a: torch.Tensor, u: torch.Tensor, h0: torch.Tensor | None, chunk: int = DEFAULT_CHUNK):
    """All states h [B, L, D, N] of h_t = a_t h_{t-1} + u_t from h0 [B, D, N] (None: zero).

    Out-of-place ops only: differentiable by autograd and traceable for ONNX export."""
    B, L, D, N = u.shape
    T = _chunking(L, chunk)
    pad = (-L) % T
    if pad:  # padding at the end (a = 1, u = 0) changes nothing before it
        a = torch.cat([a, torch.ones_like(a[:, :pad])], dim=1)
        u = torch.cat([u, torch.zeros_like(u[:, :pad])], dim=1)
    nc = (L + pad) // T
    a = a.reshape(-1, nc, T, D, N)  # -1: a dynamic batch in exported graphs
    u = u.reshape(-1, nc, T, D, N)
    # (1) local chunk-end states (from zero) and chunk decays, all chunks at once
    he, pe = u[:, :, 0], a[:, :, 0]
    for t in range(1, T):
        he = a[:, :, t] * he + u[:, :, t]
        pe = pe * a[:, :, t]
    # (2) carry across chunks
    carry = torch.zeros_like(u[:, 0, 0]) if h0 is None else h0
    carries = []
    for c in range(nc):
        carries.append(carry)
        carry = he[:, c] + pe[:, c] * carry
    h = torch.stack(carries, dim=1)  # [B, nc, D, N] state before each chunk
    # (3) every state, all chunks at once
    out = []
    for t in range(T):
        h = a[:, :, t] * h + u[:, :, t]
        out.append(h)
    hs = torch.stack(out, dim=2).reshape(-1, nc * T, D, N)
    return hs[:, :L] if pad else hs


@torch.no_grad()
def _scan_fast(a, u, h0, chunk: int = DEFAULT_CHUNK, reverse: bool = False, out=None):
    """The same scan without autograd, in place into one output buffer (no padding copies).

    reverse: h_t = a_t h_{t+1} + u_t, from h0 (the state after the last step)."""
    B, L, D, N = u.shape
    if out is None:
        out = torch.empty_like(u)
    if L == 0:
        return out
    T = _chunking(L, chunk)
    nc = L // T
    L0 = nc * T
    # the whole chunks: [0, L0) forward, or [L - L0, L) in reverse; the remainder stepwise
    lo = L - L0 if reverse else 0
    ac = a[:, lo:lo + L0].reshape(B, nc, T, D, N)
    uc = u[:, lo:lo + L0].reshape(B, nc, T, D, N)
    oc = out[:, lo:lo + L0].view(B, nc, T, D, N)
    ts = range(T - 1, -1, -1) if reverse else range(T)
    cs = range(nc - 1, -1, -1) if reverse else range(nc)
    first, rest = ts[0], ts[1:]
    he = uc[:, :, first].clone()
    pe = ac[:, :, first].clone()
    for t in rest:
        at = ac[:, :, t]
        he.mul_(at).add_(uc[:, :, t])
        pe.mul_(at)
    carry = torch.zeros_like(he[:, 0]) if h0 is None else h0.clone()
    h = torch.empty_like(he)
    for c in cs:
        h[:, c] = carry
        carry = torch.addcmul(he[:, c], pe[:, c], carry)
    for t in ts:
        h.mul_(ac[:, :, t]).add_(uc[:, :, t])
        oc[:, :, t] = h
    # the remainder (fewer than T steps): after the chunks, or before them in reverse
    tail = range(lo - 1, -1, -1) if reverse else range(L0, L)
    for t in tail:
        carry = torch.addcmul(u[:, t], a[:, t], carry)
        out[:, t] = carry
    return out


def scan_sequential(a, u, h0=None):
    """Reference: the recurrence one step at a time (tests only)."""
    h = torch.zeros_like(u[:, 0]) if h0 is None else h0
    out = []
    for t in range(u.shape[1]):
        h = a[:, t] * h + u[:, t]
        out.append(h)
    return torch.stack(out, dim=1)


class _SelectiveSSM(torch.autograd.Function):
    """y_t = C_t . h_t with h_t = exp(delta_t A) h_{t-1} + delta_t x_t B_t, fused.

    Saves only a = exp(delta A) and the states (plus the small inputs); the backward is the
    adjoint scan in reverse and a few reductions written as batched MatMuls. h0 is a constant."""

    @staticmethod
    def forward(ctx, delta, A, Bm, Cm, x, h0, chunk):
        with torch.no_grad():
            a = torch.exp(delta.unsqueeze(-1) * A)
            u = (delta * x).unsqueeze(-1) * Bm.unsqueeze(2)
            h = _scan_fast(a, u, h0, chunk, out=u)  # in place over u
            y = torch.matmul(h, Cm.unsqueeze(-1)).squeeze(-1)
        ctx.save_for_backward(delta, A, Bm, Cm, x, h0, a, h)
        ctx.chunk = chunk
        h_last = h[:, -1].clone()
        ctx.mark_non_differentiable(h_last)
        return y, h_last

    @staticmethod
    def backward(ctx, gy, _g_last):
        delta, A, Bm, Cm, x, h0, a, h = ctx.saved_tensors
        B, L, D, N = h.shape
        gh = gy.unsqueeze(-1) * Cm.unsqueeze(2)  # dL/dh_t from y_t
        # g_t = gh_t + a_{t+1} g_{t+1}, g_{L-1} = gh_{L-1}: reverse scan over [0, L-1) with a[1:]
        g = gh
        if L > 1:
            _scan_fast(a[:, 1:], gh[:, :-1], gh[:, -1], ctx.chunk, reverse=True, out=g[:, :-1])
        gC = torch.matmul(gy.unsqueeze(2), h).squeeze(2)  # [B, L, N]
        dx = delta * x
        gBm = torch.matmul(dx.unsqueeze(2), g).squeeze(2)  # [B, L, N]
        g_dx = torch.matmul(g, Bm.unsqueeze(-1)).squeeze(-1)  # [B, L, D]
        # dL/d(delta A) = g_t * h_{t-1} * a_t
        gz = torch.empty_like(h)
        torch.mul(h[:, :-1], g[:, 1:], out=gz[:, 1:])
        if h0 is None:
            gz[:, 0].zero_()
        else:
            torch.mul(h0, g[:, 0], out=gz[:, 0])
        gz.mul_(a)
        g_delta = (gz * A).sum(-1)
        g_delta = g_delta + g_dx * x
        gA = torch.matmul(delta.reshape(B * L, D).t().unsqueeze(1),
                          gz.reshape(B * L, D, N).transpose(0, 1)).squeeze(1)  # [D, N]
        g_x = g_dx * delta
        return g_delta, gA, gBm, gC, g_x, None, None


def selective_ssm(delta, A, Bm, Cm, x, h0=None, chunk: int = DEFAULT_CHUNK):
    """(y [B, L, D] = C_t . h_t, h_last [B, D, N]) of the discretized selective SSM (no D skip).

    With autograd on: the fused Function (h0 treated as a constant); without: the in-place scan;
    under tracing / ONNX export: plain out-of-place ops (MatMul, no Einsum)."""
    tracing = torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()
    if not tracing and torch.is_grad_enabled() and any(
            t.requires_grad for t in (delta, A, Bm, Cm, x)):
        return _SelectiveSSM.apply(delta, A, Bm, Cm, x, h0, chunk)
    a = torch.exp(delta.unsqueeze(-1) * A)
    u = (delta * x).unsqueeze(-1) * Bm.unsqueeze(2)
    hs = _scan_plain(a, u, h0, chunk) if tracing else _scan_fast(a, u, h0, chunk, out=u)
    return torch.matmul(hs, Cm.unsqueeze(-1)).squeeze(-1), hs[:, -1]


def selective_scan(a, u, h0=None, chunk: int = DEFAULT_CHUNK):
    """All states [B, L, D, N] (plain autograd-able ops with grad, else the in-place scan)."""
    if torch.is_grad_enabled() or torch.jit.is_tracing() or torch.onnx.is_in_onnx_export():
        return _scan_plain(a, u, h0, chunk)
    return _scan_fast(a, u, h0, chunk)
