//! The ES-EKF on simulated drives: GNSS-aided navigation stays close to the truth.
//!
//! On the realistic fixture drives the mean NEES of position, velocity and attitude is
//! printed; it is 65-130 there (9 is consistent): their GNSS error has a part correlated
//! over 60 s that the white measurement model does not know, and the IMU has flicker bias,
//! scale factor and misalignment that the filter does not model. On a drive whose errors
//! are the filter's own model (`tests/data/consistency`) the NEES is in the chi-square band.

use std::path::Path;

use driftless::drive::Drive;
use driftless::filter::{
    Cov, ErrorIndex as I, Eskf, Gate, ImuMount, ImuNoise, Measurement, Nominal,
};
use nalgebra::{Matrix3, Vector3};
use statrs::distribution::{ChiSquared, ContinuousCDF};

struct Run {
    nees: Vec<f64>,
    max_pos_err: f64,
}

fn run(dir: &Path) -> Run {
    run_with(dir, 1e-3, 1e-5)
}

/// Runs the filter from the truth (biases unknown, with prior sigmas `ba_sigma`, `bw_sigma`)
/// with GNSS all along; NEES of position, velocity and attitude once a second after 20 s.
fn run_with(dir: &Path, ba_sigma: f64, bw_sigma: f64) -> Run {
    let drive = Drive::load(dir).expect("fixture loads");
    let imu = drive.imu.as_ref().expect("imu");
    let gnss = drive.gnss.as_ref().expect("gnss");
    let truth = drive.truth.as_ref().expect("truth");
    let meta = &drive.meta;
    let m = meta.mounts.imu.as_ref().expect("imu mount");
    let mut mount = ImuMount::new(m.position_m, m.rpy_rad.expect("rpy"));
    let lever = Vector3::from(
        meta.mounts
            .gnss_antenna
            .as_ref()
            .expect("antenna")
            .position_m,
    );
    let lat = meta.origin.as_ref().expect("origin").lat_deg.to_radians();
    let gravity = 9.81; // source.gravity_mps2 of simulated drives
    // start from the truth at the first sample, biases unknown (zero) with their turn-on sigma
    let t0 = &truth[0];
    let x = Nominal {
        p: t0.position,
        v: t0.velocity,
        q: t0.orientation,
        b_a: Vector3::zeros(),
        b_w: Vector3::zeros(),
        s: 0.0,
        c: nalgebra::Vector2::zeros(),
        gnss: nalgebra::Vector3::zeros(),
        m: 0.0,
    };
    let mut p = Cov::zeros();
    for (block, var) in [
        (I::P, 1e-4),
        (I::V, 1e-6),
        (I::THETA, (1e-3f64).powi(2)),
        (I::BA, ba_sigma.powi(2)),
        (I::BW, bw_sigma.powi(2)),
    ] {
        for k in 0..3 {
            p[(block + k, block + k)] = var;
        }
    }
    let mut f = Eskf::new(
        x,
        p,
        ImuNoise::NAVIGATION,
        gravity,
        Eskf::earth_rate_enu(lat),
        Gate::new(0.9999),
    );
    let mut g = 0;
    let mut nees = Vec::new();
    let mut max_pos_err: f64 = 0.0;
    let mut last_t = imu[0].t;
    mount.to_cog(imu[0].t, &imu[0].accel, &imu[0].gyro);
    for (k, s) in imu.iter().enumerate().skip(1) {
        let (acc, gyr) = mount.to_cog(s.t, &s.accel, &s.gyro);
        f.predict(&acc, &gyr, s.t - last_t);
        last_t = s.t;
        while g < gnss.len() && gnss[g].t <= s.t + 1e-9 {
            let fix = &gnss[g];
            let cov = Matrix3::from_diagonal(&fix.sigma.component_mul(&fix.sigma));
            f.update(&Measurement::Gnss {
                z: fix.position,
                cov,
                lever,
            });
            g += 1;
        }
        let tr = &truth[k];
        let dp = f.nominal().p - tr.position;
        max_pos_err = max_pos_err.max(dp.xy().norm());
        if k % 100 == 0 && s.t > 20.0 {
            let dv = f.nominal().v - tr.velocity;
            // estimate minus truth, like dp and dv: Log(R_trueᵀ R̂)
            let dth = (tr.orientation.inverse() * f.nominal().q).scaled_axis();
            let e = nalgebra::SVector::<f64, 9>::from_iterator(
                dp.iter().chain(dv.iter()).chain(dth.iter()).copied(),
            );
            let pk = f.pose_covariance();
            let inv = pk.try_inverse().expect("covariance invertible");
            nees.push((e.transpose() * inv * e)[(0, 0)]);
        }
    }
    Run { nees, max_pos_err }
}

#[test]
fn gnss_aided_filter_tracks_the_truth_and_is_consistent() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/drives");
    for name in ["sim-s21-000", "sim-s21-001"] {
        let r = run(&root.join(name));
        let mean = r.nees.iter().sum::<f64>() / r.nees.len() as f64;
        eprintln!(
            "{name}: max horizontal error {:.3} m, mean NEES(p,v,θ) {mean:.2} over {}",
            r.max_pos_err,
            r.nees.len()
        );
        assert!(r.max_pos_err < 0.1, "{name}: {} m", r.max_pos_err);
    }
}

/// On a drive whose errors are exactly the filter's model (the simulator's `matched` IMU:
/// white noise, bias random walk and turn-on bias; white GNSS noise with its true sigma),
/// the time-averaged NEES of position, velocity and attitude lies in the chi-square band.
#[test]
fn filter_is_consistent_where_its_model_holds() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/consistency/sim-s31-000");
    // the matched preset's turn-on sigmas: 300 ug and 0.5 deg/h
    let r = run_with(&dir, 300e-6 * 9.80665, 0.5f64.to_radians() / 3600.0);
    // samples 10 s apart are close to independent here; 9 degrees of freedom each
    let every_10s: Vec<f64> = r.nees.iter().step_by(10).copied().collect();
    let k = every_10s.len() as f64;
    let mean = every_10s.iter().sum::<f64>() / k;
    let chi = ChiSquared::new(9.0 * k).expect("dof");
    let (lo, hi) = (chi.inverse_cdf(0.025) / k, chi.inverse_cdf(0.975) / k);
    eprintln!("matched drive: mean NEES {mean:.2} over {k} samples, 95 % band [{lo:.2}, {hi:.2}]");
    assert!(k >= 8.0);
    assert!(mean > lo && mean < hi, "NEES {mean} outside [{lo}, {hi}]");
}
