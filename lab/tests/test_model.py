"""EVC-Mamba / Transformer: NIG loss, selective scan, window vs streaming, ONNX export, bundles."""

from __future__ import annotations

import argparse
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


def test_nig_nll_is_the_student_t():
    rng = np.random.default_rng(1)
    v, g = rng.normal(size=200) * 3, rng.normal(size=200)
    nu, al, be = rng.uniform(0.1, 5, 200), rng.uniform(1.01, 6, 200), rng.uniform(0.05, 4, 200)
    got = nig_nll(*(torch.tensor(a, dtype=torch.float64) for a in (v, g, nu, al, be))).numpy()
    ref = -stats.t.logpdf(v, df=2 * al, loc=g, scale=np.sqrt(be * (1 + nu) / (nu * al)))
    np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10)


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
    torch.testing.assert_close(nll_phys, nll_norm + torch.log(scale), rtol=1e-5, atol=1e-5)
    loss, nll, reg = evidential_loss(v, n, 4.0)
    torch.testing.assert_close(loss, nll + 4.0 * reg)


@pytest.mark.parametrize("L,chunk", [(1, 16), (7, 4), (250, 16), (333, 16), (1000, 8)])
def test_chunked_scan_equals_sequential(L, chunk):
    g = torch.Generator().manual_seed(L)
    a = torch.rand(2, L, 5, 3, generator=g, dtype=torch.float64)
    u = torch.randn(2, L, 5, 3, generator=g, dtype=torch.float64)
    h0 = torch.randn(2, 5, 3, generator=g, dtype=torch.float64)
    ref = scan_sequential(a, u, h0)
    torch.testing.assert_close(_scan_plain(a, u, h0, chunk), ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(_scan_fast(a, u, h0, chunk), ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(_scan_fast(a, u, None, chunk), scan_sequential(a, u), rtol=1e-12, atol=1e-12)
    rev = scan_sequential(a.flip(1), u.flip(1), h0).flip(1)
    torch.testing.assert_close(_scan_fast(a, u, h0, chunk, reverse=True), rev, rtol=1e-12, atol=1e-12)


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
    torch.testing.assert_close(h, scan_sequential(a.double(), u.double()).float(), rtol=1e-4, atol=1e-4)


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
    with torch.no_grad():
        win = m(windows)
        steps = ex.step_sequence(m, windows)
        seq, _ = m.forward_seq(windows)
    torch.testing.assert_close(steps[:, -1], win, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(seq, steps, rtol=1e-5, atol=1e-5)
    # parallel scan over a whole drive in segments with the state carried == one pass
    _, osd, _ = fixture_data[1]
    x = torch.from_numpy(osd[:2000]).unsqueeze(0)
    with torch.no_grad():
        full, st_full = m.forward_seq(x)
        a, st = m.forward_seq(x[:, :777])
        b, st = m.forward_seq(x[:, 777:], st)
    torch.testing.assert_close(torch.cat([a, b], 1), full, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(st[1], st_full[1], rtol=1e-5, atol=1e-5)


def test_onnx_mamba_matches_torch(fixture_data, windows, tmp_path):
    m = _model(EVCMamba, fixture_data, d_model=32, n_layers=2)
    ex.export_window_onnx(m, tmp_path / "window.onnx")
    ex.export_step_onnx(m, tmp_path / "step.onnx")
    check = ex.check_onnx(m, tmp_path, windows.numpy())
    for k, v in check.items():
        assert v["max_abs"] < 1e-5 or v["max_rel"] < 1e-5, (k, v)
    import onnx

    for f in ("window.onnx", "step.onnx"):
        ops = {n.op_type for n in onnx.load(str(tmp_path / f)).graph.node}
        assert "Einsum" not in ops and "Loop" not in ops, (f, ops)


def test_onnx_transformer_matches_torch(fixture_data, windows, tmp_path):
    m = _model(TransformerVS, fixture_data, d_model=32, n_layers=2, n_heads=4, d_ff=64)
    ex.export_window_onnx(m, tmp_path / "window.onnx")
    check = ex.check_onnx(m, tmp_path, windows.numpy())
    assert check["window_onnx_vs_torch"]["max_abs"] < 1e-5, check


def test_paper_size_configuration(fixture_data, tmp_path):
    """d = 256, n_k = 4 (the paper's size): plumbing, window vs step, step graph export."""
    m = build_model("evc-mamba", {"d_model": 256, "n_layers": 4, "d_state": 16, "d_conv": 4, "expand": 2})
    set_statistics(m, statistics(fixture_data))
    m.eval()
    assert m.hyper == {"d_model": 256, "n_layers": 4, "d_state": 16, "d_conv": 4, "expand": 2,
                       "d_inner": 512, "dt_rank": 16}
    x = torch.from_numpy(fixture_data[0][1][2000:2040]).unsqueeze(0)
    with torch.no_grad():
        torch.testing.assert_close(ex.step_sequence(m, x)[:, -1], m(x), rtol=1e-5, atol=1e-5)
    ex.export_step_onnx(m, tmp_path / "step.onnx")
    import onnxruntime as ort

    s = ort.InferenceSession(str(tmp_path / "step.onnx"), providers=["CPUExecutionProvider"])
    cs, ss = (t.numpy() for t in m.zero_state(1))
    assert cs.shape == (4, 1, 512, 3) and ss.shape == (4, 1, 512, 16)
    nig = s.run(["nig"], {"osd": x[:, 0].numpy(), "conv_state": cs, "ssm_state": ss})[0]
    with torch.no_grad():
        ref = m.step(x[:, 0], *m.zero_state(1))[0].numpy()
    np.testing.assert_allclose(nig, ref, rtol=1e-5, atol=1e-5)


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


def assert_reproduces_parity(bundle, mj, tol):
    """The bundle's weights (any precision), loaded into PyTorch, give its parity.json window outputs."""
    m = build_model(mj["architecture"], mj["hyper"])
    m.load_state_dict(ex.read_weights(bundle / "weights.safetensors"))
    m.eval()
    par = json.loads((bundle / "parity.json").read_text())
    with torch.no_grad():
        got = m(torch.tensor(par["inputs"], dtype=torch.float32)).numpy()
    np.testing.assert_allclose(got, np.array(par["window_nig"]), rtol=tol, atol=tol)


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
    assert all(v["max_abs"] < 1e-4 for v in mj16["onnx"]["check"].values()), mj16["onnx"]["check"]
    assert_reproduces_parity(out16, mj16, 1e-6)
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
    assert all(v["max_abs"] < 1e-4 for v in mj8["onnx"]["check"].values()), mj8["onnx"]["check"]
    assert_reproduces_parity(out8, mj8, 1e-6)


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
    # the weights reproduce the parity numbers
    assert_reproduces_parity(b, mj, 1e-5)
    assert math.isfinite(mj["metrics"]["test"]["window"]["vx"]["mae"])


def test_ort_dynamic_int8_of_the_shipped_step_graph():
    from driftless_lab.model.ort_int8 import compare

    r = compare(ROOT / "models" / "evc-mamba", reps=1)
    assert r["steps"] == 250
    assert "MatMulInteger" in r["int8_ops"] and "DynamicQuantizeLinear" in r["int8_ops"]
    # activations quantized per call: close to the f32 graph, not equal
    assert 0 < r["max_abs_nig_change"] < 0.5
    assert r["f32_step_us"] > 0 and r["int8_step_us"] > 0
