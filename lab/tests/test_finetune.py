"""Fine-tuning on a customer's drives: targets from the GNSS-aided smoother with no truth in the
drive, a held-out choice that keeps the bundle when training does not help, and a normal bundle out."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from driftless_lab.model import export as ex
from driftless_lab.model import finetune as ft
from driftless_lab.model.data import drive_arrays

ROOT = Path(__file__).resolve().parents[2]
FIXTURES = ROOT / "tests" / "data" / "drives"


def _binary():
    try:
        return ft.find_binary()
    except FileNotFoundError:
        pytest.skip("no driftless binary built (cargo build)")


def _customer_copy(src: Path, dst: Path) -> Path:
    """The drive as a customer's car records it: no truth, no simulator files."""
    shutil.copytree(src, dst)
    (dst / "truth.csv").unlink()
    shutil.rmtree(dst / "sim", ignore_errors=True)
    meta = json.loads((dst / "drive.json").read_text())
    meta["rates_hz"].pop("truth", None)
    meta.get("units", {}).pop("truth.csv", None)
    (dst / "drive.json").write_text(json.dumps(meta, indent=2))
    return dst


def test_targets_come_from_the_smoother_without_truth_and_track_it(tmp_path):
    binary = _binary()
    drive = _customer_copy(FIXTURES / "sim-s21-000", tmp_path / "car" / "sim-s21-000")
    osd, tgt = ft.drive_targets(drive, binary, tmp_path / "cache", max_sigma=0.05)
    osd_truth, truth = drive_arrays(FIXTURES / "sim-s21-000")
    assert np.array_equal(osd, osd_truth)
    mask = tgt[:, 2] > 0.5
    # supervised from the filter's start (after the standstill's GNSS convergence) to the end
    assert 0.5 < mask.mean() < 1.0
    assert not mask[0]
    err = tgt[mask, :2] - truth[mask]
    rmse = np.sqrt((err ** 2).mean(0))
    print(f"smoothed targets against the truth: RMSE vx {rmse[0]:.4f}, vy {rmse[1]:.4f} m/s "
          f"over {mask.sum()} samples")
    # far below a learned source's error (~0.1 m/s): a target, not noise
    assert np.all(rmse < 0.01), rmse
    # a sigma limit below anything the smoother reaches supervises nothing
    _, none = ft.drive_targets(drive, binary, tmp_path / "cache", max_sigma=1e-9)
    assert none[:, 2].sum() == 0


def test_masked_loss_ignores_unsupervised_elements():
    torch.manual_seed(0)
    v = torch.randn(3, 5, 2)
    raw = torch.randn(3, 5, 8)
    from driftless_lab.model.nig import evidential_loss, nig_from_raw

    nig = nig_from_raw(raw, torch.ones(2), torch.zeros(2))
    mask = torch.zeros(3, 5)
    mask[1, 2:4] = 1.0
    got, n = ft.masked_loss(v, nig, mask, 4.0)
    want, _, _ = evidential_loss(v[1, 2:4], nig[1, 2:4], 4.0)
    assert int(n) == 4 and torch.allclose(got, want)
    # garbage where nothing is supervised changes nothing
    v2 = v.clone()
    v2[0] = 1e6
    assert torch.allclose(ft.masked_loss(v2, nig, mask, 4.0)[0], got)


def test_finetune_writes_a_bundle_that_starts_from_and_keeps_the_base(tmp_path):
    binary = _binary()
    base = tmp_path / "base"
    shutil.copytree(ROOT / "models" / "evc-mamba", base)
    cars = tmp_path / "car"
    for d in ("sim-s21-000", "sim-s21-001"):
        _customer_copy(FIXTURES / d, cars / d)
    out = tmp_path / "out" / "evc-mamba"
    args = argparse.Namespace(
        bundle=str(base), drives=str(cars), out=str(out), name=None, minutes=0.05, lr=2e-4, batch=2,
        seq_len=300, warmup=50, stride=50, lam=4.0, clip=1.0, max_sigma=0.05, validation_fraction=0.3,
        eval_minutes=1.0, seed=0, threads=1, driftless=binary, cache=str(tmp_path / "cache"))
    ft.finetune(args)
    mj = json.loads((out / "model.json").read_text())
    base_mj = json.loads((base / "model.json").read_text())
    assert mj["format"] == "driftless-model/1" and mj["architecture"] == "evc-mamba"
    for f in ("weights.safetensors", "window.onnx", "step.onnx", "parity.json"):
        assert (out / f).is_file(), f
    info = mj["training"]["finetune"]
    assert info["from_name"] == base_mj["name"] and info["drives"][0]["drive"] == "sim-s21-000"
    assert "no truth" in info["target"]
    # normalization and error model are the base's (no truth to identify them on)
    assert mj["inputs"]["mean"] == base_mj["inputs"]["mean"]
    assert mj["output"]["scale"] == base_mj["output"]["scale"]
    assert mj["error_model"]["vx"] == base_mj["error_model"]["vx"]
    assert mj["error_model"]["inherited_from"] == base_mj["name"]
    # the evaluations start with the base bundle, and the kept one has the lowest held-out loss
    evals = info["evaluations"]
    assert evals[0]["step"] == 0
    best = min(evals, key=lambda e: e["held_out_loss"])
    assert info["best_step"] == best["step"]
    model, _ = ex.load_bundle(out)
    base_model, _ = ex.load_bundle(base)
    same = all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), base_model.state_dict().values()))
    assert same == (info["best_step"] == 0)
