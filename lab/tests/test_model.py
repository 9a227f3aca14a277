"""EVC-Mamba / Transformer: NIG loss, selective scan, window vs streaming, ONNX export, bundles.

Every comparison of two evaluations of one computation (PyTorch and ONNX Runtime, window and step
mode, this CPU and the one that exported a bundle, fp32 and float64) is against a bound derived from
the arithmetic of that computation (`fp_bounds`), not a fixed tolerance: it holds for any summation
order, kernel and CPU, and `test_parity_bounds_catch_real_errors` shows that it still catches a
dropped term, a wrong sign or a stale state."""

from __future__ import annotations

import argparse
import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy import stats

from driftless_lab.drive import OSD_CHANNELS
from driftless_lab.model import export as ex
from driftless_lab.model.data import drive_arrays, statistics
from driftless_lab.model.mamba import EVCMamba
from driftless_lab.model.nig import evidential_loss, nig_from_raw, nig_nll
from driftless_lab.model.scan import _scan_fast, _scan_plain, scan_sequential, selective_ssm
from driftless_lab.model.train import build_model, set_statistics, train
from driftless_lab.model.transformer import TransformerVS

from driftless_lab.model import fp_bounds as fb

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "data" / "drives"
MODELS = ROOT / "models"

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def fixture_data():
    return [(d.name, *drive_arrays(d)) for d in sorted(FIXTURES.glob("sim-*"))]


@pytest.fixture(scope="module")
def windows(fixture_data):
    """Three raw 250-sample windows from the fixture drives (while driving)."""
    _, osd, _ = fixture_data[0]
    return torch.from_numpy(np.stack([osd[s:s + 250] for s in (1500, 3000, 4500)]))


def _model(cls, fixture_data, seed=0, **kw):
    torch.manual_seed(seed)
    m = cls(**kw)
    set_statistics(m, statistics(fixture_data))
    return m.eval()


def _onnx_outputs(folder: Path, seqs: np.ndarray):
    """ONNX Runtime (one thread) on `folder`'s graphs for seqs [B, L, 9]: the window graph's outputs
    [B, 8] and, where there is a step graph, every step from zero state [B, L, 8] with the states
    after the last step (else None)."""
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    seqs = np.asarray(seqs, np.float32)
    window = ort.InferenceSession(str(folder / "window.onnx"), opts, providers=["CPUExecutionProvider"])
    win = window.run(["nig"], {"osd": seqs})[0]
    if not (folder / "step.onnx").is_file():
        return win, None, None
    step = ort.InferenceSession(str(folder / "step.onnx"), opts, providers=["CPUExecutionProvider"])
    shapes = {i.name: i.shape for i in step.get_inputs()}
    cs, ss = (np.zeros([len(seqs) if isinstance(d, str) else d for d in shapes[n]], np.float32)
              for n in ("conv_state", "ssm_state"))
    outs = []
    for t in range(seqs.shape[1]):
        nig, cs, ss = step.run(None, {"osd": seqs[:, t], "conv_state": cs, "ssm_state": ss})
        outs.append(nig)
    return win, np.stack(outs, axis=1), (cs, ss)


def _bounds(model, x, fixed=()):
    """The float64 reference of `model` on x [B, L, 9] and its fp32 bounds (fp_bounds); `fixed`: an int8
    bundle's fixed-point matrices."""
    if isinstance(model, EVCMamba):
        return fb.MambaBounds(model, x, fixed=fixed)
    return fb.TransformerBounds(model, x)


def _steps(model, x, stale_at=None):
    """PyTorch stepping through x from zero state; `stale_at`: that step gets the state the step before
    it got (its predecessor's update lost), a real error for the bounds to catch."""
    cs, ss = model.zero_state(x.shape[0])
    outs, before = [], None
    with torch.no_grad():
        for t in range(x.shape[1]):
            if t == stale_at:
                cs, ss = before
            before = (cs, ss)
            nig, cs, ss = model.step(x[:, t], cs, ss)
            outs.append(nig)
    return torch.stack(outs, dim=1)


@pytest.fixture(scope="module")
def small_mamba(fixture_data, windows):
    """The d = 32 Mamba of the ONNX test and its bounds on the three windows, with the tight bound
    also right after steps 60, 125 and 200 (for the stale-state errors)."""
    m = _model(EVCMamba, fixture_data, d_model=32, n_layers=2)
    return m, fb.MambaBounds(m, windows, steps=fb.checkpoints(250) + [61, 126, 201])


def test_nig_nll_is_the_student_t():
    rng = np.random.default_rng(1)
    v, g = rng.normal(size=200) * 3, rng.normal(size=200)
    nu, al, be = rng.uniform(0.1, 5, 200), rng.uniform(1.01, 6, 200), rng.uniform(0.05, 4, 200)
    args = [torch.tensor(a, dtype=torch.float64) for a in (v, g, nu, al, be)]
    got = nig_nll(*args).numpy()
    scale = np.sqrt(be * (1 + nu) / (nu * al))
    ref = -stats.t.logpdf(v, df=2 * al, loc=g, scale=scale)
    # both float64 evaluations of one function: the bound of ours plus scipy's (its scale included)
    ours = fb.Adjoint(200, fb.U64)
    e_ours = ours.bound(fb.nig_nll(ours, *args))
    theirs = fb.Adjoint(200, fb.U64)
    v_, g_, nu_, al_, be_ = args
    sc = theirs.sqrt(theirs.div(theirs.mul(be_, theirs.add(nu_, 1.0)), theirs.mul(nu_, al_)))
    e_theirs = theirs.bound(fb.student_t_logpdf(theirs, v_, 2 * al_, g_, sc))
    bound = fb.Ref(torch.from_numpy(ref), e_ours + e_theirs)
    fb.assert_within(got, bound, "NIG NLL against scipy's Student-t")
    # a dropped term (omega = 2 beta, without the 1 + nu) is far outside
    wrong = nig_nll(v_, g_, nu_, al_, be_ / (1 + nu_)).numpy()  # omega = 2 beta
    fb.assert_outside(wrong, bound, "NIG NLL without the (1 + nu) of omega", at_least=1e6)


def test_head_constraints_and_scale():
    r = torch.randn(5, 8) * 4
    scale, off = torch.tensor([8.0, 0.5]), torch.tensor([10.0, 0.1])
    nig = nig_from_raw(r, scale, off)
    assert torch.all(nig[:, 2:4] > 0) and torch.all(nig[:, 4:6] > 1) and torch.all(nig[:, 6:8] > 0)
    # the physical distribution is the normalized one mapped by v = off + scale * v_n
    n = nig_from_raw(r, torch.ones(2), torch.zeros(2))
    v = torch.randn(5, 2)
    nll_phys = nig_nll(off + scale * v, *nig.reshape(5, 4, 2).unbind(1))
    nll_norm = nig_nll(v, *n.reshape(5, 4, 2).unbind(1))
    got = (nll_phys.double() - (nll_norm + torch.log(scale)).double())
    # both sides in fp32 from the same raw outputs: the bound of their difference (exactly 0)
    a = fb.Adjoint(5)
    parts = lambda t: (t[:, 0:2], t[:, 2:4], t[:, 4:6], t[:, 6:8])
    rd, vd = r.double(), v.double()
    lhs = fb.nig_nll(a, a.add(off.double(), a.mul(scale.double(), vd)), *parts(fb.nig_from_raw(a, rd, scale, off)))
    rhs = a.add(fb.nig_nll(a, vd, *parts(fb.nig_from_raw(a, rd, torch.ones(2), torch.zeros(2)))),
                a.log(a.per_sample(scale).expand(5, 2)))
    identity = fb.reference(a, lhs - rhs)
    fb.assert_within(got, identity, "NLL in physical units = normalized + log(scale)")
    fb.assert_outside(got + torch.log(scale).double(), identity, "the identity without log(scale)", at_least=1e3)
    loss, nll, reg = evidential_loss(v, n, 4.0)
    # the same elementwise terms, averaged two ways: only the sums' rounding differs
    gam, nu, al, be = parts(n)
    terms_nll = nig_nll(v, gam, nu, al, be).double().reshape(1, -1)
    terms_reg = ((v - gam).abs() * (2.0 * nu + al)).double().reshape(1, -1)
    b = fb.Adjoint(1)
    two_ways = fb.reference(b, b.mean(b.add(terms_nll, 4.0 * terms_reg))
                            - b.add(b.mean(terms_nll), 4.0 * b.mean(terms_reg)))
    fb.assert_within((loss.double() - (nll + 4.0 * reg).double()).reshape(1), two_ways,
                     "loss = nll + 4 reg")


@pytest.mark.parametrize("L,chunk", [(1, 16), (7, 4), (250, 16), (333, 16), (1000, 8)])
def test_chunked_scan_equals_sequential(L, chunk):
    g = torch.Generator().manual_seed(L)
    a = torch.rand(2, L, 5, 3, generator=g, dtype=torch.float64)
    u = torch.randn(2, L, 5, 3, generator=g, dtype=torch.float64)
    h0 = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    # float64, sequential or chunked: each within the scan's bound of the exact states, so twice that
    fwd = fb.Forward(fb.U64)
    with_h0 = fb.Ref(scan_sequential(a, u, h0), 2 * fwd.scan(a, u, h0=h0).e)
    from_zero = fb.Ref(scan_sequential(a, u), 2 * fwd.scan(a, u).e)
    rev = fb.Ref(scan_sequential(a.flip(1), u.flip(1), h0).flip(1), 2 * fwd.scan(a.flip(1), u.flip(1), h0=h0).e.flip(1))
    fb.assert_within(_scan_plain(a, u, h0, chunk), with_h0, f"plain chunked scan, L {L}")
    fb.assert_within(_scan_fast(a, u, h0, chunk), with_h0, f"fast chunked scan, L {L}")
    fb.assert_within(_scan_fast(a, u, None, chunk), from_zero, f"fast chunked scan from zero, L {L}")
    fb.assert_within(_scan_fast(a, u, h0, chunk, reverse=True), rev, f"reverse chunked scan, L {L}")
    # one input with its sign flipped, or the initial state dropped: far outside
    bad = u.clone()
    bad[:, L // 2] *= -1
    fb.assert_outside(_scan_fast(a, bad, h0, chunk), with_h0, f"one input's sign flipped, L {L}", at_least=1e6)
    fb.assert_outside(_scan_fast(a, u, None, chunk), with_h0, f"h0 dropped, L {L}", at_least=1e6)


def test_fused_ssm_gradient():
    g = torch.Generator().manual_seed(3)
    B, L, D, N = 2, 37, 4, 3
    args = [torch.rand(B, L, D, generator=g, dtype=torch.float64) * 0.5,
            -torch.rand(D, N, generator=g, dtype=torch.float64) * 2,
            torch.randn(B, L, N, generator=g, dtype=torch.float64),
            torch.randn(B, L, N, generator=g, dtype=torch.float64),
            torch.randn(B, L, D, generator=g, dtype=torch.float64)]
    for t in args:
        t.requires_grad_(True)
    h0 = torch.randn(B, D, N, generator=g, dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda *z: selective_ssm(*z, h0, 8)[0], args)
    assert torch.autograd.gradcheck(lambda *z: selective_ssm(*z, None, 8)[0], args)


def test_scan_is_stable_over_a_whole_drive():
    """36000 steps (12 min at 50 Hz) with strong decay and tiny decay: finite, equal to stepping."""
    torch.manual_seed(0)
    L = 36000
    a = torch.cat([torch.full((1, L // 2, 2, 2), 1e-30), torch.full((1, L // 2, 2, 2), 0.999)], dim=1)
    u = torch.randn(1, L, 2, 2)
    h = _scan_fast(a, u, None)
    assert torch.isfinite(h).all()
    # fp32 within the scan's bound (a memory of ~1000 steps: ~2000 roundings deep), the float64
    # stepping within 2^-29 of that
    e = fb.Forward(fb.U32).scan(a.double(), u.double()).e
    stepped = fb.Ref(scan_sequential(a.double(), u.double()), e * (1 + fb.U64 / fb.U32))
    fb.assert_within(h, stepped, "fp32 chunked scan over 36000 steps against float64 stepping")
    # the state lost at one chunk boundary (the second half from zero): far outside
    lost = torch.cat([_scan_fast(a[:, :27000], u[:, :27000], None), _scan_fast(a[:, 27000:], u[:, 27000:], None)], 1)
    fb.assert_outside(lost, stepped, "the state lost at step 27000", at_least=100)


def test_state_dict_names_are_the_bundle_contract():
    m = EVCMamba(d_model=64, n_layers=2)
    sd = {k: tuple(v.shape) for k, v in m.state_dict().items()}
    d, di, N, R, K = 64, 128, 16, 4, 4
    want = {"norm_mean": (9,), "norm_std": (9,), "out_scale": (2,), "out_offset": (2,),
            "up.weight": (d, 9), "up.bias": (d,), "head.weight": (8, d), "head.bias": (8,)}
    for k in range(2):
        p = f"layers.{k}."
        want.update({p + "mixer.in_proj.weight": (2 * di, d), p + "mixer.conv1d.weight": (di, 1, K),
                     p + "mixer.conv1d.bias": (di,), p + "mixer.x_proj.weight": (R + 2 * N, di),
                     p + "mixer.dt_proj.weight": (di, R), p + "mixer.dt_proj.bias": (di,),
                     p + "mixer.A_log": (di, N), p + "mixer.D": (di,), p + "mixer.out_proj.weight": (d, di),
                     p + "norm.weight": (d,), p + "norm.bias": (d,)})
    assert sd == want
    torch.testing.assert_close(m.layers[0].mixer.A_log[3], torch.log(torch.arange(1.0, 17.0)))


def test_streaming_equals_window(fixture_data, windows):
    m = _model(EVCMamba, fixture_data)
    ref = fb.MambaBounds(m, windows)
    with torch.no_grad():
        win = m(windows)
        steps = ex.step_sequence(m, windows)
        seq, _ = m.forward_seq(windows)
    ref.check_window(win, "torch window")
    ref.check(steps, "torch step")
    ref.check(seq, "torch parallel scan")
    # parallel scan over a whole drive in segments with the state carried == one pass
    _, osd, _ = fixture_data[1]
    x = torch.from_numpy(osd[:2000]).unsqueeze(0)
    with torch.no_grad():
        full, st_full = m.forward_seq(x)
        a, st = m.forward_seq(x[:, :777])
        b, st = m.forward_seq(x[:, 777:], st)
        _, stale = m.forward_seq(x[:, :776])
        b_stale, _ = m.forward_seq(x[:, 777:], stale)
        b_lost, _ = m.forward_seq(x[:, 777:])
    drive = fb.MambaBounds(m, x, steps=[777, 778, 1999])
    drive.check(full, "one pass over 2000 samples")
    drive.check(torch.cat([a, b], 1), "777 + 1223 samples, the state carried")
    fb.assert_within(st[1], drive.ssm, "the carried ssm state")
    fb.assert_within(st_full[1], drive.ssm, "the one-pass ssm state")
    fb.assert_within(st[0], drive.conv, "the carried conv state")
    # real errors: the state lost between the segments, or carried one sample stale (the car stands
    # still there, so the stale state is nearly the right one: a narrow margin, at the next step)
    lost, stale = drive.excess(torch.cat([a, b_lost], 1)), drive.excess(torch.cat([a, b_stale], 1))
    print(f"parity: the carried state lost (a real error): {lost:.3g} times the tight bound")
    print(f"parity: the carried state one sample stale, at a standstill (a real error): {stale:.3g} times")
    assert lost > 100 and stale > 2, (lost, stale)


def test_onnx_mamba_matches_torch(small_mamba, windows, tmp_path):
    m, ref = small_mamba
    ex.export_window_onnx(m, tmp_path / "window.onnx")
    ex.export_step_onnx(m, tmp_path / "step.onnx")
    win, steps, (cs, ss) = _onnx_outputs(tmp_path, windows.numpy())
    with torch.no_grad():
        torch_win, torch_steps = m(windows), ex.step_sequence(m, windows)
    ref.check(torch_steps, "torch step")
    ref.check(steps, "onnx step")
    ref.check_window(torch_win, "torch window")
    ref.check_window(win, "onnx window")
    fb.assert_within(ss, ref.ssm, "onnx ssm state after 250 steps")
    fb.assert_within(cs, ref.conv, "onnx conv state after 250 steps")
    import onnx

    for f in ("window.onnx", "step.onnx"):
        ops = {n.op_type for n in onnx.load(str(tmp_path / f)).graph.node}
        assert "Einsum" not in ops and "Loop" not in ops, (f, ops)


def _broken(m, edit):
    m = copy.deepcopy(m)
    with torch.no_grad():
        edit(m)
    return m


REAL_ERRORS = {
    # name: (how the model or the stepping goes wrong, the least excess over the tight bound asserted)
    "D skip dropped": (lambda m: [l.mixer.D.zero_() for l in m.layers], 100),
    "D skip with its sign flipped": (lambda m: [l.mixer.D.neg_() for l in m.layers], 100),
    "one channel's D dropped (layer 1)": (lambda m: m.layers[1].mixer.D[0].zero_(), 10),
    "one conv tap's sign flipped (layer 1, oldest)": (lambda m: m.layers[1].mixer.conv1d.weight[0, 0, 0].neg_(), 10),
    "one conv tap's sign flipped (layer 0, newest)": (lambda m: m.layers[0].mixer.conv1d.weight[0, 0, -1].neg_(), 10),
    "one dt bias's sign flipped (layer 0)": (lambda m: m.layers[0].mixer.dt_proj.bias[0].neg_(), 5),
}


@pytest.mark.parametrize("error", list(REAL_ERRORS) + ["stale state at step 1", "stale state at step 60",
                                                       "stale state at step 125", "stale state at step 200"])
def test_parity_bounds_catch_real_errors(small_mamba, windows, error):
    """The bounds the parity tests use are tight enough to fail on a real error: a dropped term, a wrong
    sign, a stale state (a step given the state its predecessor got), by a wide margin at the
    checkpoints of the tight bound (the stale states: at the next step)."""
    m, ref = small_mamba
    if error in REAL_ERRORS:
        edit, at_least = REAL_ERRORS[error]
        got = _steps(_broken(m, edit), windows)
    else:
        t0 = int(error.rsplit(" ", 1)[1])
        got, at_least = _steps(m, windows, stale_at=t0), 5
    r = ref.excess(got)
    print(f"parity: {error} (a real error): {r:.3g} times the tight bound")
    assert r >= at_least, f"{error}: only {r:.3g} times the bound"


def test_onnx_transformer_matches_torch(fixture_data, windows, tmp_path):
    m = _model(TransformerVS, fixture_data, d_model=32, n_layers=2, n_heads=4, d_ff=64)
    ref = fb.TransformerBounds(m, windows)
    ex.export_window_onnx(m, tmp_path / "window.onnx")
    win, _, _ = _onnx_outputs(tmp_path, windows.numpy())
    with torch.no_grad():
        ref.check(m(windows), "torch transformer window")
    ref.check(win, "onnx transformer window")
    # a real error: one head's attention without its 1/sqrt(d_head) (its query weights scaled)
    broken = _broken(m, lambda t: t.layers[0].qkv.weight[:8].mul_(math.sqrt(8)))
    with torch.no_grad():
        r = ref.excess(broken(windows))
    print(f"parity: one head's attention unscaled (a real error): {r:.3g} times the bound")
    assert r > 10


def test_paper_size_configuration(fixture_data, tmp_path):
    """d = 256, n_k = 4 (the paper's size): plumbing, window vs step, step graph export."""
    m = build_model("evc-mamba", {"d_model": 256, "n_layers": 4, "d_state": 16, "d_conv": 4, "expand": 2})
    set_statistics(m, statistics(fixture_data))
    m.eval()
    assert m.hyper == {"d_model": 256, "n_layers": 4, "d_state": 16, "d_conv": 4, "expand": 2,
                       "d_inner": 512, "dt_rank": 16}
    x = torch.from_numpy(fixture_data[0][1][2000:2040]).unsqueeze(0)
    ref = fb.MambaBounds(m, x)
    with torch.no_grad():
        ref.check(ex.step_sequence(m, x), "torch step, paper size")
        ref.check_window(m(x), "torch window, paper size")
    ex.export_step_onnx(m, tmp_path / "step.onnx")
    import onnxruntime as ort

    s = ort.InferenceSession(str(tmp_path / "step.onnx"), providers=["CPUExecutionProvider"])
    cs, ss = (t.numpy() for t in m.zero_state(1))
    assert cs.shape == (4, 1, 512, 3) and ss.shape == (4, 1, 512, 16)
    nig = s.run(["nig"], {"osd": x[:, 0].numpy(), "conv_state": cs, "ssm_state": ss})[0]
    fb.assert_within(nig, ref.tight[:, 0], "onnx step from zero, paper size")


def test_tiny_training_lowers_the_loss(fixture_data):
    torch.manual_seed(0)
    m = EVCMamba(d_model=16, n_layers=1)
    set_statistics(m, statistics(fixture_data))
    _, osd, tgt = fixture_data[0]
    starts = np.arange(500, 5000, 300)
    x = torch.from_numpy(np.stack([osd[s:s + 120] for s in starts]))
    y = torch.from_numpy(np.stack([tgt[s:s + 120] for s in starts]))[:, 19::20]
    v = (y - m.out_offset) / m.out_scale
    opt = torch.optim.Adam(m.parameters(), lr=3e-3)
    losses = []
    for _ in range(40):
        h, _ = m.hidden(x)
        loss = evidential_loss(v, nig_from_raw(m.raw(h[:, 19::20]), torch.ones(2), torch.zeros(2)), 4.0)[0]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.7 * losses[0], losses


def assert_reproduces_parity(bundle, mj):
    """The bundle's weights (any precision), loaded into PyTorch, reproduce its parity.json: this machine's
    PyTorch and the exporting machine's (the json) both within the fp32 bound of the float64 reference.
    Returns the bounds."""
    m, _ = ex.load_bundle(bundle)
    par = json.loads((bundle / "parity.json").read_text())
    x = torch.tensor(par["inputs"], dtype=torch.float32)
    ref = _bounds(m, x, ex.fixed_point_matrices(mj))
    with torch.no_grad():
        ref.check_window(m(x), f"{bundle.name}: torch window")
    ref.check_window(par["window_nig"], f"{bundle.name}: parity.json window_nig")
    if "step_nig" in par:
        ref.check(par["step_nig"], f"{bundle.name}: parity.json step_nig")
    return ref


def assert_stored_bounds(bundle, mj, ref):
    """parity.json's derived fields (docs/model-bundle.md): their shapes; the stored references equal to
    this machine's (`ref`, within the float64 bound); parity.json's own outputs, this machine's PyTorch
    (fp32) and ONNX Runtime outputs within the stored bounds of the stored references."""
    par = json.loads((bundle / "parity.json").read_text())
    x = torch.tensor(par["inputs"], dtype=torch.float32)
    B, L = x.shape[:2]
    mamba = mj["architecture"] == "evc-mamba"
    stored = lambda v, b: fb.Ref(torch.tensor(v, dtype=torch.float64), torch.tensor(b, dtype=torch.float64))
    win = stored(par["window_ref"], par["window_bound"])
    assert win.shape == (B, 8) and win.e.shape == (B, 8) and torch.all(win.e > 0)
    f64 = 2 * fb.U64 / fb.U32  # two float64 evaluations: twice the float64 bound apart
    fb.assert_within(ref.tight.v[:, -1] if mamba else ref.tight.v, win, f"{bundle.name}: stored window_ref", f64)
    ex.check_parity_bounds(par, bundle.name)
    model, _ = ex.load_bundle(bundle)
    with torch.no_grad():
        fb.assert_within(model(x), win, f"{bundle.name}: torch window, stored bound")
    onnx_win, onnx_steps, states = _onnx_outputs(bundle, x.numpy())
    fb.assert_within(onnx_win, win, f"{bundle.name}: onnx window, stored bound")
    if not mamba:
        assert not any(k in par for k in ("step_ref", "step_bound", "state_ref", "state_bound"))
        return
    hy = mj["hyper"]
    steps = stored(par["step_ref"], par["step_bound"])
    assert steps.shape == (B, L, 8) and steps.e.shape == (B, L, 8) and torch.all(steps.e > 0)
    assert par["step_checkpoints"] == ref.steps and par["step_checkpoints"][-1] == L - 1
    fb.assert_within(ref.nig.v, steps, f"{bundle.name}: stored step_ref", f64)
    assert torch.all(steps.e[:, ref.steps] <= ref.tight.e * (1 + 1e-3)), "step_bound at the checkpoints: the tight one"
    with torch.no_grad():
        fb.assert_within(ex.step_sequence(model, x), steps, f"{bundle.name}: torch step, stored bound")
    fb.assert_within(onnx_steps, steps, f"{bundle.name}: onnx step, stored bound")
    n = {"ssm": hy["d_state"], "conv": hy["d_conv"] - 1}
    for k, got, mine in (("conv", states[0], ref.conv), ("ssm", states[1], ref.ssm)):
        st = stored(par["state_ref"][k], par["state_bound"][k])
        assert st.shape == (B, hy["n_layers"] * hy["d_inner"] * n[k]) == st.e.shape
        # flat per sequence as the step graph's [layers, batch, di, n] with batch 1
        flat = lambda t: torch.as_tensor(np.asarray(t)).double().transpose(0, 1).reshape(B, -1)
        fb.assert_within(flat(mine.v), st, f"{bundle.name}: stored {k} state_ref", f64)
        fb.assert_within(flat(got), st, f"{bundle.name}: onnx {k} state after {L} steps, stored bound")
    # the first sequence alone (batch 1) through the step graph: its states flattened are the stored row
    one = _onnx_outputs(bundle, x[:1].numpy())[2]
    for k, t in zip(("conv", "ssm"), one):
        fb.assert_within(np.asarray(t).reshape(1, -1), stored(par["state_ref"][k][:1], par["state_bound"][k][:1]),
                         f"{bundle.name}: onnx {k} state, batch 1, flattened")


def assert_onnx_matches(bundle, ref, seqs):
    """The bundle's graphs in ONNX Runtime within the bound of the float64 reference."""
    win, steps, _ = _onnx_outputs(bundle, seqs)
    ref.check_window(win, f"{bundle.name}: onnx window")
    if steps is not None:
        ref.check(steps, f"{bundle.name}: onnx step")


def test_train_and_export_end_to_end(tmp_path):
    """The CLI path: train (a few seconds) on the fixture drives, export, read the bundle."""
    data = tmp_path / "data"
    data.mkdir()
    for d in ("sim-s21-000", "sim-s21-001"):
        (data / d).symlink_to(FIXTURES / d)
    (data / "split.json").write_text(json.dumps({"train": ["sim-s21-000"], "validation": ["sim-s21-001"],
                                                  "test": ["sim-s21-001"]}))
    args = argparse.Namespace(
        data=str(data), arch="evc-mamba", out=str(tmp_path / "ck"), d_model=8, layers=1, heads=2, d_ff=None,
        dropout=0.0, minutes=0.05, batch=4, seq_len=300, warmup=50, stride=50, lr=1e-3, lr_warmup=5, clip=1.0,
        lam=4.0, seed=0, threads=1, eval_minutes=1.0, val_every=200, test_every=200, cache=None)
    ck = train(args)
    out = ex.export(ck, tmp_path / "bundle", parity_drives=[FIXTURES / "sim-s21-000", FIXTURES / "sim-s21-001"])
    mj = json.loads((out / "model.json").read_text())
    assert mj["format"] == "driftless-model/1" and mj["architecture"] == "evc-mamba"
    assert set(mj["metrics"]["test"]) >= {"window", "streaming", "calibration"}
    for f in ("weights.safetensors", "window.onnx", "step.onnx", "parity.json", "calibration.png"):
        assert (out / f).is_file(), f
    par = json.loads((out / "parity.json").read_text())
    assert np.array(par["inputs"]).shape == (2, 250, 9) and np.array(par["step_nig"]).shape == (2, 250, 8)
    seqs = np.asarray(par["inputs"], np.float32)
    assert_stored_bounds(out, mj, assert_reproduces_parity(out, mj))

    # f16 matrices: stored as F16, the graphs hold the same values in f32, parity from the rounded model
    from safetensors import safe_open

    out16 = ex.export(ck, tmp_path / "bundle16", weights="f16",
                      parity_drives=[FIXTURES / "sim-s21-000", FIXTURES / "sim-s21-001"])
    mj16 = json.loads((out16 / "model.json").read_text())
    assert mj16["weights"]["matrices"] == "f16" and "layers.0.mixer.in_proj.weight" in mj16["weights"]["f16_tensors"]
    assert mj["weights"] == {"matrices": "f32", "f16_tensors": []}
    with safe_open(str(out16 / "weights.safetensors"), "pt") as f:
        dtypes = {k: f.get_tensor(k).dtype for k in f.keys()}
    assert dtypes["layers.0.mixer.in_proj.weight"] == torch.float16 and dtypes["layers.0.mixer.A_log"] == torch.float32
    assert_onnx_matches(out16, assert_reproduces_parity(out16, mj16), seqs)
    # parity from the rounded model: the bounds are tight enough that the unrounded model's fail
    unrounded = _bounds(ex.load_checkpoint(ck)[0], torch.from_numpy(seqs))
    par16 = json.loads((out16 / "parity.json").read_text())
    r = fb.excess(par16["window_nig"], unrounded.tight[:, -1])
    print(f"parity: f16 parity.json against the unrounded model (a real error): {r:.3g} times the bound")
    assert r > 10, r
    assert (out16 / "weights.safetensors").stat().st_size < (out / "weights.safetensors").stat().st_size

    # int8 in/out projections with power-of-two row scales, the rest f16; the graphs hold q * scale
    out8 = ex.export(ck, tmp_path / "bundle8", weights="int8",
                     parity_drives=[FIXTURES / "sim-s21-000", FIXTURES / "sim-s21-001"])
    mj8 = json.loads((out8 / "model.json").read_text())
    assert mj8["weights"]["int8_tensors"] == ["layers.0.mixer.in_proj.weight", "layers.0.mixer.out_proj.weight"]
    assert "layers.0.mixer.in_proj.weight" not in mj8["weights"]["f16_tensors"]
    with safe_open(str(out8 / "weights.safetensors"), "pt") as f:
        q = f.get_tensor("layers.0.mixer.in_proj.weight")
        scale = f.get_tensor("layers.0.mixer.in_proj.weight_scale")
    assert q.dtype == torch.int8 and int(q.abs().max()) <= 127 and scale.shape == (q.shape[0],)
    mant, _ = torch.frexp(scale)
    assert torch.all(mant == 0.5), "power-of-two scales"
    assert_onnx_matches(out8, assert_reproduces_parity(out8, mj8), seqs)
    # the stored bounds of an int8 bundle include the native fixed-point rounding: wider than fp32's
    ref8 = _bounds(ex.load_bundle(out8)[0], torch.from_numpy(seqs))
    wb8 = np.asarray(json.loads((out8 / "parity.json").read_text())["window_bound"])
    assert np.all(wb8 >= ref8.tight.e[:, -1].numpy()) and np.any(wb8 > 1.01 * ref8.tight.e[:, -1].numpy())
    par8 = json.loads((out8 / "parity.json").read_text())
    r = fb.excess(par8["window_nig"], unrounded.tight[:, -1])
    print(f"parity: int8 parity.json against the unrounded model (a real error): {r:.3g} times the bound")
    assert r > 10, r


def test_a_model_conditioned_on_the_vehicle_reads_derived_channels(tmp_path):
    """train --derived: the channels after the nine OSD ones are the vehicle's geometry formulas,
    in model.json (names, units) and in parity.json's inputs, which the Rust side recomputes."""
    from driftless_lab.drive import read_drive
    from driftless_lab.model.data import DERIVED, derived_channels, drive_arrays

    drv = read_drive(FIXTURES / "sim-s21-000")
    veh, osd = drv.meta["vehicle"], drv.tables["osd"][:, 1:]
    x, _ = drive_arrays(FIXTURES / "sim-s21-000", tuple(DERIVED))
    assert x.shape == (len(osd), 12)
    lr = veh["wheelbase_m"] - veh["cog_to_front_axle_m"]
    np.testing.assert_array_equal(x[:, 9], (np.tan(osd[:, 1] / veh["steering_ratio"]) / veh["wheelbase_m"]).astype(np.float32))
    np.testing.assert_array_equal(x[:, 10], ((osd[:, 8] - osd[:, 7]) / veh["track_rear_m"]).astype(np.float32))
    np.testing.assert_array_equal(x[:, 11], (osd[:, 2] * lr).astype(np.float32))
    with pytest.raises(ValueError, match="warp"):
        derived_channels(osd, veh, ["warp"])

    data = tmp_path / "data"
    data.mkdir()
    for d in ("sim-s21-000", "sim-s21-001"):
        (data / d).symlink_to(FIXTURES / d)
    (data / "split.json").write_text(json.dumps({"train": ["sim-s21-000"], "validation": ["sim-s21-001"],
                                                  "test": ["sim-s21-001"]}))
    args = argparse.Namespace(
        data=str(data), arch="evc-mamba", out=str(tmp_path / "ck"), d_model=8, layers=1, heads=2, d_ff=None,
        dropout=0.0, minutes=0.03, batch=4, seq_len=300, warmup=50, stride=50, lr=1e-3, lr_warmup=5, clip=1.0,
        lam=4.0, seed=0, threads=1, eval_minutes=1.0, val_every=200, test_every=200, cache=None,
        derived=["kinematic_vy", "wheel_yaw_rate"])
    ck = train(args)
    out = ex.export(ck, tmp_path / "bundle", parity_drives=[FIXTURES / "sim-s21-000", FIXTURES / "sim-s21-001"])
    mj = json.loads((out / "model.json").read_text())
    assert mj["inputs"]["channels"][9:] == ["kinematic_vy", "wheel_yaw_rate"]
    assert mj["inputs"]["units"][9:] == ["m/s", "rad/s"] and len(mj["inputs"]["mean"]) == 11
    par = json.loads((out / "parity.json").read_text())
    inp = np.asarray(par["inputs"], np.float32)
    assert inp.shape == (2, 250, 11)
    # the derived columns of each parity row are its drive's formulas of its own OSD columns
    for k, d in enumerate(("sim-s21-000", "sim-s21-001")):
        v = read_drive(FIXTURES / d).meta["vehicle"]
        lr = v["wheelbase_m"] - v["cog_to_front_axle_m"]
        np.testing.assert_allclose(inp[k, :, 9], inp[k, :, 2] * lr, rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(inp[k, :, 10], (inp[k, :, 8] - inp[k, :, 7]) / v["track_rear_m"],
                                   rtol=1e-5, atol=1e-6)
    assert_onnx_matches(out, assert_reproduces_parity(out, mj), inp)


BUNDLES = ["evc-mamba", "transformer"]


@pytest.mark.parametrize("name", BUNDLES)
def test_shipped_bundle(name):
    b = MODELS / name
    mj = json.loads((b / "model.json").read_text())
    assert mj["format"] == "driftless-model/1"
    assert mj["inputs"]["channels"] == OSD_CHANNELS == [
        "speedometer", "steering_wheel_angle", "yaw_rate", "lateral_acceleration", "brake_pressure",
        "wheel_speed_fl", "wheel_speed_fr", "wheel_speed_rl", "wheel_speed_rr"]
    assert len(mj["inputs"]["mean"]) == len(mj["inputs"]["std"]) == len(mj["inputs"]["units"]) == 9
    assert mj["output"]["order"] == ["gamma_x", "gamma_y", "nu_x", "nu_y", "alpha_x", "alpha_y", "beta_x", "beta_y"]
    assert mj["output"]["frame"] == "horizontal" and mj["output"]["target"] == ["vx_h", "vy_h"]
    assert mj["window"] == 250 and mj["sample_rate_hz"] == 50
    files = ["model.json", "weights.safetensors", "window.onnx", "parity.json", "calibration.png"]
    if mj["architecture"] == "evc-mamba":
        files.append("step.onnx")
    total = 0
    for f in files:
        assert (b / f).is_file(), f
        total += (b / f).stat().st_size
    assert total < 2 * 1024 * 1024
    # the weights reproduce the parity numbers (written by PyTorch on another CPU), and the stored
    # references and bounds are this machine's; PyTorch and ONNX Runtime within them
    assert_stored_bounds(b, mj, assert_reproduces_parity(b, mj))
    assert math.isfinite(mj["metrics"]["test"]["window"]["vx"]["mae"])


def test_ort_dynamic_int8_of_the_shipped_step_graph():
    from driftless_lab.model.ort_int8 import compare

    r = compare(ROOT / "models" / "evc-mamba", reps=1)
    assert r["steps"] == 250
    assert "MatMulInteger" in r["int8_ops"] and "DynamicQuantizeLinear" in r["int8_ops"]
    # activations quantized per call: close to the f32 graph, not equal
    assert 0 < r["max_abs_nig_change"] < 0.5
    assert r["f32_step_us"] > 0 and r["int8_step_us"] > 0
