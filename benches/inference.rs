//! Learned-sensor inference, side by side in one run (issue 4's speed table): per bundle,
//! the native streaming step (1 session, and 32 sessions batched: time per batch, so
//! divide by 32 for a sample), ONNX Runtime's `step.onnx` per sample, `window.onnx` per
//! window, and the native window, plus the per-session state in bytes.
//!
//! Bundles: `DRIFTLESS_BENCH_BUNDLES` (comma-separated folders), by default
//! `models/evc-mamba`, `data/models/evc-mamba-paper-i8`, `data/models/evc-mamba-paper`
//! (f16) and `data/models/evc-mamba-paper-f32` (the paper's size, d = 256, n_k = 4; too
//! large to commit: `lab/README.md` has the commands that make them; missing ones are
//! skipped).

use std::hint::black_box;
use std::path::{Path, PathBuf};

use criterion::{Criterion, Throughput, criterion_group, criterion_main};

use driftless::velocity::learned::{Bundle, Mamba, OnnxRuntime, OnnxStep, OnnxWindow};

fn bundles() -> Vec<PathBuf> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    std::env::var("DRIFTLESS_BENCH_BUNDLES")
        .unwrap_or_else(|_| {
            "models/evc-mamba,data/models/evc-mamba-paper-i8,data/models/evc-mamba-paper,\
             data/models/evc-mamba-paper-f32"
                .into()
        })
        .split(',')
        .map(|p| root.join(p))
        .collect()
}

/// 250 raw input rows: the bundle's parity sequence.
fn rows(dir: &Path) -> Vec<Vec<f32>> {
    let text = std::fs::read_to_string(dir.join("parity.json")).expect("parity.json");
    let v: serde_json::Value = serde_json::from_str(&text).expect("parity.json");
    v["inputs"][0]
        .as_array()
        .expect("inputs")
        .iter()
        .map(|r| {
            r.as_array()
                .expect("row")
                .iter()
                .map(|x| x.as_f64().expect("number") as f32)
                .collect()
        })
        .collect()
}

fn bench(c: &mut Criterion) {
    let rt = OnnxRuntime::get(None).expect("ONNX Runtime (scripts/fetch-onnxruntime)");
    for dir in bundles() {
        if !dir.join("model.json").is_file() {
            eprintln!("skipping {}: no bundle", dir.display());
            continue;
        }
        let bundle = Bundle::load(&dir).expect("bundle");
        let mamba = Mamba::from_bundle(&bundle).expect("a Mamba bundle");
        let rows = rows(&dir);
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        let h = &bundle.meta.hyper;
        let name = format!(
            "inference/{} (d={}, n_k={})",
            dir.file_name()
                .map_or("bundle".into(), |f| f.to_string_lossy()),
            h.d_model,
            h.n_layers
        );
        eprintln!(
            "{name}: per-session state {} bytes, weight matrices {} bytes",
            mamba.state().bytes(),
            mamba.matrix_bytes()
        );
        let mut g = c.benchmark_group(name);
        g.bench_function("native step, 1 session", |b| {
            let mut state = mamba.state();
            let mut i = 0;
            b.iter(|| {
                i = (i + 1) % rows.len();
                black_box(mamba.step(&mut state, &rows[i]))
            })
        });
        g.throughput(Throughput::Elements(32));
        g.bench_function("native step, 32 sessions batched", |b| {
            let mut states: Vec<_> = (0..32).map(|_| mamba.state()).collect();
            let batch: Vec<f32> = (0..32)
                .flat_map(|v| rows[(7 * v) % rows.len()].iter().copied())
                .collect();
            b.iter(|| {
                let mut refs: Vec<&mut _> = states.iter_mut().collect();
                black_box(mamba.step_batch(&mut refs, &batch))
            })
        });
        g.throughput(Throughput::Elements(1));
        let mut step = OnnxStep::new(&bundle, rt).expect("step.onnx");
        g.bench_function("onnx step.onnx, 1 session", |b| {
            let mut state = step.state();
            let mut i = 0;
            b.iter(|| {
                i = (i + 1) % rows.len();
                black_box(step.step(&mut state, &rows[i]).expect("step"))
            })
        });
        let mut window = OnnxWindow::new(&bundle, rt).expect("window.onnx");
        g.bench_function("onnx window.onnx, 1 window", |b| {
            b.iter(|| black_box(window.run(&flat).expect("window")))
        });
        g.bench_function("native window, 1 window", |b| {
            b.iter(|| black_box(mamba.window(&flat)))
        });
        g.finish();
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
