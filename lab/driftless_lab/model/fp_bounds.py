"""Parity bounds derived from the arithmetic: a float64 reference and, for every output, a bound on how
far any fp32 evaluation of the same computation may lie from it.

A parity test runs one computation twice (PyTorch and ONNX Runtime, window and step mode, this CPU
and the one that wrote a bundle's parity.json) and compares. The difference is rounding, and how
large rounding may be follows from the computation, not from a constant:

* every fp32 operation rounds with a relative error of at most u = 2^-24 (the unit roundoff);
* a sum or dot product of K terms, computed in *any* order (any blocking, any thread split, with
  or without FMA), is within gamma_K * sum|terms| of the exact sum, gamma_K = K u / (1 - K u)
  (Higham, Accuracy and Stability of Numerical Algorithms, 2nd ed., section 3.1);
* exp, log, erf, sigmoid, softplus, tanh are library approximations, within FN_ULPS ulps of the
  result (sigmoid and erf: also of 1, as ONNX Runtime evaluates sigmoid as 0.5 + p/q);
* LayerNorm is bounded for the two-pass, Welford and one-pass (E[x^2] - m^2) algorithms alike.

So every operation j adds an error eps_j with |eps_j| <= b_j, a *local* bound that holds for every
evaluation order, computed here from the magnitudes of the float64 reference run. To first order
(terms of order u^2 are below 1e-4 of the bounds here) an output o then carries sum_j (do/deps_j)
eps_j, and two ways to bound that are implemented, both rigorous:

* `Adjoint`: |fp32 o - o| <= sum_j |do/deps_j| b_j, with the exact sensitivities from reverse-mode
  differentiation of the float64 computation (a first-order running error analysis by the
  adjoint; Linnainmaa 1976, Higham section 3.3). It keeps every cancellation of the network and
  is only the worst case over the signs of the eps_j: the tight bound, one reverse pass per output.
* `Forward`: every value carries e >= |error|, propagated as |J| e + b. It takes absolute values at
  every operation, so it is looser (about 10 times per Mamba layer), and costs one pass for every
  element of every output (all steps, the recurrent states).

The recurrence h_t = a_t h_{t-1} + x_t (a in [0, 1]): evaluated step by step (the step graph, the
native step) every term P_kt x_k of h_t (P_kt = a_{k+1} ... a_t) passes 2 (t - k) + 1 roundings; in
the chunked scan of scan.py (chunk states, carries, a final pass) at most 2 (t - k) + 2. Both are
within u sum_k (2 (t - k) + 3) P_kt |x_k| = sum_s P_st u (2 a_s S0_{s-1} + 3 |x_s|), S0 the scan of
|x| from |h0|: as if an error of that size entered with x_s at every step s.

Assumed, for every CPU and library: IEEE fp32 with round to nearest (results below the smallest
normal number may also be flushed to zero: a floor of 2^-126 on every local bound), classical matrix
products (no Strassen-like algorithm), library functions within FN_ULPS ulps. Not assumed: any
particular order of a sum, blocking, thread split, FMA contraction, or which of the usual
LayerNorm / softmax / softplus formulas a library uses.

`mamba` and `transformer` write the two models in either arithmetic; `MambaBounds` and
`TransformerBounds` are what the tests and parity.json (`export.parity_bounds`) use: the float64 reference, the Forward bound at every step
and the Adjoint bound at checkpoint steps (always the last one, window mode). The bounds are linear in
u: times U64 / U32 they bound a float64 evaluation, which is how they check that these formulas are
the models' (`model.double()` within that of the reference), so a change to a model that is not
carried here fails the parity tests instead of giving a wrong bound.

`pytest -s lab/tests/test_model.py | grep parity:` prints, for every comparison, the largest
deviation, the bound, and the fraction of the bound used (and for the real errors, how many times
over the bound they lie).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from driftless_lab.model.scan import _scan_fast

U32 = 2.0 ** -24
U64 = 2.0 ** -53
# the library functions (exp, log1p, erf, sigmoid, softplus, tanh of SLEEF, glibc, Eigen, MLAS), measured
# over [-30, 30] on this CPU: at most 2.4 ulp (ONNX Runtime's Softplus; its Sigmoid 2.6 u absolute, near
# 0 the 0.5 + p/q form loses the relative accuracy): 4 ulp assumed
FN_ULPS = 4
F64 = torch.float64


def gamma(k: int, u: float) -> float:
    return k * u / (1.0 - k * u)


class Val:
    """A value of the `Forward` arithmetic: float64 `v` and `e` >= |fp32 evaluation - v|."""

    def __init__(self, v, e):
        self.v, self.e = v, e

    def _map(self, name, *args):
        return Val(getattr(self.v, name)(*args), getattr(self.e, name)(*args))

    def __getitem__(self, idx):
        return Val(self.v[idx], self.e[idx])

    def unsqueeze(self, d):
        return self._map("unsqueeze", d)

    def transpose(self, a, b):
        return self._map("transpose", a, b)

    def reshape(self, *shape):
        return self._map("reshape", *shape)

    def permute(self, *dims):
        return self._map("permute", *dims)

    def unfold(self, *args):
        return self._map("unfold", *args)

    def __rmul__(self, c: float):
        """An exact scaling (a power of two)."""
        assert math.frexp(c)[0] in (0.5, -0.5), c
        return Val(c * self.v, abs(c) * self.e)

    @property
    def shape(self):
        return self.v.shape


def cat(xs, dim):
    if any(isinstance(x, Val) for x in xs):
        xs = [x if isinstance(x, Val) else Val(x, torch.zeros_like(x)) for x in xs]
        return Val(torch.cat([x.v for x in xs], dim), torch.cat([x.e for x in xs], dim))
    return torch.cat(xs, dim)


def stack(xs, dim=0):
    if isinstance(xs[0], Val):
        return Val(torch.stack([x.v for x in xs], dim), torch.stack([x.e for x in xs], dim))
    return torch.stack(xs, dim)


class _Scan(torch.autograd.Function):
    """h_t = a_t h_{t-1} + x_t along dim 1, its adjoint the same scan reversed (no per-step graph)."""

    @staticmethod
    def forward(ctx, a, x, h0):
        h = _scan_fast(a, x, h0)
        ctx.save_for_backward(a, h, h0)
        return h

    @staticmethod
    def backward(ctx, g):
        a, h, h0 = ctx.saved_tensors
        lam = _scan_fast(torch.cat([a[:, 1:], torch.ones_like(a[:, :1])], 1), g.contiguous(), None, reverse=True)
        prev = torch.cat([h0[:, None], h[:, :-1]], 1)
        return lam * prev, lam, a[:, 0] * lam[:, 0] if ctx.needs_input_grad[2] else None


class Arith:
    """The rules shared by both arithmetics: each operation's value and local rounding bound b."""

    forward = False

    def __init__(self, u: float = U32):
        self.u = u
        self.fn_rel = 2.0 * FN_ULPS * u  # an ulp is at most 2 u of the value
        # underflow: a result below the smallest normal number loses up to that much (flushed to zero)
        self.tiny = 2.0 ** -126 if u >= U32 else 2.0 ** -1022

    # values and their errors (`Forward` only)
    def V(self, x):
        return x.v if isinstance(x, Val) else torch.as_tensor(x, dtype=F64)

    def E(self, x):
        return x.e if isinstance(x, Val) else 0.0

    def exact(self, x):
        return torch.as_tensor(x, dtype=F64)

    def per_sample(self, t):
        """A value shared by all samples (a weight-derived constant), with a batch dim."""
        return torch.as_tensor(t, dtype=F64).unsqueeze(0)

    def _d(self, x):
        return self.V(x).detach()

    # -- elementwise: one rounding (division: two, also as a * (1 / b))
    def add(self, a, b):
        v = self.V(a) + self.V(b)
        return self.out(v, self.u * v.detach().abs(), lambda: self.E(a) + self.E(b))

    def sub(self, a, b):
        v = self.V(a) - self.V(b)
        return self.out(v, self.u * v.detach().abs(), lambda: self.E(a) + self.E(b))

    def mul(self, a, b):
        v = self.V(a) * self.V(b)
        return self.out(v, self.u * v.detach().abs(),
                        lambda: self._d(b).abs() * self.E(a) + self._d(a).abs() * self.E(b))

    def div(self, a, b):
        v = self.V(a) / self.V(b)
        return self.out(v, 2 * self.u * v.detach().abs(),
                        lambda: (self.E(a) + v.detach().abs() * self.E(b)) / self._d(b).abs())

    def const(self, c: float, like):
        """A Python constant as the computation holds it (rounded to fp32)."""
        v = torch.full_like(self._d(like), float(c))
        return self.out(v, self.u * abs(c) * torch.ones_like(v), lambda: 0.0)

    def fn(self, v, x=None, dv=None, floor=0.0):
        """A library function's value v = f(x), f' = dv: FN_ULPS ulps of |v| (+ floor)."""
        return self.out(v, self.fn_rel * (v.detach().abs() + floor),
                        lambda: 0.0 if x is None else dv.detach().abs() * self.E(x))

    def exp(self, x):
        v = torch.exp(self.V(x))
        return self.fn(v, x, v)

    def log(self, x):
        return self.fn(torch.log(self.V(x)), x, 1 / self._d(x), floor=1.0)  # absolute near 1

    def log1p(self, x):
        return self.fn(torch.log1p(self.V(x)), x, 1 / (1 + self._d(x)))

    def sqrt(self, x):
        v = torch.sqrt(self.V(x))  # correctly rounded
        return self.out(v, self.u * v.detach(), lambda: 0.5 * self.E(x) / v.detach())

    def lgamma(self, x):
        return self.fn(torch.lgamma(self.V(x)), x, torch.digamma(self._d(x)), floor=1.0)  # at 1, 2

    def sigmoid(self, x):
        s = torch.sigmoid(self.V(x))
        return self.fn(s, x, s * (1 - s), floor=1.0)

    def erf(self, x):
        d = self._d(x)
        return self.fn(torch.erf(self.V(x)), x, 2 / math.sqrt(math.pi) * torch.exp(-d * d), floor=1.0)

    def softplus(self, x):
        """log1p(exp(x)) (PyTorch; linear above 20, as the model), x + log1p(exp(-x)) (ONNX Runtime):
        the exp's error reaches the result as sigmoid(x) times its relative error."""
        v = F.softplus(self.V(x))
        s = torch.sigmoid(self._d(x))
        return self.out(v, self.fn_rel * (v.detach() + s), lambda: s * self.E(x))

    def silu(self, x):
        """x * sigmoid(x), as the ONNX graphs have it (PyTorch's fused kernel is within it)."""
        return self.mul(x, self.sigmoid(x))

    def gelu(self, x):
        """0.5 x (1 + erf(x / sqrt 2)), the exact GELU (ONNX: Div, Erf, Add, Mul, Mul)."""
        t = self.erf(self.mul(x, self.const(1 / math.sqrt(2), x)))
        return 0.5 * self.mul(x, self.add(t, 1.0))

    def exp_of_product(self, a, b):
        """exp(a * b), the product's rounding times exp (one site, for memory)."""
        p = self.V(a) * self.V(b)
        v = torch.exp(p)
        return self.out(v, v.detach() * (self.fn_rel + self.u * p.detach().abs()),
                        lambda: v.detach() * (self._d(b).abs() * self.E(a) + self._d(a).abs() * self.E(b)))

    # -- reductions over the last dim: gamma_K, any order
    def sum(self, x):
        k = self.V(x).shape[-1]
        v = self.V(x).sum(-1)
        return self.out(v, gamma(max(k - 1, 0), self.u) * self._d(x).abs().sum(-1), lambda: self.E(x).sum(-1))

    def mean(self, x):
        return self.div(self.sum(x), float(self.V(x).shape[-1]))

    def dot(self, a, b):
        """sum(a * b) over the last dim (broadcasting): K products and their sum."""
        k = torch.broadcast_shapes(self.V(a).shape, self.V(b).shape)[-1]
        v = (self.V(a) * self.V(b)).sum(-1)
        return self.out(v, gamma(k, self.u) * (self._d(a).abs() * self._d(b).abs()).sum(-1),
                        lambda: (self.E(a) * self._d(b).abs() + self._d(a).abs() * self.E(b)).sum(-1))

    def linear(self, x, w, b=None, fixed_point=False):
        """x @ w.T + b, the weights exact (fp32, f16 or int8 * 2^k values): K products and the bias.
        `fixed_point`: also as the native backend's int8 matrices (x in 24-bit fixed point, one
        exponent per vector, exact integer sums): 2 u max|x| sum|w_row| more (2^-23 in fp32)."""
        w = torch.as_tensor(w, dtype=F64)
        v = self.V(x) @ w.T
        mag = self._d(x).abs() @ w.abs().T
        if b is not None:
            b = torch.as_tensor(b, dtype=F64)
            v, mag = v + b, mag + b.abs()
        local = gamma(w.shape[1] + (b is not None), self.u) * mag
        if fixed_point:
            local = local + 2 * self.u * self._d(x).abs().amax(-1, keepdim=True) * w.abs().sum(1)
        return self.out(v, local, lambda: self.E(x) @ w.abs().T)

    def matmul(self, a, b):
        v = self.V(a) @ self.V(b)
        return self.out(v, gamma(self.V(a).shape[-1], self.u) * (self._d(a).abs() @ self._d(b).abs()),
                        lambda: self.E(a) @ self._d(b).abs() + self._d(a).abs() @ self.E(b))

    def layer_norm(self, x, w, b, eps: float):
        """(x - m) / sqrt(var + eps) * w + b over the last dim, rounded as any of the usual algorithms
        does: two-pass, Welford, or one-pass E[x^2] - m^2 (ONNX Runtime), whose rounding is the largest:
        the mean within gamma_{n+1} mean|x|, the variance within gamma_{n+3}(mean x^2 + m^2) + 2|m| e_m,
        1/sqrt(var + eps) within 2 + 2 FN_ULPS roundings, then four more (or, as PyTorch's CPU kernel,
        x (r w) + (b - m r w): u (2|x| + 3|m|) |w| r + u |b| more). Carried: the exact Jacobian,
        |J| e <= |w| r (e_i + mean e + |c_i| mean(|c| e) / s)."""
        w, b = torch.as_tensor(w, dtype=F64), torch.as_tensor(b, dtype=F64)
        xv = self.V(x)
        n = xv.shape[-1]
        m = xv.mean(-1, keepdim=True)
        c = xv - m
        s = (c * c).mean(-1, keepdim=True) + eps
        r = s.rsqrt()
        y = c * r * w + b
        xd, m, c, s, r = (t.detach() for t in (xv, m, c, s, r))
        em = gamma(n + 1, self.u) * xd.abs().mean(-1, keepdim=True)
        evar = gamma(n + 3, self.u) * ((xd * xd).mean(-1, keepdim=True) + m * m) + 2 * m.abs() * em
        er = r * (0.5 * evar / s + (2 + 2 * FN_ULPS) * self.u)
        local = (w.abs() * r * em + (w * c).abs() * er + self.u * (3 * (w * c * r).abs() + y.detach().abs())
                 # PyTorch's CPU kernel: x * (r w) + (b - m r w), rounded relative to |x| and |m|
                 + self.u * (w.abs() * r * (2 * xd.abs() + 3 * m.abs()) + b.abs()))

        def carried():
            e = self.E(x)
            return w.abs() * r * (e + e.mean(-1, keepdim=True) + c.abs() * (c.abs() * e).mean(-1, keepdim=True) / s)

        return self.out(y, local, carried)

    def softmax(self, x):
        """exp(x - max) / sum over the last dim: the shift, the exp (and so the sum's terms), the K-term
        sum and the division (or 1 / sum and a product). Carried: s_i (e_i + sum_j s_j e_j)."""
        s = torch.softmax(self.V(x), -1)
        z = (self._d(x) - self._d(x).amax(-1, keepdim=True))
        sd = s.detach()
        term = self.u * z.abs() + self.fn_rel
        rel = term + (sd * term).sum(-1, keepdim=True) + gamma(z.shape[-1], self.u) + 2 * self.u  # 1 / sum, *
        return self.out(s, sd * rel, lambda: sd * (self.E(x) + (sd * self.E(x)).sum(-1, keepdim=True)))

    def scan(self, a, p, q=None, h0=None):
        """All states [B, L, D, N] of h_t = a_t h_{t-1} + x_t, x = p q (or p), a in [0, 1], dim 1 the
        time: the product's rounding and the scan's (u (2 a_s S0_{s-1} + 3 |x_s|), see above) enter
        with x_s."""
        x = self.V(p) * self.V(q) if q is not None else self.V(p)
        ad, xd = self._d(a), x.detach()
        h0v = torch.zeros_like(xd[:, 0]) if h0 is None else self.V(h0)
        with torch.no_grad():
            s0 = _scan_fast(ad, xd.abs(), h0v.abs())
            prev = torch.cat([h0v.abs()[:, None], s0[:, :-1]], 1)
            b = self.u * ((q is not None) * xd.abs() + 2 * ad * prev + 3 * xd.abs())
            b[:, 0] += 3 * self.u * ad[:, 0] * h0v.abs()
        return self.scan_out(a, x, h0v, b, p, q, h0)


class Adjoint(Arith):
    """The float64 computation with a zero eps_j added to every operation's result and its b_j
    recorded; `bound` differentiates. Every value has the batch (independent samples) first."""

    def __init__(self, batch: int, u: float = U32):
        super().__init__(u)
        self.batch = batch
        self.sites: list[tuple[torch.Tensor, torch.Tensor]] = []

    def out(self, v, b, carried):
        v, b = torch.broadcast_tensors(v, torch.as_tensor(b, dtype=F64).detach() + self.tiny)
        assert v.shape[0] == self.batch, v.shape
        eps = torch.zeros_like(v, requires_grad=True)
        self.sites.append((eps, b))
        return v + eps

    def per_sample(self, t):
        """A value shared by all samples (a weight-derived constant): one copy per sample, so that
        each sample's bound counts its error once."""
        t = torch.as_tensor(t, dtype=F64)
        return t.expand(self.batch, *t.shape)

    def scan_out(self, a, x, h0v, b, *_):
        return _Scan.apply(a, self.out(x, b, None), h0v)  # (the tiny floor added in out)

    def bound(self, out: torch.Tensor) -> torch.Tensor:
        """sum_j |d out / d eps_j| b_j for every element of `out` ([batch, ...]): one reverse pass
        per element (the samples summed: they are independent)."""
        B = out.shape[0]
        flat = out.reshape(B, -1)
        eps = [e for e, _ in self.sites]
        total = torch.zeros(B, flat.shape[1], dtype=F64)
        for i in range(flat.shape[1]):
            grads = torch.autograd.grad(flat[:, i].sum(), eps, retain_graph=True, allow_unused=True)
            for (_, b), g in zip(self.sites, grads):
                if g is not None:
                    total[:, i] += (g * b).abs().reshape(B, -1).sum(-1)
        return total.reshape(out.shape)


class Forward(Arith):
    """Values carry their bound: e = |J| e_inputs + b at every operation."""

    forward = True

    def exact(self, x):
        x = torch.as_tensor(x, dtype=F64)
        return Val(x, torch.zeros_like(x))

    def out(self, v, b, carried):
        e = carried() + b + self.tiny
        return Val(v, torch.broadcast_to(torch.as_tensor(e, dtype=F64), v.shape))

    def scan_out(self, a, x, h0v, b, p, q, h0):
        h = _scan_fast(self.V(a), x, h0v)
        prev = torch.cat([h0v[:, None], h[:, :-1]], 1).abs()
        ex = self.E(p) * self._d(q).abs() + self._d(p).abs() * self.E(q) if q is not None else self.E(p)
        e0 = self.E(h0) if h0 is not None else None
        e = _scan_fast(self.V(a), prev * self.E(a) + ex + b + self.tiny, None if isinstance(e0, float) else e0)
        return Val(h, e)

    def bound(self, out: Val) -> torch.Tensor:
        return out.e


class Ref:
    """A float64 reference value and its bound, elementwise."""

    def __init__(self, value, bound):
        self.v, self.e = torch.as_tensor(value).detach(), torch.as_tensor(bound).detach()

    def __getitem__(self, idx):
        return Ref(self.v[idx], self.e[idx])

    @property
    def shape(self):
        return self.v.shape


def reference(r: Arith, out) -> Ref:
    """The value of `out` and its bound, in either arithmetic."""
    return Ref(r.V(out), r.bound(out))


# -- the models in this arithmetic (the formulas of driftless_lab.model; checked against them)

def _params(model):
    return {k: t.detach().double() for k, t in model.state_dict().items()}


def nig_from_raw(r: Arith, raw, scale, offset):
    shape = (-1,) + (1,) * (len(r.V(raw).shape) - 2) + (2,)
    scale, offset = (r.per_sample(t).reshape(shape) for t in (scale, offset))
    gamma_ = r.add(offset, r.mul(scale, raw[..., 0:2]))
    nu = r.softplus(raw[..., 2:4])
    alpha = r.add(r.softplus(raw[..., 4:6]), 1.0)
    beta = r.mul(r.softplus(raw[..., 6:8]), r.mul(scale, scale))
    return cat([gamma_, nu, alpha, beta], -1)


def nig_nll(r: Arith, v, gamma_, nu, alpha, beta):
    """driftless_lab.model.nig.nig_nll, elementwise."""
    omega = 2.0 * r.mul(beta, r.add(nu, 1.0))
    t1 = 0.5 * r.log(r.div(r.const(math.pi, nu), nu))
    t2 = r.mul(alpha, r.log(omega))
    d = r.sub(v, gamma_)
    t3 = r.mul(r.add(alpha, 0.5), r.log(r.add(r.mul(nu, r.mul(d, d)), omega)))
    t4 = r.sub(r.lgamma(alpha), r.lgamma(r.add(alpha, 0.5)))
    return r.add(r.add(r.sub(t1, t2), t3), t4)


def student_t_logpdf(r: Arith, x, df, loc, scale):
    """scipy.stats.t.logpdf as scipy 1.17 computes it: log(poch(df/2, 1/2)) - (log df + log pi) / 2
    - (df + 1) / 2 log1p(z^2 / df) - log(scale), z = (x - loc) / scale, with log(poch(.)) one library
    function (FN_ULPS ulps of max(|value|, 1)); df exact."""
    z = r.div(r.sub(x, loc), scale)
    hdf = 0.5 * r.V(df)
    lp = r.fn(torch.lgamma(hdf + 0.5) - torch.lgamma(hdf), floor=1.0)
    t2 = 0.5 * r.add(r.log(df), r.const(math.log(math.pi), df))
    t3 = r.mul(0.5 * r.add(df, 1.0), r.log1p(r.div(r.mul(z, z), df)))
    return r.sub(r.sub(r.sub(lp, t2), t3), r.log(scale))


def mamba(model, osd, r: Arith, fixed=()):
    """EVC-Mamba on raw osd [B, L, 9] from zero state: (NIG after every step [B, L, 8], the last conv
    state [layers, B, di, k-1], the last ssm state [layers, B, di, N]). One computation bounds window
    mode (the last step) and step mode alike: the same operations, the reductions and the scan in
    other orders, which the local bounds allow. `fixed`: names of the matrices the native backend
    multiplies in fixed point (an int8 bundle's `int8_tensors`), their rounding added."""
    p = _params(model)
    hy = model.hyper
    di, N, K, R = hy["d_inner"], hy["d_state"], hy["d_conv"], hy["dt_rank"]
    x = torch.as_tensor(osd, dtype=F64)
    B, L = x.shape[0], x.shape[1]
    h = r.linear(r.div(r.sub(x, p["norm_mean"]), p["norm_std"]), p["up.weight"], p["up.bias"])
    convs, ssms = [], []
    for k in range(hy["n_layers"]):
        q = f"layers.{k}.mixer."
        xz = r.linear(h, p[q + "in_proj.weight"], fixed_point=q + "in_proj.weight" in fixed)
        xs, z = xz[..., :di], xz[..., di:]
        # the causal depthwise convolution: K taps over time and the bias, any order
        padded = cat([torch.zeros(B, K - 1, di, dtype=F64), xs], 1)
        taps = cat([padded.unfold(1, K, 1), torch.ones(B, L, di, 1, dtype=F64)], -1)
        w = torch.cat([p[q + "conv1d.weight"][:, 0, :], p[q + "conv1d.bias"][:, None]], -1)
        xc = r.silu(r.dot(taps, w))
        dbc = r.linear(xc, p[q + "x_proj.weight"])
        dt, Bm, Cm = dbc[..., :R], dbc[..., R:R + N], dbc[..., R + N:]
        delta = r.softplus(r.linear(dt, p[q + "dt_proj.weight"], p[q + "dt_proj.bias"]))
        A = r.fn(-torch.exp(r.per_sample(p[q + "A_log"])))  # exp in fp32, at run or at export time
        a = r.exp_of_product(delta.unsqueeze(-1), A.unsqueeze(1))
        hs = r.scan(a, r.mul(delta, xc).unsqueeze(-1), Bm.unsqueeze(2))
        y = r.dot(hs, Cm.unsqueeze(2))
        y = r.mul(r.add(y, r.mul(xc, p[q + "D"])), r.silu(z))
        out = r.linear(y, p[q + "out_proj.weight"], fixed_point=q + "out_proj.weight" in fixed)
        h = r.layer_norm(r.add(h, out),
                         p[f"layers.{k}.norm.weight"], p[f"layers.{k}.norm.bias"], 1e-5)
        convs.append(padded[:, L:].transpose(1, 2))
        ssms.append(hs[:, -1])
    nig = nig_from_raw(r, r.linear(h, p["head.weight"], p["head.bias"]), p["out_scale"], p["out_offset"])
    return nig, stack(convs), stack(ssms)


def transformer(model, osd, r: Arith):
    """TransformerVS on raw osd [B, L, 9]: the NIG parameters of the last token [B, 8]."""
    p = _params(model)
    x = torch.as_tensor(osd, dtype=F64)
    B, L = x.shape[0], x.shape[1]
    h = r.linear(r.div(r.sub(x, p["norm_mean"]), p["norm_std"]), p["up.weight"], p["up.bias"])
    h = r.add(h, p["pos"][model.window - L:])
    H = model.layers[0].n_heads
    d = p["up.weight"].shape[0]
    dh = d // H
    for k in range(len(model.layers)):
        q_ = f"layers.{k}."
        qkv = r.linear(h, p[q_ + "qkv.weight"], p[q_ + "qkv.bias"]).reshape(B, L, 3, H, dh)
        q, kk, v = (qkv[:, :, j].transpose(1, 2) for j in range(3))  # [B, H, L, dh]
        s = r.matmul(q, kk.transpose(-1, -2))
        s = r.mul(s, r.const(1.0 / math.sqrt(dh), s))
        o = r.matmul(r.softmax(s), v).transpose(1, 2).reshape(B, L, d)
        h = r.add(h, r.linear(o, p[q_ + "proj.weight"], p[q_ + "proj.bias"]))
        h = r.layer_norm(h, p[q_ + "norm1.weight"], p[q_ + "norm1.bias"], 1e-5)
        f = r.linear(r.gelu(r.linear(h, p[q_ + "ff1.weight"], p[q_ + "ff1.bias"])),
                     p[q_ + "ff2.weight"], p[q_ + "ff2.bias"])
        h = r.layer_norm(r.add(h, f), p[q_ + "norm2.weight"], p[q_ + "norm2.bias"], 1e-5)
    return nig_from_raw(r, r.linear(h[:, -1], p["head.weight"], p["head.bias"]), p["out_scale"], p["out_offset"])


# -- comparing

def _ratio(got, ref: Ref, factor: float):
    got = torch.as_tensor(np.asarray(got, dtype=np.float64))
    assert got.shape == ref.shape, (got.shape, ref.shape)
    dev = (got - ref.v).abs()
    bound = factor * ref.e
    return got, dev, bound, torch.where(dev == 0, torch.zeros_like(dev), dev / bound)


def excess(got, ref: Ref, factor: float = 1.0) -> float:
    """max |got - ref| / bound: at most 1 for an evaluation within the bound."""
    return float(_ratio(got, ref, factor)[3].max())


def assert_within(got, ref: Ref, what: str, factor: float = 1.0) -> float:
    """Asserts |got - ref.v| <= factor * ref.e everywhere; returns max |got - ref| / (factor * bound),
    the fraction of the bound used (printed with `pytest -s`)."""
    got, dev, bound, ratio = _ratio(got, ref, factor)
    i = np.unravel_index(int(ratio.argmax()), tuple(ratio.shape))
    r = float(ratio[i])
    at = tuple(int(j) for j in i)
    print(f"parity: {what}: max |diff| {float(dev.max()):.3g}, bound {float(bound.min()):.3g}.."
          f"{float(bound.max()):.3g}, uses {r:.3g} of it (at {at}: {float(dev[i]):.3g} of {float(bound[i]):.3g})")
    assert r <= 1.0, (f"{what}: |diff| {float(dev[i]):.3g} > bound {float(bound[i]):.3g} at {at} "
                      f"(got {float(got[i])!r}, reference {float(ref.v[i])!r})")
    return r


def assert_outside(got, ref: Ref, what: str, at_least: float, factor: float = 1.0) -> float:
    """Asserts that `got`, a deliberately wrong evaluation, exceeds the bound `at_least` times over."""
    r = excess(got, ref, factor)
    print(f"parity: {what} (a real error): {r:.3g} times the bound")
    assert r >= at_least, f"{what}: only {r:.3g} times the bound, which would not catch it"
    return r


# -- what the tests use

def checkpoints(L: int) -> list[int]:
    """Steps at which the tight bound is computed: 0, 1, 2, 4, 8, ... and the last (window mode)."""
    steps = [0] + [2 ** k for k in range(20) if 2 ** k < L - 1] + [L - 1]
    return sorted(set(t for t in steps if 0 <= t < L))


class MambaBounds:
    """EVC-Mamba on osd [B, L, 9] from zero state: the float64 reference at every step with the Forward
    bound (`nig` [B, L, 8], `conv`, `ssm` the last states), and the Adjoint bound at `steps` (`tight`
    [B, len(steps), 8]; each from the prefix it depends on). Checks on construction that the model in
    float64 is within the float64 bound of this reference. `fixed`: as `mamba` (int8 bundles)."""

    def __init__(self, model, osd, steps=None, fixed=()):
        x = torch.as_tensor(np.asarray(osd), dtype=F64)
        B, L = x.shape[0], x.shape[1]
        nig, conv, ssm = mamba(model, x, Forward(), fixed)
        self.nig, self.conv, self.ssm = reference(Forward(), nig), Ref(conv.v, conv.e), Ref(ssm.v, ssm.e)
        self.steps = checkpoints(L) if steps is None else sorted(set(steps) | {L - 1})  # L - 1: window mode
        tight = []
        for t in self.steps:
            r = Adjoint(B)
            out = mamba(model, x[:, :t + 1], r, fixed)[0][:, t]
            tight.append(r.bound(out))
        self.tight = Ref(self.nig.v[:, self.steps], torch.stack(tight, 1))
        import copy

        m64 = copy.deepcopy(model).double()
        with torch.no_grad():
            seq, (_, ss) = m64.forward_seq(x)
        self.check(seq, "the model in float64 (the bound's formulas are the model's)", factor=2 * U64 / U32)
        assert_within(ss, self.ssm, "the model in float64: ssm state", factor=2 * U64 / U32)

    def check(self, got, what: str, factor: float = 1.0) -> float:
        """Every step of `got` [B, L, 8] within the Forward bound and the checkpoint steps within the
        tight one; returns the fraction of the tight bound used."""
        got = torch.as_tensor(np.asarray(got, dtype=np.float64))
        assert_within(got, self.nig, what + ", every step", factor)
        return assert_within(got[:, self.steps], self.tight, what + f", steps {self.steps[0]}..{self.steps[-1]}",
                             factor)

    def check_window(self, got, what: str) -> float:
        """Window mode [B, 8]: the last step."""
        return assert_within(got, self.tight[:, -1], what)

    def excess(self, got) -> float:
        """How many times over the tight bound `got` [B, L, 8] lies (at the checkpoints)."""
        got = torch.as_tensor(np.asarray(got, dtype=np.float64))
        return excess(got[:, self.steps], self.tight)


class TransformerBounds:
    """TransformerVS on osd [B, L, 9]: the float64 reference of the window output with the Forward and
    the Adjoint bound (`nig`, `tight` [B, 8]), checked against the model in float64."""

    def __init__(self, model, osd):
        x = torch.as_tensor(np.asarray(osd), dtype=F64)
        self.nig = reference(Forward(), transformer(model, x, Forward()))
        r = Adjoint(x.shape[0])
        self.tight = Ref(self.nig.v, r.bound(transformer(model, x, r)))
        import copy

        with torch.no_grad():
            got = copy.deepcopy(model).double()(x)
        self.check(got, "the model in float64 (the bound's formulas are the model's)", factor=2 * U64 / U32)

    def check(self, got, what: str, factor: float = 1.0) -> float:
        """The window output [B, 8] within both bounds; returns the fraction of the tight one used."""
        assert_within(got, self.nig, what + " (forward bound)", factor)
        return assert_within(got, self.tight, what, factor)

    check_window = check

    def excess(self, got) -> float:
        return excess(got, self.tight)
