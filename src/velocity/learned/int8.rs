//! Exact integer products for int8 weight matrices.
//!
//! An input vector is put into 24-bit fixed point with one exponent (a sign and 23
//! bits: the largest element keeps 23 of an f32's 24 significant bits), and its dot
//! products with the int8 rows are then taken in integers, which is exact: no rounding
//! until the one conversion of each row's sum to f32. So every CPU and every code path
//! (VNNI, AVX2, portable; one row or a batch) gives the same bits, and the int8 weights
//! are read as they are stored, 32 to a register, with no widening to f32 on the way.
//!
//! The error against the f32 product of the same weights comes from rounding each input
//! to a multiple of `2^-23` times the largest input: at most `2^-23 max|x| sum|w|`. That
//! is the size of an f32 product's rounding when the inputs are of one magnitude, as
//! the Mamba blocks' normalized and gated activations are (parity with PyTorch holds
//! within 1e-4); for inputs of a wide dynamic range the small ones lose their bits.

/// Columns an int8 row may have: with at most `255 * 128` per product, a row's sum over
/// one byte plane (and so every 32-bit lane of it) stays below `2^31`.
pub const MAX_COLS: usize = 65_536;

/// `2^23`: the offset that makes the fixed-point inputs unsigned (24 bits).
const OFFSET: i64 = 1 << 23;

/// An input vector in fixed point: `x[j] ~ (u[j] - 2^23) * 2^-shift`, with the 24-bit
/// `u[j]` split into three byte planes (low, middle, high) for `u8 x i8` products.
#[derive(Debug, Clone, Default)]
pub struct Fixed {
    /// `[3, n]`: the low, middle and high bytes of every `u[j]`.
    planes: Vec<u8>,
    shift: i32,
    /// Whether every input was finite (otherwise the caller takes the f32 path, which
    /// propagates the NaN or infinity as an f32 product would).
    finite: bool,
}

impl Fixed {
    /// `x` in fixed point: the largest `|x[j]|` is `[2^22, 2^23)` units of `2^-shift`.
    pub fn new(x: &[f32]) -> Fixed {
        let mut fixed = Fixed::default();
        fixed.set(x);
        fixed
    }

    /// Reuses this vector's storage for `x`.
    pub fn set(&mut self, x: &[f32]) {
        let n = x.len();
        self.planes.resize(3 * n, 0);
        // the largest magnitude by its bits (ordered as the values; NaN and infinity above)
        let max_bits = x.iter().fold(0u32, |m, v| m.max(v.to_bits() & 0x7fff_ffff));
        self.finite = max_bits < f32::INFINITY.to_bits();
        if !self.finite {
            return;
        }
        let max = f32::from_bits(max_bits);
        // the exponent of `max` (f64 holds f32 subnormals as normal numbers)
        let exponent = ((f64::from(max).to_bits() >> 52) & 0x7ff) as i32 - 1023;
        self.shift = if max == 0.0 { 0 } else { 22 - exponent };
        let (lo, rest) = self.planes.split_at_mut(n);
        let (mid, hi) = rest.split_at_mut(n);
        let unit = 2f64.powi(self.shift);
        #[cfg(target_arch = "x86_64")]
        if simd::kind() != simd::Kind::None {
            // SAFETY: the CPU has AVX2
            return unsafe { simd::fill_avx2(x, unit, [lo, mid, hi]) };
        }
        fill(x, unit, [lo, mid, hi]);
    }

    /// Whether the integer path applies (all inputs finite).
    pub fn is_finite(&self) -> bool {
        self.finite
    }

    fn planes(&self) -> [&[u8]; 3] {
        let n = self.planes.len() / 3;
        [
            &self.planes[..n],
            &self.planes[n..2 * n],
            &self.planes[2 * n..],
        ]
    }
}

/// The byte planes of `x * unit` (a power of two that puts `x` below `2^23`).
#[inline(always)]
fn fill(x: &[f32], unit: f64, [lo, mid, hi]: [&mut [u8]; 3]) {
    // adding 1.5 * 2^52 rounds to an integer (ties to even) in the low mantissa bits
    const ROUND: f64 = 6_755_399_441_055_744.0;
    for (j, v) in x.iter().enumerate() {
        // exact: a power-of-two scaling to below 2^23 in magnitude, then one rounding
        let t = f64::from(*v) * unit + ROUND;
        // only `+-(2^23 - 1/2)` round to `+-2^23`: they are taken to `+-(2^23 - 1)`
        let k = (t.to_bits() as u32 as i32).clamp(1 - OFFSET as i32, OFFSET as i32 - 1);
        let u = (k + OFFSET as i32) as u32;
        lo[j] = u as u8;
        mid[j] = (u >> 8) as u8;
        hi[j] = (u >> 16) as u8;
    }
}

/// `out[r] = scale[r] * (q[r] . x)` for int8 rows `q` (`out.len()` of them, each as long
/// as `x`), with `row_sums[r] = sum(q[r])`: exact integer sums, then one rounding per row
/// where the scale is a power of two (as bundles have it; two roundings otherwise).
pub fn matvec(q: &[i8], row_sums: &[i32], scale: &[f32], x: &Fixed, out: &mut [f32]) {
    let n = x.planes.len() / 3;
    let rows = out.len();
    debug_assert!(row_sums.len() == rows && scale.len() == rows && q.len() >= rows * n);
    let mut sums = vec![[0i32; 3]; rows];
    sums_dispatch(&q[..rows * n], x.planes(), &mut sums);
    // 2^-shift, a normal f64 for any f32 input
    let unit = f64::from_bits(((1023 - x.shift) as u64) << 52);
    for (((o, s), rs), sc) in out.iter_mut().zip(&sums).zip(row_sums).zip(scale) {
        // integers below 2^53 in magnitude at every step: exact in f64, in any order
        let total = f64::from(s[0]) + f64::from(s[1]) * 256.0 + f64::from(s[2]) * 65_536.0
            - f64::from(*rs) * OFFSET as f64;
        *o = (total * unit * f64::from(*sc)) as f32;
    }
}

/// The per-plane integer sums `[q[r] . lo, q[r] . mid, q[r] . hi]` of every row, on the
/// fastest path this CPU has; every path gives the same (exact) sums.
fn sums_dispatch(q: &[i8], planes: [&[u8]; 3], sums: &mut [[i32; 3]]) {
    // the kernels read every plane as far as the first: the lengths must agree
    let n = planes[0].len();
    assert!(
        planes.iter().all(|p| p.len() == n),
        "byte planes of unequal length"
    );
    #[cfg(target_arch = "x86_64")]
    match simd::kind() {
        // SAFETY: each arm runs only where the CPU has its features
        simd::Kind::AvxVnni => return unsafe { simd::sums_avxvnni(q, planes, sums) },
        simd::Kind::Avx512Vnni => return unsafe { simd::sums_avx512vnni(q, planes, sums) },
        simd::Kind::Avx2 => return unsafe { simd::sums_avx2(q, planes, sums) },
        simd::Kind::None => {}
    }
    portable_sums(q, planes, sums);
}

/// The sums in plain integer arithmetic (which the compiler vectorizes).
#[inline(always)]
fn portable_sums(q: &[i8], planes: [&[u8]; 3], sums: &mut [[i32; 3]]) {
    let n = planes[0].len();
    for (row, s) in q.chunks_exact(n.max(1)).zip(sums.iter_mut()) {
        *s = tail_sums(row, planes, 0);
    }
}

/// `[q . lo, q . mid, q . hi]` over columns `from..` of one row.
#[inline(always)]
fn tail_sums(row: &[i8], planes: [&[u8]; 3], from: usize) -> [i32; 3] {
    let mut s = [0i32; 3];
    for (l, plane) in planes.iter().enumerate() {
        s[l] = row[from..]
            .iter()
            .zip(&plane[from..])
            .map(|(w, u)| i32::from(*w) * i32::from(*u))
            .sum();
    }
    s
}

#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;
    use std::sync::OnceLock;

    /// The integer dot-product instructions this CPU has.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub enum Kind {
        /// `vpdpbusd` on 256-bit registers, VEX-encoded (Alder Lake, Sapphire Rapids, Zen 5).
        AvxVnni,
        /// The same instruction, EVEX-encoded (Ice Lake and Zen 4 servers).
        Avx512Vnni,
        /// No VNNI: the portable sums compiled for AVX2.
        Avx2,
        None,
    }

    pub fn kind() -> Kind {
        static KIND: OnceLock<Kind> = OnceLock::new();
        *KIND.get_or_init(|| {
            // every feature each entry point enables (a VM may mask them one by one)
            let avx2 = is_x86_feature_detected!("avx2");
            if avx2 && is_x86_feature_detected!("avxvnni") {
                Kind::AvxVnni
            } else if avx2
                && is_x86_feature_detected!("avx512f")
                && is_x86_feature_detected!("avx512vl")
                && is_x86_feature_detected!("avx512vnni")
            {
                Kind::Avx512Vnni
            } else if avx2 {
                Kind::Avx2
            } else {
                Kind::None
            }
        })
    }

    /// `acc + sum of four adjacent u8 x i8 products` per 32-bit lane.
    trait Dpbusd {
        /// # Safety
        /// The CPU must have the instruction.
        unsafe fn dp(acc: __m256i, u: __m256i, w: __m256i) -> __m256i;
    }

    struct Vex;
    impl Dpbusd for Vex {
        #[inline(always)]
        unsafe fn dp(acc: __m256i, u: __m256i, w: __m256i) -> __m256i {
            // SAFETY: the caller's guarantee (AVX-VNNI)
            unsafe { _mm256_dpbusd_avx_epi32(acc, u, w) }
        }
    }

    struct Evex;
    impl Dpbusd for Evex {
        #[inline(always)]
        unsafe fn dp(acc: __m256i, u: __m256i, w: __m256i) -> __m256i {
            // SAFETY: the caller's guarantee (AVX512-VNNI and VL)
            unsafe { _mm256_dpbusd_epi32(acc, u, w) }
        }
    }

    /// The lane sums of eight vectors as the eight lanes of one (wrapping, here exact):
    /// `hadd` of pairs twice, then the halves exchanged and added.
    #[inline(always)]
    unsafe fn sum8(v: &[__m256i]) -> [i32; 8] {
        // SAFETY (all below): the caller's guarantee (AVX2)
        let (t01, t23) = unsafe { (_mm256_hadd_epi32(v[0], v[1]), _mm256_hadd_epi32(v[2], v[3])) };
        let (t45, t67) = unsafe { (_mm256_hadd_epi32(v[4], v[5]), _mm256_hadd_epi32(v[6], v[7])) };
        let (u0, u1) = unsafe { (_mm256_hadd_epi32(t01, t23), _mm256_hadd_epi32(t45, t67)) };
        let (lo, hi) = unsafe {
            (
                _mm256_permute2x128_si256::<0x20>(u0, u1),
                _mm256_permute2x128_si256::<0x31>(u0, u1),
            )
        };
        let mut out = [0i32; 8];
        // SAFETY: `out` has room for eight lanes
        unsafe { _mm256_storeu_si256(out.as_mut_ptr().cast(), _mm256_add_epi32(lo, hi)) };
        out
    }

    /// Four rows at a time, so that each load of the three input planes serves four rows
    /// (12 accumulators, 3 plane registers and the weights: 16 registers), then the rest
    /// one at a time.
    ///
    /// # Safety
    /// The CPU must have AVX2 and `D`'s instruction.
    #[inline(always)]
    unsafe fn sums<D: Dpbusd>(q: &[i8], planes: [&[u8]; 3], sums: &mut [[i32; 3]]) {
        let n = planes[0].len();
        let rows = sums.len().min(q.len() / n.max(1));
        let mut o = 0;
        while o + 4 <= rows {
            // SAFETY: the caller's guarantee; rows o..o + 4 exist
            unsafe { block::<D, 4>(q, planes, o, &mut sums[o..o + 4]) };
            o += 4;
        }
        while o < rows {
            // SAFETY: as above, row o exists
            unsafe { block::<D, 1>(q, planes, o, &mut sums[o..o + 1]) };
            o += 1;
        }
    }

    /// Rows `o..o + R` of `q` (columns as long as the planes) into `out` (`R` long).
    ///
    /// # Safety
    /// The CPU must have AVX2 and `D`'s instruction, and the rows must exist.
    #[inline(always)]
    unsafe fn block<D: Dpbusd, const R: usize>(
        q: &[i8],
        planes: [&[u8]; 3],
        o: usize,
        out: &mut [[i32; 3]],
    ) {
        let n = planes[0].len();
        let full = n / 32 * 32;
        let row: [&[i8]; R] = std::array::from_fn(|k| &q[(o + k) * n..(o + k + 1) * n]);
        // SAFETY: AVX
        let mut acc = [[unsafe { _mm256_setzero_si256() }; 3]; R];
        let mut i = 0;
        while i < full {
            // SAFETY: i + 32 <= full <= n, the length of every plane and row
            unsafe {
                let u = [
                    _mm256_loadu_si256(planes[0].as_ptr().add(i).cast()),
                    _mm256_loadu_si256(planes[1].as_ptr().add(i).cast()),
                    _mm256_loadu_si256(planes[2].as_ptr().add(i).cast()),
                ];
                for k in 0..R {
                    let w = _mm256_loadu_si256(row[k].as_ptr().add(i).cast());
                    for l in 0..3 {
                        acc[k][l] = D::dp(acc[k][l], u[l], w);
                    }
                }
            }
            i += 32;
        }
        // the 3R accumulators' lane sums, eight at a time (zeros after the last)
        // SAFETY: AVX
        let mut flat = [unsafe { _mm256_setzero_si256() }; 16];
        for k in 0..R {
            flat[3 * k..3 * k + 3].copy_from_slice(&acc[k]);
        }
        let mut lanes = [0i32; 16];
        // SAFETY: the caller's guarantee (AVX2)
        lanes[..8].copy_from_slice(&unsafe { sum8(&flat[..8]) });
        if 3 * R > 8 {
            // SAFETY: as above
            lanes[8..].copy_from_slice(&unsafe { sum8(&flat[8..]) });
        }
        for k in 0..R {
            let t = super::tail_sums(row[k], planes, full);
            out[k] = std::array::from_fn(|l| lanes[3 * k + l].wrapping_add(t[l]));
        }
    }

    /// # Safety
    /// The CPU must have AVX2 and AVX-VNNI.
    #[target_feature(enable = "avx2,avxvnni")]
    pub unsafe fn sums_avxvnni(q: &[i8], planes: [&[u8]; 3], out: &mut [[i32; 3]]) {
        // SAFETY: this function's features
        unsafe { sums::<Vex>(q, planes, out) }
    }

    /// # Safety
    /// The CPU must have AVX2, AVX512-VNNI and AVX512-VL.
    #[target_feature(enable = "avx2,avx512f,avx512vl,avx512vnni")]
    pub unsafe fn sums_avx512vnni(q: &[i8], planes: [&[u8]; 3], out: &mut [[i32; 3]]) {
        // SAFETY: this function's features
        unsafe { sums::<Evex>(q, planes, out) }
    }

    /// [`super::fill`] for AVX2 (exact operations: the same bytes).
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn fill_avx2(x: &[f32], unit: f64, planes: [&mut [u8]; 3]) {
        super::fill(x, unit, planes)
    }

    /// # Safety
    /// The CPU must have AVX2.
    #[target_feature(enable = "avx2")]
    pub unsafe fn sums_avx2(q: &[i8], planes: [&[u8]; 3], out: &mut [[i32; 3]]) {
        super::portable_sums(q, planes, out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `scale * (q . x)` in exact rationals (f64 suffices: 8-bit times 24-bit terms).
    fn exact(q: &[i8], scale: f32, x: &[f64]) -> f64 {
        q.iter().zip(x).map(|(w, v)| f64::from(*w) * v).sum::<f64>() * f64::from(scale)
    }

    fn rows(rows: usize, cols: usize) -> (Vec<i8>, Vec<i32>, Vec<f32>) {
        let q: Vec<i8> = (0..rows * cols)
            .map(|i| ((i * 37 % 256) as i32 - 128) as i8)
            .collect();
        let sums = q
            .chunks_exact(cols)
            .map(|r| r.iter().map(|v| i32::from(*v)).sum())
            .collect();
        let scale = (0..rows).map(|r| 2f32.powi(-(r as i32) - 3)).collect();
        (q, sums, scale)
    }

    #[test]
    fn fixed_point_keeps_24_bits_of_the_largest_input() {
        let x = [3.0f32, -0.75, 1e-9, 0.0, -2.999_999_8];
        let f = Fixed::new(&x);
        assert_eq!(f.shift, 22 - 1, "3 is in [2, 4)");
        let [lo, mid, hi] = f.planes();
        let back: Vec<f64> = (0..x.len())
            .map(|j| {
                let u = i64::from(lo[j]) | (i64::from(mid[j]) << 8) | (i64::from(hi[j]) << 16);
                (u - OFFSET) as f64 * 2f64.powi(-f.shift)
            })
            .collect();
        for (b, v) in back.iter().zip(x) {
            assert!(
                (b - f64::from(v)).abs() <= 0.5 * 2f64.powi(-f.shift),
                "{b} vs {v}"
            );
        }
        assert_eq!(back[0], 3.0);
        assert_eq!(
            back[4], -3.0,
            "23 significant bits at the top, rounded to even"
        );
        assert_eq!(back[2], 0.0, "far below the largest input's 23 bits");
        // the largest value below a power of two would round to 2^23: it stays inside
        let top = Fixed::new(&[f32::from_bits(0x407f_ffff), -f32::from_bits(0x407f_ffff)]);
        assert_eq!(
            top.planes(),
            [&[0xff, 0x01][..], &[0xff, 0x00][..], &[0xff, 0x00][..]]
        );
        assert!(Fixed::new(&[0.0; 4]).is_finite());
        assert!(!Fixed::new(&[1.0, f32::NAN]).is_finite());
        assert!(!Fixed::new(&[f32::INFINITY]).is_finite());
    }

    #[test]
    fn products_are_the_exact_sums_of_the_fixed_point_inputs_rounded_once() {
        // 7 rows (a block of four, then three) of 77 columns (two blocks of 32 and a tail)
        let (r, c) = (7, 77);
        let (q, sums, scale) = rows(r, c);
        let x: Vec<f32> = (0..c)
            .map(|i| (i as f32 * 0.37).sin() * 10f32.powi(i as i32 % 5 - 2))
            .collect();
        let f = Fixed::new(&x);
        let [lo, mid, hi] = f.planes();
        let xf: Vec<f64> = (0..c)
            .map(|j| {
                let u = i64::from(lo[j]) | (i64::from(mid[j]) << 8) | (i64::from(hi[j]) << 16);
                (u - OFFSET) as f64 * 2f64.powi(-f.shift)
            })
            .collect();
        let mut out = vec![0.0; r];
        matvec(&q, &sums, &scale, &f, &mut out);
        for row in 0..r {
            let want = exact(&q[row * c..(row + 1) * c], scale[row], &xf);
            assert_eq!(out[row], want as f32, "row {row}: correctly rounded");
            let f32_values = exact(
                &q[row * c..(row + 1) * c],
                scale[row],
                &x.iter().map(|v| f64::from(*v)).collect::<Vec<_>>(),
            );
            // the fixed point holds each input within 2^-23 max|x|, then one rounding
            let max = x.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
            let weights: f64 = q[row * c..(row + 1) * c]
                .iter()
                .map(|w| (f64::from(*w) * f64::from(scale[row])).abs())
                .sum();
            let bound =
                2f64.powi(-23) * max * weights + f64::from(f32::EPSILON) / 2.0 * f32_values.abs();
            assert!((f64::from(out[row]) - f32_values).abs() <= bound);
        }
    }

    #[test]
    fn every_path_gives_the_same_sums() {
        let (r, c) = (9, 96 + 5);
        let (q, _, _) = rows(r, c);
        let x: Vec<f32> = (0..c).map(|i| (i as f32 * 0.91).cos() - 0.5).collect();
        let f = Fixed::new(&x);
        let mut want = vec![[0; 3]; r];
        portable_sums(&q, f.planes(), &mut want);
        let mut got = vec![[0; 3]; r];
        sums_dispatch(&q, f.planes(), &mut got);
        assert_eq!(got, want);
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avxvnni") {
                let mut v = vec![[0; 3]; r];
                // SAFETY: checked above
                unsafe { simd::sums_avxvnni(&q, f.planes(), &mut v) };
                assert_eq!(v, want, "AVX-VNNI");
            }
            if is_x86_feature_detected!("avx512vnni") && is_x86_feature_detected!("avx512vl") {
                let mut v = vec![[0; 3]; r];
                // SAFETY: checked above
                unsafe { simd::sums_avx512vnni(&q, f.planes(), &mut v) };
                assert_eq!(v, want, "AVX512-VNNI");
            }
        }
        #[cfg(target_arch = "x86_64")]
        if is_x86_feature_detected!("avx2") {
            let mut v = vec![[0; 3]; r];
            // SAFETY: checked above
            unsafe { simd::sums_avx2(&q, f.planes(), &mut v) };
            assert_eq!(v, want, "AVX2 without VNNI");
        }
        // rows shorter than one register: the tail alone
        let mut short = vec![[0; 3]; r];
        let f = Fixed::new(&x[..19]);
        let q19: Vec<i8> = q
            .chunks_exact(c)
            .flat_map(|row| row[..19].to_vec())
            .collect();
        sums_dispatch(&q19, f.planes(), &mut short);
        let mut want = vec![[0; 3]; r];
        portable_sums(&q19, f.planes(), &mut want);
        assert_eq!(short, want);
        // the extremes of both operands at the most columns allowed: no lane overflows
        let (q, p) = (vec![-128i8; 2 * MAX_COLS], vec![255u8; MAX_COLS]);
        let mut s = vec![[0; 3]; 2];
        sums_dispatch(&q, [&p, &p, &p], &mut s);
        assert_eq!(s[1], [-128 * 255 * MAX_COLS as i32; 3]);
    }

    #[test]
    fn extreme_magnitudes_keep_their_bits_and_every_fill_agrees() {
        for x in [
            vec![f32::MAX, -1e30, 1.0],
            vec![f32::from_bits(1), -f32::from_bits(7), 0.0],
            vec![1e-30, -3e-31, 2.5e-30],
        ] {
            let f = Fixed::new(&x);
            let [lo, mid, hi] = f.planes();
            for (j, v) in x.iter().enumerate() {
                let u = i64::from(lo[j]) | (i64::from(mid[j]) << 8) | (i64::from(hi[j]) << 16);
                let back = (u - OFFSET) as f64 * 2f64.powi(-f.shift);
                assert!(
                    (back - f64::from(*v)).abs() <= 0.5 * 2f64.powi(-f.shift),
                    "{x:?}"
                );
            }
            let mut plain = vec![0u8; 3 * x.len()];
            let (a, rest) = plain.split_at_mut(x.len());
            let (b, c) = rest.split_at_mut(x.len());
            fill(&x, 2f64.powi(f.shift), [a, b, c]);
            assert_eq!(plain, f.planes, "portable and AVX2 fill");
        }
    }
}
