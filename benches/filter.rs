//! One IMU prediction and one velocity update of the ES-EKF, side by side with the
//! `eskf` crate's prediction on the same inputs (ours: f64, 22 states, Earth rate and
//! Coriolis, with and without the actual covariance beside the design's; eskf 0.2: f32,
//! 18 states, no Earth terms).

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use driftless::filter::{Cov, Eskf, Gate, ImuNoise, Measurement, Nominal, ReceiverError};
use nalgebra::{Matrix2, UnitQuaternion, Vector2, Vector3};

const ACCEL: [f64; 3] = [0.8, -1.2, 9.9];
const GYRO: [f64; 3] = [0.01, -0.02, 0.3];
const DT: f64 = 0.01;

fn ours() -> Eskf {
    let x = Nominal {
        p: Vector3::new(10.0, 5.0, 0.5),
        v: Vector3::new(12.0, 3.0, 0.0),
        q: UnitQuaternion::from_euler_angles(0.01, -0.02, 0.7),
        b_a: Vector3::zeros(),
        b_w: Vector3::zeros(),
        s: 0.0,
        c: Vector2::zeros(),
        gnss: Vector3::zeros(),
        m: 0.0,
    };
    Eskf::new(
        x,
        Cov::identity() * 1e-4,
        ImuNoise::NAVIGATION,
        9.81,
        Eskf::earth_rate_enu(48.8f64.to_radians()),
        Gate::new(0.999),
    )
}

fn bench(c: &mut Criterion) {
    let mut g = c.benchmark_group("filter");
    let accel = Vector3::from(ACCEL);
    let gyro = Vector3::from(GYRO);
    let mut f = ours();
    g.bench_function("driftless predict (f64, 22 states)", |b| {
        b.iter(|| f.predict(black_box(&accel), black_box(&gyro), black_box(DT)))
    });
    // a session with error models keeps the actual covariance too: two propagations
    let mut both = ours();
    both.set_receiver_error(ReceiverError {
        tau: 50.0,
        var: Vector3::repeat(6e-5),
    });
    g.bench_function("driftless predict, design and actual covariance", |b| {
        b.iter(|| both.predict(black_box(&accel), black_box(&gyro), black_box(DT)))
    });
    let mut other = eskf::Builder::new()
        .acceleration_variance(0.01)
        .rotation_variance(0.001)
        .acceleration_bias(1e-4)
        .rotation_bias(1e-6)
        .initial_covariance(1e-4)
        .build();
    let a32 = nalgebra025::Vector3::new(ACCEL[0] as f32, ACCEL[1] as f32, ACCEL[2] as f32);
    let w32 = nalgebra025::Vector3::new(GYRO[0] as f32, GYRO[1] as f32, GYRO[2] as f32);
    let dt = Duration::from_secs_f64(DT);
    g.bench_function("eskf 0.2 predict (f32, 18 states)", |b| {
        b.iter(|| other.predict(black_box(a32), black_box(w32), black_box(dt)))
    });
    let f0 = ours();
    let m = Measurement::HorizontalVelocity {
        z: Vector2::new(12.3, 0.05),
        cov: Matrix2::identity() * 1e-2,
        vz_var: 2.5e-3,
    };
    g.bench_function("driftless velocity update (3 rows)", |b| {
        b.iter_batched_ref(
            || f0.clone(),
            |f| f.update(black_box(&m)),
            criterion::BatchSize::SmallInput,
        )
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
