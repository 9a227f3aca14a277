//! Reproducible random numbers for the unit tests: the same draws on every machine, no
//! dependency.

/// Uniform draws in (0, 1) from a 64-bit LCG seeded with `seed`.
pub(crate) fn uniform(seed: u64) -> impl FnMut() -> f64 {
    let mut state = seed;
    move || {
        state = state
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        ((state >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
}

/// Standard normal draws (Box-Muller on [`uniform`]).
pub(crate) fn normal(seed: u64) -> impl FnMut() -> f64 {
    let mut u = uniform(seed);
    move || {
        let (a, b) = (u(), u());
        (-2.0 * a.ln()).sqrt() * (std::f64::consts::TAU * b).cos()
    }
}
