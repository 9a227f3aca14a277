"""`python -m driftless_lab COMMAND ...`: the lab's command line."""

from __future__ import annotations

import argparse
import json
import sys


def _simulate(args) -> int:
    from .sim.simulate import simulate_dataset

    summary = simulate_dataset(
        args.out, hours=args.hours, seed=args.seed, drive_minutes=args.drive_minutes, imu_grade=args.imu,
        jobs=args.jobs, progress=not args.quiet, n_drives=args.drives, fleet=args.fleet,
    )
    print(json.dumps(summary, indent=2))
    return 0


def _realism(args) -> int:
    from .sim.realism import realism_report

    report = realism_report(args.data, split=args.split, progress=not args.quiet)
    print(json.dumps(report, indent=2))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=2)
    return 0


def _validate(args) -> int:
    from .drive import DriveError, read_drive

    bad = 0
    for d in args.drives:
        try:
            drv = read_drive(d)
            print(f"{d}: ok ({', '.join(f'{k} {v.shape[0]} rows' for k, v in drv.tables.items())})")
        except DriveError as e:
            print(f"{d}: {e}", file=sys.stderr)
            bad += 1
    return 1 if bad else 0


def _train(args) -> int:
    from .model.train import train

    train(args)
    return 0


def _finetune(args) -> int:
    from .model.finetune import finetune

    finetune(args)
    return 0


def _export(args) -> int:
    from .model.export import export

    export(args.checkpoint, args.out, name=args.name, which=args.which, parity_drives=args.parity_drives,
           weights=args.weights)
    return 0


def _parity(args) -> int:
    from .model.export import update_parity

    for b in args.bundles:
        print(json.dumps(update_parity(b)))
    return 0


def _ort_int8(args) -> int:
    from .model.ort_int8 import compare

    print(json.dumps(compare(args.bundle, reps=args.reps, keep=args.keep), indent=2))
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m driftless_lab", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("simulate", help="simulate a data set of drives (driftless-drive/1) with a fixed split")
    s.add_argument("--out", required=True, help="output folder (one sub-folder per drive, split.json)")
    s.add_argument("--hours", type=float, default=5.0, help="at least this many hours of driving (default 5)")
    s.add_argument("--seed", type=int, default=1, help="data-set seed; the same seed gives the same bytes")
    s.add_argument("--drive-minutes", type=float, default=12.0,
                   help="planned length of one drive (default 12: room for a 10-min GNSS outage after the "
                        "standstill and GNSS convergence)")
    s.add_argument("--drives", type=int, default=None,
                   help="number of drives (default: from --hours, at least 20, a multiple of 10)")
    s.add_argument("--fleet", type=int, default=None, metavar="N",
                   help="N vehicles (at least 6): the package's three passenger cars and randomized variants, "
                        "each with its own mounts, IMU grade and onboard profile; split.json gains test_unseen "
                        "(a whole make and a variant of each other); --imu is then each vehicle's")
    s.add_argument("--imu", choices=["navigation", "mems", "consumer", "matched"], default="navigation",
                   help="IMU preset (matched: only the ES-EKF's own error model, with white GNSS noise, "
                        "for consistency tests)")
    s.add_argument("--jobs", type=int, default=None, help="worker processes (default: up to 2)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(fn=_simulate)

    r = sub.add_parser("realism", help="the wheel-speed baseline's velocity error and pure-IMU drift on a data set")
    r.add_argument("--data", required=True, help="data set folder (with split.json)")
    r.add_argument("--split", default="test", help="which split (default test)")
    r.add_argument("--json", help="also write the report here")
    r.add_argument("--quiet", action="store_true")
    r.set_defaults(fn=_realism)

    v = sub.add_parser("validate", help="read drives strictly; exit 1 if any is invalid")
    v.add_argument("drives", nargs="+")
    v.set_defaults(fn=_validate)

    t = sub.add_parser("train", help="train EVC-Mamba or the Transformer baseline (CPU) into a checkpoint folder")
    t.add_argument("--data", required=True, help="data set folder (with split.json)")
    t.add_argument("--arch", choices=["evc-mamba", "transformer"], default="evc-mamba")
    t.add_argument("--out", required=True, help="checkpoint folder")
    t.add_argument("--d-model", type=int, default=64)
    t.add_argument("--layers", type=int, default=2, help="n_k blocks (Mamba) or encoder layers")
    t.add_argument("--heads", type=int, default=4, help="transformer: attention heads")
    t.add_argument("--d-ff", type=int, default=None, help="transformer: feed-forward width (default 2*d)")
    t.add_argument("--dropout", type=float, default=0.0, help="transformer: dropout")
    t.add_argument("--minutes", type=float, default=40.0, help="wall-time budget of the optimization")
    t.add_argument("--batch", type=int, default=32)
    t.add_argument("--seq-len", type=int, default=400, help="Mamba: training sequence length (from zero state)")
    t.add_argument("--warmup", type=int, default=50, help="Mamba: first supervised step (1-based)")
    t.add_argument("--stride", type=int, default=25, help="Mamba: supervise every stride-th step after warm-up")
    t.add_argument("--lr", type=float, default=1e-3)
    t.add_argument("--lr-warmup", type=int, default=50, help="linear lr warm-up steps")
    t.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip")
    t.add_argument("--lam", type=float, default=4.0, help="evidential regularizer weight lambda")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--threads", type=int, default=1, help="torch threads (1 leaves a core free)")
    t.add_argument("--eval-minutes", type=float, default=4.0, help="validation every so many minutes")
    t.add_argument("--val-every", type=int, default=50, help="validation windows end every N-th sample")
    t.add_argument("--test-every", type=int, default=20, help="test windows end every N-th sample")
    t.add_argument("--cache", default="data/train/cache", help="npz cache of the drives' arrays")
    t.add_argument("--derived", default=None, type=lambda s: [c for c in s.split(",") if c],
                   help="channels derived from the OSD and drive.json's vehicle geometry, after the nine OSD "
                        "channels (a model conditioned on the vehicle): steer_curvature, wheel_yaw_rate, "
                        "kinematic_vy")
    t.set_defaults(fn=_train)

    f = sub.add_parser("finetune", help="adapt a bundle to a vehicle from its own GNSS-good drives, self-supervised "
                                         "(targets: the GNSS-aided filter's smoothed velocity, no truth)")
    f.add_argument("--bundle", required=True, help="the bundle to start from, e.g. models/evc-mamba")
    f.add_argument("--drives", required=True, help="folder of the vehicle's drive folders (or one drive folder)")
    f.add_argument("--out", required=True, help="the new bundle's folder")
    f.add_argument("--name", default=None, help="bundle name (default: the folder name)")
    f.add_argument("--minutes", type=float, default=5.0, help="wall-time budget of the optimization (default 5)")
    f.add_argument("--lr", type=float, default=2e-4, help="peak learning rate (cosine to 0)")
    f.add_argument("--batch", type=int, default=16)
    f.add_argument("--seq-len", type=int, default=400, help="Mamba: training sequence length (from zero state)")
    f.add_argument("--warmup", type=int, default=50, help="Mamba: first supervised step (1-based)")
    f.add_argument("--stride", type=int, default=25, help="Mamba: supervise every stride-th step after warm-up")
    f.add_argument("--lam", type=float, default=4.0, help="evidential regularizer weight lambda")
    f.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip")
    f.add_argument("--max-sigma", type=float, default=0.05,
                   help="supervise only where the smoothed velocity's sigma is at most this (m/s; default 0.05)")
    f.add_argument("--validation-fraction", type=float, default=0.2,
                   help="the last part of every drive held out for the checkpoint choice (default 0.2)")
    f.add_argument("--eval-minutes", type=float, default=1.0, help="held-out evaluation every so many minutes")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--threads", type=int, default=1, help="torch threads")
    f.add_argument("--driftless", default=None,
                   help="the driftless binary (default: $DRIFTLESS, target/release, target/debug, PATH)")
    f.add_argument("--cache", default=None, help="folder for the smoothed targets (default: OUT.smoothed)")
    f.set_defaults(fn=_finetune)

    e = sub.add_parser("export", help="write a model bundle (model.json, weights, ONNX, parity, calibration plot)")
    e.add_argument("checkpoint", help="checkpoint folder written by train")
    e.add_argument("--out", required=True, help="bundle folder, e.g. models/evc-mamba")
    e.add_argument("--name", default=None, help="bundle name (default: the folder name)")
    e.add_argument("--which", default="best", choices=["best", "last"], help="which checkpoint")
    e.add_argument("--weights", default="f32", choices=["f32", "f16", "int8"],
                   help="matrices' storage: f16 rounds every projection to f16, int8 quantizes the Mamba blocks' "
                        "in/out projections per row (the rest f16); the ONNX graphs get the same values in f32; "
                        "a half or a quarter of the bytes a native streaming step reads")
    e.add_argument("--parity-drives", nargs="+", default=["tests/data/drives/sim-s21-000",
                                                           "tests/data/drives/sim-s21-001"],
                   help="drives whose OSD give the two parity sequences")
    e.set_defaults(fn=_export)

    q = sub.add_parser("parity", help="recompute the derived fields of bundles' parity.json (float64 reference, "
                                      "fp32 bounds), keeping inputs, window_nig, step_nig; fails if those lie outside")
    q.add_argument("bundles", nargs="+", help="bundle folders")
    q.set_defaults(fn=_parity)

    o = sub.add_parser("ort-int8", help="ONNX Runtime's dynamic int8 of a bundle's step.onnx, timed against the f32 "
                                         "graph in one process (the comparison for an int8 bundle)")
    o.add_argument("bundle", help="bundle folder (a Mamba bundle with step.onnx and parity.json)")
    o.add_argument("--reps", type=int, default=5, help="timed passes over the parity sequence per graph")
    o.add_argument("--keep", default=None, help="also write the int8 graph here")
    o.set_defaults(fn=_ort_int8)

    args = p.parse_args(argv)
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
