//! The small f32 kernels of the native backend, written so that the compiler vectorizes
//! them on the baseline x86-64 target (no fast-math, no target-cpu flags): an 8-lane dot
//! product, a branch-free `exp`, and the activations of the Mamba block.

use half::f16;

use super::int8;

/// A row-major weight matrix, in f32 or in f16. A bundle may store its matrices in f16
/// (values exact in f16, so ONNX Runtime's f32 graphs hold the same numbers). Where the
/// CPU widens f16 in hardware (F16C) they stay f16 in memory, which halves the bytes a
/// streaming step reads, and are widened in registers: the same sums, the same bits as
/// the f32 matrix of the same values. Elsewhere they are widened once, at load.
#[derive(Debug, Clone)]
pub struct Matrix {
    rows: usize,
    cols: usize,
    data: Data,
}

#[derive(Debug, Clone)]
enum Data {
    F32(Vec<f32>),
    F16(Vec<u16>),
    /// `W[r] = scale[r] * q[r]`, multiplied in exact integer arithmetic ([`int8`]);
    /// `row_sums[r] = sum(q[r])` undoes the offset of the unsigned fixed-point inputs.
    I8 {
        q: Vec<i8>,
        scale: Vec<f32>,
        row_sums: Vec<i32>,
    },
}

impl Matrix {
    /// A `rows x cols` matrix from row-major f32 values (`rows * cols` of them).
    pub fn from_f32(rows: usize, cols: usize, values: Vec<f32>) -> Matrix {
        debug_assert_eq!(values.len(), rows * cols);
        Matrix {
            rows,
            cols,
            data: Data::F32(values),
        }
    }

    /// A `rows x cols` matrix from row-major f16 bit patterns.
    pub fn from_f16(rows: usize, cols: usize, bits: Vec<u16>) -> Matrix {
        debug_assert_eq!(bits.len(), rows * cols);
        #[cfg(target_arch = "x86_64")]
        if simd::f16_available() {
            return Matrix {
                rows,
                cols,
                data: Data::F16(bits),
            };
        }
        let values = bits.iter().map(|b| f16::from_bits(*b).to_f32()).collect();
        Matrix::from_f32(rows, cols, values)
    }

    /// A `rows x cols` matrix of int8 values with one scale per row, `W[r] = scale[r]
    /// q[r]` (a quarter of the bytes of f32), for at most [`int8::MAX_COLS`] columns.
    /// Its products are exact integer sums over the input in 24-bit fixed point, rounded
    /// once for power-of-two scales ([`int8`]): the same bits on every CPU, batched or
    /// not.
    pub fn from_i8(rows: usize, cols: usize, q: Vec<i8>, scale: Vec<f32>) -> Matrix {
        debug_assert_eq!(q.len(), rows * cols);
        debug_assert_eq!(scale.len(), rows);
        debug_assert!(cols <= int8::MAX_COLS);
        let row_sums = if cols == 0 {
            vec![0; rows]
        } else {
            q.chunks_exact(cols)
                .map(|r| r.iter().map(|v| i32::from(*v)).sum())
                .collect()
        };
        Matrix {
            rows,
            cols,
            data: Data::I8 { q, scale, row_sums },
        }
    }

    /// Whether the values are kept in f16.
    #[cfg(test)]
    pub fn is_f16(&self) -> bool {
        matches!(self.data, Data::F16(_))
    }

    /// Bytes of weight data (what one pass over the matrix reads).
    pub fn bytes(&self) -> usize {
        match &self.data {
            Data::F32(v) => v.len() * 4,
            Data::F16(v) => v.len() * 2,
            Data::I8 { q, scale, .. } => q.len() + scale.len() * 4,
        }
    }

    /// `out = W x` (`x` of `cols`, `out` of `rows`). Every row is summed the same way (one
    /// 8-lane accumulator, then a fixed reduction), here and in [`Matrix::matvec_batch`],
    /// so that a window (rows batched over time) and a stream (one row at a time) give
    /// the same bits.
    #[inline]
    pub fn matvec(&self, x: &[f32], out: &mut [f32]) {
        if let Data::I8 { .. } = self.data {
            return self.int8_matvec(0, self.rows, &int8::Fixed::new(x), x, out);
        }
        self.rows_matvec(0, self.rows, x, out);
    }

    /// `outs[b] = W xs[b]` for a batch of inputs (rows of `cols`), outputs in rows of
    /// `rows`: blocks of weight rows stay in cache for the whole batch; each row is
    /// summed as in [`Matrix::matvec`].
    pub fn matvec_batch(&self, xs: &[f32], outs: &mut [f32]) {
        const BLOCK: usize = 16;
        let (n_in, n_out) = (self.cols, self.rows);
        let batch = xs.len() / n_in.max(1);
        if let Data::I8 { .. } = self.data {
            // every input in fixed point once, for all the blocks of rows
            let xs: Vec<&[f32]> = xs.chunks_exact(n_in.max(1)).collect();
            let fixed: Vec<int8::Fixed> = xs.iter().map(|x| int8::Fixed::new(x)).collect();
            for o0 in (0..n_out).step_by(BLOCK) {
                let o1 = (o0 + BLOCK).min(n_out);
                for b in 0..batch {
                    let out = &mut outs[b * n_out + o0..b * n_out + o1];
                    self.int8_matvec(o0, o1, &fixed[b], xs[b], out);
                }
            }
            return;
        }
        for o0 in (0..n_out).step_by(BLOCK) {
            let o1 = (o0 + BLOCK).min(n_out);
            for b in 0..batch {
                self.rows_matvec(
                    o0,
                    o1,
                    &xs[b * n_in..(b + 1) * n_in],
                    &mut outs[b * n_out + o0..b * n_out + o1],
                );
            }
        }
    }

    /// Rows `r0..r1` of `W x` into `out` (`r1 - r0` long).
    #[inline]
    fn rows_matvec(&self, r0: usize, r1: usize, x: &[f32], out: &mut [f32]) {
        let n = self.cols;
        match &self.data {
            Data::F32(w) => matvec_f32(&w[r0 * n..r1 * n], x, out),
            Data::F16(w) => {
                #[cfg(target_arch = "x86_64")]
                {
                    // SAFETY: F16 storage exists only where the CPU has AVX2, FMA and F16C
                    unsafe { simd::matvec_f16(&w[r0 * n..r1 * n], x, out) }
                }
                #[cfg(not(target_arch = "x86_64"))]
                unreachable!("f16 storage is x86-64 only: {}", w.len())
            }
            Data::I8 { .. } => self.int8_matvec(r0, r1, &int8::Fixed::new(x), x, out),
        }
    }

    /// Rows `r0..r1` of an int8 `W x`, given `x` in fixed point: exact integer sums, or
    /// for an input with a NaN or an infinity the f32 sums, which propagate it.
    fn int8_matvec(&self, r0: usize, r1: usize, fixed: &int8::Fixed, x: &[f32], out: &mut [f32]) {
        let Data::I8 { q, scale, row_sums } = &self.data else {
            return;
        };
        debug_assert_eq!(x.len(), self.cols, "input length");
        let (n, q, scale) = (
            self.cols,
            &q[r0 * self.cols..r1 * self.cols],
            &scale[r0..r1],
        );
        if fixed.is_finite() {
            return int8::matvec(q, &row_sums[r0..r1], scale, fixed, out);
        }
        for ((o, row), s) in out.iter_mut().zip(q.chunks_exact(n.max(1))).zip(scale) {
            // not a hot path: the row widened, then the f32 sum
            let row: Vec<f32> = row.iter().map(|v| f32::from(*v)).collect();
            *o = portable::dot(&row, x) * s;
        }
    }
}

/// `out = W x` for a row-major f32 `W` of `out.len()` rows.
#[inline]
fn matvec_f32(w: &[f32], x: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if simd::available() {
        // SAFETY: the CPU has AVX2 and FMA
        return unsafe { simd::matvec(w, x, out) };
    }
    for (o, row) in out.iter_mut().zip(w.chunks_exact(x.len())) {
        *o = portable::dot(row, x);
    }
}

/// Per row of `p`, the pairwise tree `((p0 + p1) + (p2 + p3)) + ((p4 + p5) + (p6 + p7))`.
#[inline(always)]
pub fn sum_rows8(p: &[[f32; 8]; 8]) -> [f32; 8] {
    p.map(|r| ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7])))
}

/// [`sum_rows8`] with AVX: `hadd` of row pairs twice (adjacent pairs, then their sums),
/// one exchange of register halves, and one add: the same additions in the same order.
/// Only for callers compiled with AVX2 (such as [`Mamba`](super::Mamba)'s AVX2 body); elsewhere
/// it is [`sum_rows8`].
#[inline(always)]
pub fn sum_rows8_simd(p: &[[f32; 8]; 8]) -> [f32; 8] {
    #[cfg(target_arch = "x86_64")]
    if simd::available() {
        // SAFETY: the CPU has AVX2
        return unsafe { simd::sum_rows8(p) };
    }
    sum_rows8(p)
}

/// Whether the AVX2 + FMA kernels run on this CPU.
#[cfg(target_arch = "x86_64")]
pub fn simd_available() -> bool {
    simd::available()
}

/// The portable arithmetic: eight lanes in an array, which the compiler keeps in SSE
/// registers.
pub(super) mod portable {
    /// The portable `dot`, inlinable into any caller.
    #[inline(always)]
    pub fn dot(a: &[f32], b: &[f32]) -> f32 {
        let mut acc = [0.0f32; 8];
        let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
        let (ra, rb) = (ca.remainder(), cb.remainder());
        for (x, y) in ca.zip(cb) {
            for i in 0..8 {
                acc[i] += x[i] * y[i];
            }
        }
        let mut s =
            ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]));
        for (x, y) in ra.iter().zip(rb) {
            s += x * y;
        }
        s
    }
}

/// AVX2 + FMA, chosen at run time: one 8-lane FMA accumulator per row, four rows at a
/// time so that each load of `x` serves four rows. One kernel body ([`simd::rows`]) for
/// f32 and f16 weights; each entry point enables the CPU features its type needs.
#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;
    use std::sync::OnceLock;

    pub fn available() -> bool {
        static AVAILABLE: OnceLock<bool> = OnceLock::new();
        *AVAILABLE
            .get_or_init(|| is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma"))
    }

    /// AVX2, FMA and F16C (hardware f16 widening).
    pub fn f16_available() -> bool {
        static AVAILABLE: OnceLock<bool> = OnceLock::new();
        *AVAILABLE.get_or_init(|| available() && is_x86_feature_detected!("f16c"))
    }

    /// A stored weight: f32 or f16 bits, widened exactly to f32.
    pub trait Weight: Copy {
        /// Eight weights from `p` as f32 lanes.
        ///
        /// # Safety
        /// `p` must point at eight readable weights, and the CPU must have the features
        /// of the entry point the kernel runs in.
        unsafe fn load8(p: *const Self) -> __m256;
        /// One weight as f32.
        fn widen(self) -> f32;
    }

    impl Weight for f32 {
        #[inline(always)]
        unsafe fn load8(p: *const f32) -> __m256 {
            // SAFETY: the caller's guarantee (AVX)
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        fn widen(self) -> f32 {
            self
        }
    }

    impl Weight for u16 {
        #[inline(always)]
        unsafe fn load8(p: *const u16) -> __m256 {
            // SAFETY: the caller's guarantee (F16C)
            unsafe { _mm256_cvtph_ps(_mm_loadu_si128(p.cast::<__m128i>())) }
        }
        #[inline(always)]
        fn widen(self) -> f32 {
            super::f16::from_bits(self).to_f32()
        }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn hsum(v: __m256) -> f32 {
        // the same order as the portable path: (0+4, 1+5, 2+6, 3+7), then pairs
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let mut l = [0.0f32; 4];
        // SAFETY: `l` has room for four lanes
        unsafe { _mm_storeu_ps(l.as_mut_ptr(), s) };
        (l[0] + l[1]) + (l[2] + l[3])
    }

    /// [`hsum`] of four registers at once: the same additions, by `hadd`.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn hsum4(v: [__m256; 4]) -> [f32; 4] {
        let s = v.map(|v| _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1)));
        // [s0+s1, s2+s3] of two rows, then of those pairs: (s0+s1)+(s2+s3) per row
        let t = _mm_hadd_ps(_mm_hadd_ps(s[0], s[1]), _mm_hadd_ps(s[2], s[3]));
        let mut out = [0.0f32; 4];
        // SAFETY: `out` has room for four lanes
        unsafe { _mm_storeu_ps(out.as_mut_ptr(), t) };
        out
    }

    /// The scalar tail of a row after its full blocks of eight, added to `s` in order.
    #[inline(always)]
    fn tail<T: Weight>(a: &[T], b: &[f32], mut s: f32) -> f32 {
        for (x, y) in a.iter().zip(b) {
            s += x.widen() * y;
        }
        s
    }

    /// `out[r] = w[r] . x` for the rows of `w` (row length `x.len()`); the body of every
    /// entry point below, inlined into it so that it runs with the entry's features.
    ///
    /// # Safety
    /// The CPU must have AVX2, FMA and what `T::load8` needs.
    #[inline(always)]
    unsafe fn rows<T: Weight>(w: &[T], x: &[f32], out: &mut [f32]) {
        let n = x.len();
        let full = n / 8 * 8;
        let rows = out.len().min(w.len() / n.max(1));
        let mut o = 0;
        while o + 4 <= rows {
            let r = [
                &w[o * n..(o + 1) * n],
                &w[(o + 1) * n..(o + 2) * n],
                &w[(o + 2) * n..(o + 3) * n],
                &w[(o + 3) * n..(o + 4) * n],
            ];
            // SAFETY: the caller's guarantee (AVX)
            let mut acc = [unsafe { _mm256_setzero_ps() }; 4];
            let mut i = 0;
            while i < full {
                // SAFETY: i + 8 <= full <= n, the length of x and of every row
                unsafe {
                    let xv = _mm256_loadu_ps(x.as_ptr().add(i));
                    for k in 0..4 {
                        acc[k] = _mm256_fmadd_ps(T::load8(r[k].as_ptr().add(i)), xv, acc[k]);
                    }
                }
                i += 8;
            }
            // SAFETY: the caller's guarantee
            let sums = unsafe { hsum4(acc) };
            for k in 0..4 {
                out[o + k] = tail(&r[k][full..], &x[full..], sums[k]);
            }
            o += 4;
        }
        while o < rows {
            let row = &w[o * n..(o + 1) * n];
            // SAFETY: the caller's guarantee (AVX)
            let mut acc = unsafe { _mm256_setzero_ps() };
            let mut i = 0;
            while i < full {
                // SAFETY: i + 8 <= full <= n
                unsafe {
                    acc = _mm256_fmadd_ps(
                        T::load8(row.as_ptr().add(i)),
                        _mm256_loadu_ps(x.as_ptr().add(i)),
                        acc,
                    );
                }
                i += 8;
            }
            // SAFETY: the caller's guarantee
            out[o] = tail(&row[full..], &x[full..], unsafe { hsum(acc) });
            o += 1;
        }
    }

    /// See [`super::sum_rows8_simd`].
    ///
    /// # Safety
    /// The CPU must have AVX2.
    #[inline]
    #[target_feature(enable = "avx2")]
    pub unsafe fn sum_rows8(p: &[[f32; 8]; 8]) -> [f32; 8] {
        // SAFETY: eight rows of eight floats
        let r = |k: usize| unsafe { _mm256_loadu_ps(p[k].as_ptr()) };
        // per 128-bit half: [a0+a1, a2+a3, b0+b1, b2+b3]
        let (t01, t23) = (_mm256_hadd_ps(r(0), r(1)), _mm256_hadd_ps(r(2), r(3)));
        let (t45, t67) = (_mm256_hadd_ps(r(4), r(5)), _mm256_hadd_ps(r(6), r(7)));
        // rows 0-3 (then 4-7): (p0+p1)+(p2+p3) in the low half, (p4+p5)+(p6+p7) in the high
        let (u0, u1) = (_mm256_hadd_ps(t01, t23), _mm256_hadd_ps(t45, t67));
        let lo = _mm256_permute2f128_ps::<0x20>(u0, u1);
        let hi = _mm256_permute2f128_ps::<0x31>(u0, u1);
        let mut out = [0.0f32; 8];
        // SAFETY: `out` has room for eight lanes
        unsafe { _mm256_storeu_ps(out.as_mut_ptr(), _mm256_add_ps(lo, hi)) };
        out
    }

    /// f32 rows.
    ///
    /// # Safety
    /// The CPU must have AVX2 and FMA.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn matvec(w: &[f32], x: &[f32], out: &mut [f32]) {
        // SAFETY: this function's features
        unsafe { rows(w, x, out) }
    }

    /// f16 rows, widened in registers: the same operations in the same order on the
    /// same (exactly widened) values, so the same bits as [`matvec`].
    ///
    /// # Safety
    /// The CPU must have AVX2, FMA and F16C.
    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn matvec_f16(w: &[u16], x: &[f32], out: &mut [f32]) {
        // SAFETY: this function's features
        unsafe { rows(w, x, out) }
    }
}

/// `e^x` to about 2 ulp, branch-free (Cephes `expf`: `2^n` by the exponent bits times a
/// degree-6 polynomial on `|r| <= ln2/2`), so that the SSM's `exp(delta * A)` over the
/// state vectorizes. Inputs are clamped to `[-87, 88]` (normal results only).
#[inline(always)]
pub fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding it rounds to an integer
    let x = x.clamp(-87.0, 88.0);
    let t = x.mul_add(LOG2E, ROUND);
    // the integer n sits in the low mantissa bits of t: no float-to-int cast needed
    let n_bits = t.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let n = t - ROUND;
    let r = (-n).mul_add(C2, (-n).mul_add(C1, x));
    let p = 1.987_569_1e-4f32
        .mul_add(r, 1.398_2e-3)
        .mul_add(r, 8.333_452e-3)
        .mul_add(r, 4.166_579_6e-2)
        .mul_add(r, 1.666_666_5e-1)
        .mul_add(r, 0.5);
    let p = (p * r).mul_add(r, r) + 1.0;
    p * f32::from_bits((n_bits.wrapping_add(127) << 23) as u32)
}

/// `ln(1 + y)` for `y` in `[0, 1]`, branch-free: `2 atanh(s)` with `s = y / (2 + y)`
/// (`s <= 1/3`), as an odd series to `s^17`; accurate to a few ulp, tiny `y` included.
#[inline(always)]
fn ln_1p_unit(y: f32) -> f32 {
    let s = y / (2.0 + y);
    let s2 = s * s;
    let p = ((((((((1.0 / 17.0) * s2 + 1.0 / 15.0) * s2 + 1.0 / 13.0) * s2 + 1.0 / 11.0) * s2
        + 1.0 / 9.0)
        * s2
        + 1.0 / 7.0)
        * s2
        + 1.0 / 5.0)
        * s2
        + 1.0 / 3.0)
        * s2;
    2.0 * (s + s * p)
}

/// `x * sigmoid(x)`.
#[inline(always)]
pub fn silu(x: f32) -> f32 {
    x / (1.0 + exp(-x))
}

/// `ln(1 + e^x)` as `max(x, 0) + ln(1 + e^-|x|)`, branch-free; PyTorch's `softplus`
/// (which is linear above 20) to within an ulp or two.
#[inline(always)]
pub fn softplus(x: f32) -> f32 {
    x.max(0.0) + ln_1p_unit(exp(-x.abs()))
}

/// LayerNorm in place (biased variance, as PyTorch).
pub fn layer_norm(x: &mut [f32], weight: &[f32], bias: &[f32], eps: f32) {
    let n = x.len() as f32;
    let mean = x.iter().sum::<f32>() / n;
    let var = x.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / n;
    let inv = 1.0 / (var + eps).sqrt();
    for ((v, w), b) in x.iter_mut().zip(weight).zip(bias) {
        *v = (*v - mean) * inv * w + b;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn exp_is_accurate_over_the_range_the_ssm_uses() {
        let mut worst: f64 = 0.0;
        // below -80 the results approach the denormals (and are 0 for the SSM's purposes)
        for k in -80_000..=20_000 {
            let x = k as f32 * 1e-3;
            let rel = ((exp(x) as f64) - (x as f64).exp()).abs() / (x as f64).exp();
            worst = worst.max(rel);
        }
        // the documented accuracy, 2 ulp: a relative error of at most 2 * 2^-23
        assert!(
            worst <= 2.0 * f64::from(f32::EPSILON),
            "relative error {worst}"
        );
        assert_eq!(exp(-1000.0), exp(-87.0), "clamped, not a denormal or NaN");
    }

    #[test]
    fn dot_and_matvec_match_a_plain_sum() {
        let a: Vec<f32> = (0..37).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..37).map(|i| (i as f32 * 0.11).cos()).collect();
        let plain: f64 = a
            .iter()
            .zip(&b)
            .map(|(x, y)| f64::from(*x) * f64::from(*y))
            .sum();
        // a 37-term f32 dot product in any order, with or without FMA, lies within
        // gamma_37 sum |a_i b_i| of the exact one (Higham, section 3.1)
        let u = f64::from(f32::EPSILON) / 2.0;
        let gamma = 37.0 * u / (1.0 - 37.0 * u);
        let bound = gamma
            * a.iter()
                .zip(&b)
                .map(|(x, y)| (f64::from(*x) * f64::from(*y)).abs())
                .sum::<f64>();
        let mut one = [0.0];
        Matrix::from_f32(1, 37, a.clone()).matvec(&b, &mut one);
        assert!((f64::from(one[0]) - plain).abs() <= bound);
        assert!((f64::from(portable::dot(&a, &b)) - plain).abs() <= bound);
        let w: Vec<f32> = (0..3 * 37).map(|i| (i as f32 * 0.05).sin()).collect();
        let w = Matrix::from_f32(3, 37, w);
        let mut single = [0.0; 3];
        w.matvec(&a, &mut single);
        let xs = [a.clone(), b.clone()].concat();
        let mut batched = [0.0; 6];
        w.matvec_batch(&xs, &mut batched);
        assert_eq!(&batched[..3], &single, "batched rows are bit-identical");
    }

    #[test]
    fn int8_matrices_match_their_f32_values_batched_or_not() {
        // 21 rows (blocks of 16 in a batch, of 4 in a kernel, single rows) of 77 columns
        let (rows, cols) = (21, 77);
        let q: Vec<i8> = (0..rows * cols)
            .map(|i| ((i * 37 % 255) as i32 - 127) as i8)
            .collect();
        let scale: Vec<f32> = (0..rows).map(|r| 2f32.powi(-(r as i32 % 5) - 3)).collect();
        let m = Matrix::from_i8(rows, cols, q.clone(), scale.clone());
        assert_eq!(m.bytes(), rows * cols + rows * 4);
        let x: Vec<f32> = (0..cols).map(|i| (i as f32 * 0.21).sin() * 3.0).collect();
        let mut got = vec![0.0; rows];
        m.matvec(&x, &mut got);
        let max = x.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
        for r in 0..rows {
            let row = &q[r * cols..(r + 1) * cols];
            let w = row.iter().map(|a| f64::from(*a) * f64::from(scale[r]));
            let exact: f64 = w.clone().zip(&x).map(|(a, b)| a * f64::from(*b)).sum();
            // each input within 2^-23 of the largest, then one f32 rounding
            let bound = 2f64.powi(-23) * max * w.map(f64::abs).sum::<f64>()
                + f64::from(f32::EPSILON) * exact.abs();
            assert!(
                (f64::from(got[r]) - exact).abs() <= bound,
                "row {r}: {} against {exact} (bound {bound})",
                got[r]
            );
        }
        let y: Vec<f32> = x.iter().map(|v| v * -0.5 + 0.1).collect();
        let xs = [x.clone(), y.clone()].concat();
        let mut batched = vec![0.0; 2 * rows];
        m.matvec_batch(&xs, &mut batched);
        assert_eq!(&batched[..rows], &got[..], "batched rows are bit-identical");
        m.matvec(&y, &mut got);
        assert_eq!(&batched[rows..], &got[..]);
        // an infinite input propagates as in f32 arithmetic
        let mut inf = x.clone();
        inf[3] = f32::INFINITY;
        m.matvec(&inf, &mut got);
        assert!(got.iter().all(|v| !v.is_finite()));
    }

    #[test]
    fn f16_matrices_give_the_bits_of_their_f32_values() {
        // 7 rows (a 4-row block, then single rows) of 37 (a tail after 32), values of
        // every magnitude f16 holds, subnormals included
        let (rows, cols) = (7, 37);
        let bits: Vec<u16> = (0..rows * cols)
            .map(|i| {
                f16::from_f32(((i as f32) * 0.731).sin() * 10f32.powi(i as i32 % 9 - 6)).to_bits()
            })
            .collect();
        let values: Vec<f32> = bits.iter().map(|b| f16::from_bits(*b).to_f32()).collect();
        let (h, f) = (
            Matrix::from_f16(rows, cols, bits),
            Matrix::from_f32(rows, cols, values),
        );
        #[cfg(target_arch = "x86_64")]
        assert_eq!(h.is_f16(), simd::f16_available());
        assert_eq!(f.bytes(), rows * cols * 4);
        let xs: Vec<f32> = (0..3 * cols).map(|i| (i as f32 * 0.13).cos()).collect();
        let (mut a, mut b) = (vec![0.0; 3 * rows], vec![0.0; 3 * rows]);
        h.matvec_batch(&xs, &mut a);
        f.matvec_batch(&xs, &mut b);
        assert_eq!(a, b);
        h.matvec(&xs[..cols], &mut a[..rows]);
        assert_eq!(a[..rows], b[..rows]);
    }

    #[test]
    fn activations_match_their_definitions() {
        // silu = x / (1 + e^-x): exp within 2 ulp (2 * 2^-23 relative), then an addition
        // (whose relative error is at most exp's plus u) and a division, u = 2^-24 each
        let u = f64::from(f32::EPSILON) / 2.0;
        let silu_rel = (4.0 * u + 2.0 * u) * (1.0 + 1e-6);
        for k in -4000..=4000 {
            let x = k as f32 * 0.01;
            let xs = f64::from(x);
            let want = xs / (1.0 + (-xs).exp());
            assert!(
                (f64::from(silu(x)) - want).abs() <= silu_rel * want.abs(),
                "silu({x}): {} against {want}",
                silu(x)
            );
            let sp = xs.exp().ln_1p();
            assert!(
                (f64::from(softplus(x)) - sp).abs() <= 4e-7 * sp.max(1e-30),
                "softplus({x}): {} against {sp}",
                softplus(x)
            );
        }
        let mut v = [1.0f32, 2.0, 4.0, 7.0];
        layer_norm(&mut v, &[1.0; 4], &[0.0; 4], 1e-5);
        assert!(v.iter().sum::<f32>().abs() < 1e-5);
        let var: f32 = v.iter().map(|x| x * x).sum::<f32>() / 4.0;
        assert!((var - 1.0).abs() < 1e-3);
    }
}
