//! EVC-Mamba in pure Rust, from `weights.safetensors` (tensor names in
//! `docs/model-bundle.md`): normalization, up-projection, `n_k` post-norm Mamba blocks
//! `H <- LN(H + Mamba(H))`, the NIG head on the last hidden state.
//!
//! Two modes with the same arithmetic: [`Mamba::window`] runs a window layer by layer
//! from zero state (the paper's sequence-to-one inference); [`Mamba::step`] advances one
//! vehicle's [`MambaState`] by one sample, O(1) per estimate. [`Mamba::step_batch`] steps
//! many vehicles at once, reading each weight row once for the whole batch.

use safetensors::{Dtype, SafeTensors};

use super::bundle::{Architecture, Bundle, ModelError};
use super::int8::MAX_COLS as MAX_INT8_COLS;
use super::kernels::{self, Matrix, exp, layer_norm, portable, silu, softplus};

/// LayerNorm epsilon (PyTorch's default, used in training).
const LN_EPS: f32 = 1e-5;

thread_local! {
    /// [`Mamba::step`]'s vectors, kept between steps: a server steps each vehicle 50
    /// times a second, and zeroed allocations showed at 2 % of a loaded server's CPU.
    static STEP_SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One Mamba block's weights.
#[derive(Debug, Clone)]
struct Layer {
    /// `[2 di, d]`: the `x` and gate `z` projections.
    in_w: Matrix,
    /// `[di, k]` depthwise causal convolution.
    conv_w: Vec<f32>,
    conv_b: Vec<f32>,
    /// `[r + 2N, di]`: `Delta` (rank r), `B`, `C`.
    x_w: Matrix,
    /// `[di, r]`.
    dt_w: Matrix,
    dt_b: Vec<f32>,
    /// `A = -exp(A_log)`, `[di, N]`.
    a: Vec<f32>,
    /// Skip `D`, `[di]`.
    d_skip: Vec<f32>,
    /// `[d, di]`.
    out_w: Matrix,
    ln_w: Vec<f32>,
    ln_b: Vec<f32>,
}

/// The network, shared read-only by every session that uses it.
#[derive(Debug, Clone)]
pub struct Mamba {
    m: usize,
    d: usize,
    di: usize,
    n: usize,
    r: usize,
    k: usize,
    norm_mean: Vec<f32>,
    norm_std: Vec<f32>,
    up_w: Matrix,
    up_b: Vec<f32>,
    layers: Vec<Layer>,
    head_w: Matrix,
    head_b: Vec<f32>,
    out_scale: [f32; 2],
    out_offset: [f32; 2],
}

/// One vehicle's recurrent state: per layer the last `k - 1` convolution inputs (oldest
/// first) and the SSM state; the same layout as `step.onnx`'s state at batch 1.
#[derive(Debug, Clone, PartialEq)]
pub struct MambaState {
    /// `[layers, di, k - 1]`.
    pub conv: Vec<f32>,
    /// `[layers, di, N]`.
    pub ssm: Vec<f32>,
}

impl MambaState {
    /// Size in bytes of the state (what a session carries per vehicle).
    pub fn bytes(&self) -> usize {
        (self.conv.len() + self.ssm.len()) * std::mem::size_of::<f32>()
    }

    /// Back to the zero state (the start of a window).
    pub fn clear(&mut self) {
        self.conv.fill(0.0);
        self.ssm.fill(0.0);
    }

    /// Little-endian bytes: conv then ssm (a session snapshot).
    pub fn to_bytes(&self) -> Vec<u8> {
        self.conv
            .iter()
            .chain(&self.ssm)
            .flat_map(|v| v.to_le_bytes())
            .collect()
    }

    /// Restores [`MambaState::to_bytes`] into a state of this shape.
    pub fn load_bytes(&mut self, bytes: &[u8]) -> Result<(), ModelError> {
        if bytes.len() != self.bytes() {
            return Err(ModelError::invalid(
                "state",
                format!(
                    "{} bytes, this model's state has {}",
                    bytes.len(),
                    self.bytes()
                ),
            ));
        }
        let mut values = bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]));
        for v in self.conv.iter_mut().chain(self.ssm.iter_mut()) {
            *v = values.next().unwrap_or(0.0);
        }
        Ok(())
    }
}

/// Scratch vectors of a batched step (per vehicle: `xz`, `y`, `out`).
struct Scratch {
    xz: Vec<f32>,
    y: Vec<f32>,
    out: Vec<f32>,
}

/// A tensor's values as stored: f32, f16 bit patterns, or int8.
enum Values {
    F32(Vec<f32>),
    F16(Vec<u16>),
    I8(Vec<i8>),
}

/// Reads one tensor (F32, F16 or I8) of the given shape, all values finite.
fn values(st: &SafeTensors<'_>, name: &str, shape: &[usize]) -> Result<Values, ModelError> {
    let file = format!("weights.safetensors: {name}");
    let t = st
        .tensor(name)
        .map_err(|e| ModelError::invalid(&file, e.to_string()))?;
    if t.shape() != shape {
        return Err(ModelError::invalid(
            &file,
            format!("shape {:?}, expected {shape:?}", t.shape()),
        ));
    }
    let (values, finite) = match t.dtype() {
        Dtype::F32 => {
            let v: Vec<f32> = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            let finite = v.iter().all(|x| x.is_finite());
            (Values::F32(v), finite)
        }
        Dtype::F16 => {
            let v: Vec<u16> = t
                .data()
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            let finite = v.iter().all(|b| half::f16::from_bits(*b).is_finite());
            (Values::F16(v), finite)
        }
        Dtype::I8 => (
            Values::I8(t.data().iter().map(|b| i8::from_le_bytes([*b])).collect()),
            true,
        ),
        other => {
            return Err(ModelError::invalid(
                &file,
                format!("{other:?}, expected F32, F16 or I8"),
            ));
        }
    };
    if !finite {
        return Err(ModelError::invalid(&file, "not finite"));
    }
    Ok(values)
}

/// A tensor widened to f32 (int8 only for matrices, with their scales).
fn tensor(st: &SafeTensors<'_>, name: &str, shape: &[usize]) -> Result<Vec<f32>, ModelError> {
    Ok(match values(st, name, shape)? {
        Values::F32(v) => v,
        Values::F16(v) => v
            .iter()
            .map(|b| half::f16::from_bits(*b).to_f32())
            .collect(),
        Values::I8(_) => {
            return Err(ModelError::invalid(
                format!("weights.safetensors: {name}"),
                "I8, expected F32 or F16 (int8 is for weight matrices)",
            ));
        }
    })
}

/// A `[rows, cols]` weight matrix, kept in f16 or int8 where the bundle stores it so (an
/// int8 matrix with its per-row scales, `{name}_scale`, powers of two).
fn matrix(
    st: &SafeTensors<'_>,
    name: &str,
    rows: usize,
    cols: usize,
) -> Result<Matrix, ModelError> {
    Ok(match values(st, name, &[rows, cols])? {
        Values::F32(v) => Matrix::from_f32(rows, cols, v),
        Values::F16(v) => Matrix::from_f16(rows, cols, v),
        Values::I8(q) => {
            if cols > MAX_INT8_COLS {
                return Err(ModelError::invalid(
                    format!("weights.safetensors: {name}"),
                    format!("{cols} columns, int8 matrices have at most {MAX_INT8_COLS}"),
                ));
            }
            let scale_name = format!("{name}_scale");
            let scale = tensor(st, &scale_name, &[rows])?;
            // a power of two: a positive normal number with an empty mantissa
            if scale
                .iter()
                .any(|s| !s.is_normal() || *s < 0.0 || s.to_bits() & 0x007f_ffff != 0)
            {
                return Err(ModelError::invalid(
                    format!("weights.safetensors: {scale_name}"),
                    "not a positive power of two",
                ));
            }
            Matrix::from_i8(rows, cols, q, scale)
        }
    })
}

impl Mamba {
    /// Reads the weights of a Mamba bundle, checking every tensor's shape against
    /// `model.json`.
    pub fn from_bundle(bundle: &Bundle) -> Result<Mamba, ModelError> {
        let meta = &bundle.meta;
        if meta.architecture != Architecture::EvcMamba {
            return Err(ModelError::invalid(
                format!("{}/model.json: architecture", bundle.origin),
                format!(
                    "{}: the native backend runs Mamba bundles",
                    meta.architecture.name()
                ),
            ));
        }
        let h = &meta.hyper;
        // sizes a file says: bounded before any product or allocation is made of them
        let need = |v: Option<usize>, field: &str| {
            v.filter(|x| (1..=MAX_SIZE).contains(x)).ok_or_else(|| {
                ModelError::invalid(
                    format!("{}/model.json: hyper.{field}", bundle.origin),
                    format!("missing, zero or over {MAX_SIZE}"),
                )
            })
        };
        let (m, d) = (
            meta.inputs.channels.len(),
            need(Some(h.d_model), "d_model")?,
        );
        let n = need(h.d_state, "d_state")?;
        let k = need(h.d_conv, "d_conv")?;
        let di = need(h.d_inner, "d_inner")?;
        let r = need(h.dt_rank, "dt_rank")?;
        need(Some(h.n_layers), "n_layers")?;
        let bytes = bundle.weights.as_deref().ok_or_else(|| {
            ModelError::invalid(format!("{}/weights.safetensors", bundle.origin), "missing")
        })?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| {
            ModelError::invalid(
                format!("{}/weights.safetensors", bundle.origin),
                e.to_string(),
            )
        })?;
        // grown as the layers' tensors are found, not as the file says
        let mut layers = Vec::new();
        for l in 0..h.n_layers {
            let p = |name: &str| format!("layers.{l}.{name}");
            let a_log = tensor(&st, &p("mixer.A_log"), &[di, n])?;
            layers.push(Layer {
                in_w: matrix(&st, &p("mixer.in_proj.weight"), 2 * di, d)?,
                conv_w: tensor(&st, &p("mixer.conv1d.weight"), &[di, 1, k])?,
                conv_b: tensor(&st, &p("mixer.conv1d.bias"), &[di])?,
                x_w: matrix(&st, &p("mixer.x_proj.weight"), r + 2 * n, di)?,
                dt_w: matrix(&st, &p("mixer.dt_proj.weight"), di, r)?,
                dt_b: tensor(&st, &p("mixer.dt_proj.bias"), &[di])?,
                a: a_log.iter().map(|v| -v.exp()).collect(),
                d_skip: tensor(&st, &p("mixer.D"), &[di])?,
                out_w: matrix(&st, &p("mixer.out_proj.weight"), d, di)?,
                ln_w: tensor(&st, &p("norm.weight"), &[d])?,
                ln_b: tensor(&st, &p("norm.bias"), &[d])?,
            });
        }
        let pair = |name: &str| -> Result<[f32; 2], ModelError> {
            let v = tensor(&st, name, &[2])?;
            Ok([v[0], v[1]])
        };
        let norm_std = tensor(&st, "norm_std", &[m])?;
        if norm_std.iter().any(|s| s.is_nan() || *s <= 0.0) {
            return Err(ModelError::invalid(
                format!("{}/weights.safetensors: norm_std", bundle.origin),
                "every input's spread must be above 0 (the inputs are divided by it)",
            ));
        }
        let out_scale = pair("out_scale")?;
        if out_scale.contains(&0.0) {
            return Err(ModelError::invalid(
                format!("{}/weights.safetensors: out_scale", bundle.origin),
                "a zero scale leaves the output without its units",
            ));
        }
        Ok(Mamba {
            m,
            d,
            di,
            n,
            r,
            k,
            norm_mean: tensor(&st, "norm_mean", &[m])?,
            norm_std,
            up_w: matrix(&st, "up.weight", d, m)?,
            up_b: tensor(&st, "up.bias", &[d])?,
            layers,
            head_w: matrix(&st, "head.weight", 8, d)?,
            head_b: tensor(&st, "head.bias", &[8])?,
            out_scale,
            out_offset: pair("out_offset")?,
        })
    }

    /// Number of input channels.
    pub fn inputs(&self) -> usize {
        self.m
    }

    /// Bytes of weight matrices one step reads (f16 matrices count 2 bytes a value).
    pub fn matrix_bytes(&self) -> usize {
        self.up_w.bytes()
            + self.head_w.bytes()
            + self
                .layers
                .iter()
                .map(|l| l.in_w.bytes() + l.x_w.bytes() + l.dt_w.bytes() + l.out_w.bytes())
                .sum::<usize>()
    }

    /// A zero state for one vehicle.
    pub fn state(&self) -> MambaState {
        MambaState {
            conv: vec![0.0; self.layers.len() * self.di * (self.k - 1)],
            ssm: vec![0.0; self.layers.len() * self.di * self.n],
        }
    }

    fn scratch(&self, batch: usize) -> Scratch {
        Scratch {
            xz: vec![0.0; batch * 2 * self.di],
            y: vec![0.0; batch * self.di],
            out: vec![0.0; batch * self.d],
        }
    }

    /// Normalization and up-projection of one raw input row into `h` (`[d]`).
    fn embed(&self, input: &[f32], h: &mut [f32]) {
        let (mut small, mut large) = ([0.0f32; 16], Vec::new());
        let x = if self.m <= small.len() {
            &mut small[..self.m]
        } else {
            large.resize(self.m, 0.0);
            &mut large[..]
        };
        for (((x, v), m), s) in x
            .iter_mut()
            .zip(input)
            .zip(&self.norm_mean)
            .zip(&self.norm_std)
        {
            *x = (v - m) / s;
        }
        self.up_w.matvec(x, h);
        for (v, b) in h.iter_mut().zip(&self.up_b) {
            *v += b;
        }
    }

    /// The head on the last hidden state, to physical NIG parameters in bundle order.
    fn head(&self, h: &[f32]) -> [f32; 8] {
        let mut raw = [0.0f32; 8];
        self.head_w.matvec(h, &mut raw);
        for (v, b) in raw.iter_mut().zip(&self.head_b) {
            *v += b;
        }
        let (s, o) = (self.out_scale, self.out_offset);
        [
            o[0] + s[0] * raw[0],
            o[1] + s[1] * raw[1],
            softplus(raw[2]),
            softplus(raw[3]),
            softplus(raw[4]) + 1.0,
            softplus(raw[5]) + 1.0,
            softplus(raw[6]) * (s[0] * s[0]),
            softplus(raw[7]) * (s[1] * s[1]),
        ]
    }

    /// Convolution, SSM and gate for one sample, given its `xz` projection; updates the
    /// layer's state of this vehicle and writes `y` (`[di]`). Compiled twice (AVX2 + FMA
    /// and portable) from one body with the same IEEE operations (fused multiply-adds
    /// included), so both give the same bits; on a CPU without FMA the portable body
    /// calls the library's `fmaf`, slower but exact.
    fn mix(
        &self,
        layer: &Layer,
        xz: &[f32],
        conv: &mut [f32],
        ssm: &mut [f32],
        s: &mut ScratchOne<'_>,
    ) {
        #[cfg(target_arch = "x86_64")]
        if kernels::simd_available() {
            // SAFETY: the CPU has AVX2 and FMA
            return unsafe { self.mix_avx2(layer, xz, conv, ssm, s) };
        }
        self.mix_body::<false>(layer, xz, conv, ssm, s)
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn mix_avx2(
        &self,
        layer: &Layer,
        xz: &[f32],
        conv: &mut [f32],
        ssm: &mut [f32],
        s: &mut ScratchOne<'_>,
    ) {
        self.mix_body::<true>(layer, xz, conv, ssm, s)
    }

    /// The body of [`Mamba::mix`]; `SIMD`: compiled for AVX2 (so its reductions may use
    /// AVX2 instructions, in the order of their portable twins).
    #[inline(always)]
    fn mix_body<const SIMD: bool>(
        &self,
        layer: &Layer,
        xz: &[f32],
        conv: &mut [f32],
        ssm: &mut [f32],
        s: &mut ScratchOne<'_>,
    ) {
        let (di, k, n, r) = (self.di, self.k, self.n, self.r);
        let (x, z) = xz.split_at(di);
        if k == PAPER_CONV {
            conv_fixed::<{ PAPER_CONV - 1 }>(layer, &x[..di], conv, s.u);
        } else {
            conv_any(k, layer, &x[..di], conv, s.u);
        }
        for u in s.u.iter_mut() {
            *u = silu(*u);
        }
        layer.x_w.matvec(s.u, s.dbc);
        let (dt_in, bc) = s.dbc.split_at(r);
        let (b, cm) = bc.split_at(n);
        layer.dt_w.matvec(dt_in, s.delta);
        for (dl, bias) in s.delta.iter_mut().zip(&layer.dt_b) {
            *dl = softplus(*dl + bias);
        }
        if n == STATE {
            scan16::<SIMD>(layer, ssm, (b, cm), (s.delta, s.u, s.y));
        } else {
            scan_any(n, layer, ssm, (b, cm), (s.delta, s.u, s.y));
        }
        for (y, zc) in s.y.iter_mut().zip(z) {
            *y *= silu(*zc);
        }
    }

    /// Residual and LayerNorm: `h <- LN(h + out)`.
    fn residual(layer: &Layer, h: &mut [f32], out: &[f32]) {
        for (v, o) in h.iter_mut().zip(out) {
            *v += o;
        }
        layer_norm(h, &layer.ln_w, &layer.ln_b, LN_EPS);
    }

    /// Advances one vehicle by one raw input row; the NIG parameters at this sample.
    pub fn step(&self, state: &mut MambaState, input: &[f32]) -> [f32; 8] {
        STEP_SCRATCH.with_borrow_mut(|buf| {
            let (d, di) = (self.d, self.di);
            buf.clear();
            buf.resize(2 * d + 5 * di + self.r + 2 * self.n, 0.0);
            let (h, rest) = buf.split_at_mut(d);
            let (xz, rest) = rest.split_at_mut(2 * di);
            let (u, rest) = rest.split_at_mut(di);
            let (delta, rest) = rest.split_at_mut(di);
            let (y, rest) = rest.split_at_mut(di);
            let (out, dbc) = rest.split_at_mut(d);
            self.embed(input, h);
            let (cw, sw) = (di * (self.k - 1), di * self.n);
            for (l, layer) in self.layers.iter().enumerate() {
                layer.in_w.matvec(h, xz);
                let mut one = ScratchOne {
                    u: &mut *u,
                    delta: &mut *delta,
                    dbc: &mut *dbc,
                    y: &mut *y,
                };
                self.mix(
                    layer,
                    xz,
                    &mut state.conv[l * cw..(l + 1) * cw],
                    &mut state.ssm[l * sw..(l + 1) * sw],
                    &mut one,
                );
                layer.out_w.matvec(y, out);
                Self::residual(layer, h, out);
            }
            self.head(h)
        })
    }

    /// Advances many vehicles by one sample each (`inputs` holds one raw row per state),
    /// with the same arithmetic as [`Mamba::step`]; each weight row is read once.
    pub fn step_batch(&self, states: &mut [&mut MambaState], inputs: &[f32]) -> Vec<[f32; 8]> {
        let batch = states.len();
        let (d, di) = (self.d, self.di);
        let mut h = vec![0.0; batch * d];
        for (b, row) in inputs.chunks_exact(self.m).take(batch).enumerate() {
            self.embed(row, &mut h[b * d..(b + 1) * d]);
        }
        let mut sc = self.scratch(batch);
        let (cw, sw) = (di * (self.k - 1), di * self.n);
        let mut u = vec![0.0; di];
        let mut dbc = vec![0.0; self.r + 2 * self.n];
        let mut delta = vec![0.0; di];
        for (l, layer) in self.layers.iter().enumerate() {
            layer.in_w.matvec_batch(&h, &mut sc.xz);
            for (b, state) in states.iter_mut().enumerate() {
                let mut one = ScratchOne {
                    u: &mut u,
                    delta: &mut delta,
                    dbc: &mut dbc,
                    y: &mut sc.y[b * di..(b + 1) * di],
                };
                self.mix(
                    layer,
                    &sc.xz[b * 2 * di..(b + 1) * 2 * di],
                    &mut state.conv[l * cw..(l + 1) * cw],
                    &mut state.ssm[l * sw..(l + 1) * sw],
                    &mut one,
                );
            }
            layer.out_w.matvec_batch(&sc.y, &mut sc.out);
            for b in 0..batch {
                Self::residual(
                    layer,
                    &mut h[b * d..(b + 1) * d],
                    &sc.out[b * d..(b + 1) * d],
                );
            }
        }
        h.chunks_exact(d).map(|row| self.head(row)).collect()
    }

    /// Sequence-to-one over a window of raw rows (`[L, m]`, oldest first) from zero
    /// state, computed layer by layer over the whole window as in training.
    pub fn window(&self, rows: &[f32]) -> [f32; 8] {
        let (d, di, l_len) = (self.d, self.di, rows.len() / self.m);
        if l_len == 0 {
            return self.head(&vec![0.0; d]);
        }
        let mut h = vec![0.0; l_len * d];
        for (t, row) in rows.chunks_exact(self.m).enumerate() {
            self.embed(row, &mut h[t * d..(t + 1) * d]);
        }
        let mut xz = vec![0.0; l_len * 2 * di];
        let mut ys = vec![0.0; l_len * di];
        let mut out = vec![0.0; l_len * d];
        let mut u = vec![0.0; di];
        let mut dbc = vec![0.0; self.r + 2 * self.n];
        let mut delta = vec![0.0; di];
        for layer in &self.layers {
            // the projections batched over the window; only conv and scan run in time order
            layer.in_w.matvec_batch(&h, &mut xz);
            let mut conv = vec![0.0; di * (self.k - 1)];
            let mut ssm = vec![0.0; di * self.n];
            for t in 0..l_len {
                let mut one = ScratchOne {
                    u: &mut u,
                    delta: &mut delta,
                    dbc: &mut dbc,
                    y: &mut ys[t * di..(t + 1) * di],
                };
                self.mix(
                    layer,
                    &xz[t * 2 * di..(t + 1) * 2 * di],
                    &mut conv,
                    &mut ssm,
                    &mut one,
                );
            }
            layer.out_w.matvec_batch(&ys, &mut out);
            for t in 0..l_len {
                Self::residual(layer, &mut h[t * d..(t + 1) * d], &out[t * d..(t + 1) * d]);
            }
        }
        self.head(&h[(l_len - 1) * d..])
    }
}

/// The convolution width of the paper (and of every bundle so far), which
/// [`conv_fixed`] unrolls.
const PAPER_CONV: usize = 4;

/// The causal depthwise convolution of one sample for any width `k`: per channel `c`,
/// `u = b + Σ_j w_j st_j + w_{k-1} x`, then the state shifted by one (`st` holds the
/// last `k - 1` inputs, oldest first).
fn conv_any(k: usize, layer: &Layer, x: &[f32], conv: &mut [f32], u: &mut [f32]) {
    for (c, uc) in u.iter_mut().enumerate().take(x.len()) {
        let w = &layer.conv_w[c * k..(c + 1) * k];
        let st = &mut conv[c * (k - 1)..(c + 1) * (k - 1)];
        let mut acc = layer.conv_b[c];
        for j in 0..k - 1 {
            acc += w[j] * st[j];
        }
        acc += w[k - 1] * x[c];
        for j in 1..k - 1 {
            st[j - 1] = st[j];
        }
        st[k - 2] = x[c];
        *uc = acc;
    }
}

/// [`conv_any`] for a width known when compiled (`H = k - 1` taps of state): the same
/// operations in the same order, unrolled, so that the channels overlap in the CPU
/// instead of each waiting on a loop of three.
#[inline(always)]
fn conv_fixed<const H: usize>(layer: &Layer, x: &[f32], conv: &mut [f32], u: &mut [f32]) {
    let (states, _) = conv.as_chunks_mut::<H>();
    let weights = layer.conv_w.chunks_exact(H + 1);
    for ((((st, w), uc), xc), b) in states
        .iter_mut()
        .zip(weights)
        .zip(u.iter_mut())
        .zip(x)
        .zip(&layer.conv_b)
    {
        let mut acc = *b;
        for j in 0..H {
            acc += w[j] * st[j];
        }
        acc += w[H] * xc;
        st.copy_within(1.., 0);
        st[H - 1] = *xc;
        *uc = acc;
    }
}

/// The selective scan of one sample for any state size `n`: per channel `c`,
/// `h <- exp(delta A) h + delta u B`, then `y = C . h + D u`.
fn scan_any(
    n: usize,
    layer: &Layer,
    ssm: &mut [f32],
    (b, cm): (&[f32], &[f32]),
    (delta, u, y): (&[f32], &[f32], &mut [f32]),
) {
    for (c, yc) in y.iter_mut().enumerate().take(ssm.len() / n.max(1)) {
        let (a, h) = (&layer.a[c * n..(c + 1) * n], &mut ssm[c * n..(c + 1) * n]);
        update(h, a, b, delta[c], delta[c] * u[c]);
        *yc = portable::dot(cm, h) + layer.d_skip[c] * u[c];
    }
}

/// One channel's state update, `h <- exp(delta a) h + du b`: no reduction, so that it
/// vectorizes (exp included).
#[inline(always)]
fn update(h: &mut [f32], a: &[f32], b: &[f32], delta: f32, du: f32) {
    for j in 0..h.len() {
        h[j] = exp(delta * a[j]).mul_add(h[j], du * b[j]);
    }
}

/// The largest size (`d_model`, `d_state`, ..., `n_layers`) a bundle may say: far
/// beyond any model a vehicle's step could run in time, and small enough that no
/// product of two of them overflows.
const MAX_SIZE: usize = 1 << 16;

/// The state size of the paper (and of every bundle so far), which [`scan16`] unrolls.
const STATE: usize = 16;

/// [`scan_any`] for `n = 16`, eight channels at a time: each channel's `C . h` as
/// eight pair sums `c[i] h[i] + c[i + 8] h[i + 8]`, then the eight channels' pair sums
/// reduced together ([`kernels::sum_rows8`]), which with AVX2 transposes as it adds
/// instead of reducing every channel across its own register.
#[inline(always)]
fn scan16<const SIMD: bool>(
    layer: &Layer,
    ssm: &mut [f32],
    (b, cm): (&[f32], &[f32]),
    (delta, u, y): (&[f32], &[f32], &mut [f32]),
) {
    const HALF: usize = STATE / 2;
    let (Ok(b), Ok(cm)) = (<&[f32; STATE]>::try_from(b), <&[f32; STATE]>::try_from(cm)) else {
        return;
    };
    let (a_rows, _) = layer.a.as_chunks::<STATE>();
    let (h_rows, _) = ssm.as_chunks_mut::<STATE>();
    let channels = y.len().min(h_rows.len()).min(a_rows.len());
    let mut pairs = [[0.0f32; HALF]; HALF];
    let mut c0 = 0;
    while c0 < channels {
        let block = (channels - c0).min(HALF);
        for (k, p) in pairs.iter_mut().enumerate().take(block) {
            let c = c0 + k;
            let h = &mut h_rows[c];
            update(h, &a_rows[c], b, delta[c], delta[c] * u[c]);
            for i in 0..HALF {
                p[i] = cm[i].mul_add(h[i], cm[i + HALF] * h[i + HALF]);
            }
        }
        let sums = if SIMD {
            kernels::sum_rows8_simd(&pairs)
        } else {
            kernels::sum_rows8(&pairs)
        };
        for (k, sum) in sums.iter().enumerate().take(block) {
            let c = c0 + k;
            y[c] = layer.d_skip[c].mul_add(u[c], *sum);
        }
        c0 += block;
    }
}

/// The per-sample scratch of [`Mamba::mix`].
struct ScratchOne<'a> {
    u: &'a mut [f32],
    delta: &'a mut [f32],
    dbc: &'a mut [f32],
    y: &'a mut [f32],
}

#[cfg(test)]
mod tests {
    use std::borrow::Cow;
    use std::collections::BTreeMap;

    use half::f16;
    use safetensors::tensor::TensorView;

    use super::*;

    /// The embedded bundle with every matrix rounded to f16, stored once as f16 and
    /// once as the same values in f32.
    fn rounded_pair() -> (Bundle, Bundle) {
        let bundle = Bundle::embedded();
        let bytes = bundle.weights.as_deref().expect("weights");
        let st = SafeTensors::deserialize(bytes).expect("safetensors");
        let (mut as_f16, mut as_f32) = (BTreeMap::new(), BTreeMap::new());
        for (name, view) in st.tensors() {
            let values: Vec<f32> = view
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            let shape = view.shape().to_vec();
            if shape.len() == 2 && name.ends_with("weight") {
                let half: Vec<f16> = values.iter().map(|v| f16::from_f32(*v)).collect();
                let h: Vec<u8> = half.iter().flat_map(|v| v.to_le_bytes()).collect();
                let f: Vec<u8> = half.iter().flat_map(|v| v.to_f32().to_le_bytes()).collect();
                as_f16.insert(name.clone(), (Dtype::F16, shape.clone(), h));
                as_f32.insert(name, (Dtype::F32, shape, f));
            } else {
                as_f16.insert(
                    name.clone(),
                    (Dtype::F32, shape.clone(), view.data().to_vec()),
                );
                as_f32.insert(name, (Dtype::F32, shape, view.data().to_vec()));
            }
        }
        let write = |tensors: &BTreeMap<String, (Dtype, Vec<usize>, Vec<u8>)>| {
            let views: Vec<(String, TensorView<'_>)> = tensors
                .iter()
                .map(|(n, (d, s, b))| (n.clone(), TensorView::new(*d, s.clone(), b).expect("view")))
                .collect();
            let mut b = bundle.clone();
            b.weights = Some(Cow::Owned(
                safetensors::serialize(views, None).expect("serialize"),
            ));
            b
        };
        (write(&as_f16), write(&as_f32))
    }

    #[test]
    fn f16_weights_give_the_bits_of_their_f32_values_at_half_the_bytes() {
        let (h, f) = rounded_pair();
        let (h, f) = (
            Mamba::from_bundle(&h).expect("f16"),
            Mamba::from_bundle(&f).expect("f32"),
        );
        #[cfg(target_arch = "x86_64")]
        if kernels::simd_available() && std::arch::is_x86_feature_detected!("f16c") {
            assert_eq!(2 * h.matrix_bytes(), f.matrix_bytes());
        }
        let rows: Vec<f32> = (0..250 * h.inputs())
            .map(|i| 5.0 + 3.0 * (i as f32 * 0.37).sin())
            .collect();
        assert_eq!(h.window(&rows), f.window(&rows));
        let (mut sh, mut sf) = (h.state(), f.state());
        for row in rows.chunks_exact(h.inputs()).take(50) {
            assert_eq!(h.step(&mut sh, row), f.step(&mut sf, row));
        }
        assert_eq!(sh, sf);
    }

    /// The embedded bundle with layer 0's in-projection as int8 with row scales `scale`
    /// (`i8`), and the same values in f32.
    fn int8_pair(scale: f32) -> (Bundle, Bundle) {
        let bundle = Bundle::embedded();
        let st = SafeTensors::deserialize(bundle.weights.as_deref().expect("weights"))
            .expect("safetensors");
        let name = "layers.0.mixer.in_proj.weight";
        let view = st.tensor(name).expect("in_proj");
        let (rows, cols) = (view.shape()[0], view.shape()[1]);
        let q: Vec<i8> = (0..rows * cols)
            .map(|i| ((i * 37 % 255) as i32 - 127) as i8)
            .collect();
        let q_bytes: Vec<u8> = q.iter().map(|v| v.to_le_bytes()[0]).collect();
        let scales: Vec<u8> = (0..rows).flat_map(|_| scale.to_le_bytes()).collect();
        let deq: Vec<u8> = q
            .iter()
            .flat_map(|v| (f32::from(*v) * scale).to_le_bytes())
            .collect();
        let build = |int8: bool| {
            let mut views: Vec<(String, TensorView<'_>)> = st
                .tensors()
                .into_iter()
                .filter(|(n, _)| n != name)
                .collect();
            if int8 {
                views.push((
                    name.into(),
                    TensorView::new(Dtype::I8, vec![rows, cols], &q_bytes).expect("q"),
                ));
                views.push((
                    format!("{name}_scale"),
                    TensorView::new(Dtype::F32, vec![rows], &scales).expect("scale"),
                ));
            } else {
                views.push((
                    name.into(),
                    TensorView::new(Dtype::F32, vec![rows, cols], &deq).expect("w"),
                ));
            }
            let mut b = bundle.clone();
            b.weights = Some(Cow::Owned(
                safetensors::serialize(views, None).expect("serialize"),
            ));
            b
        };
        (build(true), build(false))
    }

    #[test]
    fn int8_matrices_compute_their_f32_values_with_power_of_two_scales() {
        let (q, f) = int8_pair(2f32.powi(-9));
        let (q, f) = (
            Mamba::from_bundle(&q).expect("int8"),
            Mamba::from_bundle(&f).expect("f32"),
        );
        assert!(q.matrix_bytes() < f.matrix_bytes());
        let rows: Vec<f32> = (0..250 * q.inputs())
            .map(|i| 5.0 + 3.0 * (i as f32 * 0.37).sin())
            .collect();
        let (a, b) = (q.window(&rows), f.window(&rows));
        for (x, y) in a.iter().zip(&b) {
            assert!(
                (x - y).abs() <= 1e-5 * y.abs().max(1.0),
                "{a:?} against {b:?}"
            );
        }
        let mut state = q.state();
        let streamed = rows
            .chunks_exact(q.inputs())
            .map(|row| q.step(&mut state, row))
            .last();
        let streamed = streamed.expect("250 rows");
        // the window batches the same steps' projections, row by row the same operations
        assert_eq!(streamed, a, "stream and window: the same bits");
        let (bad, _) = int8_pair(0.003);
        let e = Mamba::from_bundle(&bad).expect_err("refused").to_string();
        assert!(
            e.contains("in_proj.weight_scale") && e.contains("power of two"),
            "{e}"
        );
    }

    #[test]
    fn the_unrolled_convolution_gives_the_bits_of_the_general_one() {
        let m = Mamba::from_bundle(&Bundle::embedded()).expect("weights");
        assert_eq!(m.k, PAPER_CONV);
        let layer = &m.layers[0];
        let wave =
            |k: usize, f: f32| -> Vec<f32> { (0..k).map(|i| (i as f32 * f).sin()).collect() };
        let st0 = wave(m.di * (m.k - 1), 0.37);
        let (mut st1, mut st2) = (st0.clone(), st0);
        let (mut u1, mut u2) = (vec![0.0; m.di], vec![0.0; m.di]);
        for step in 0..5 {
            let x = wave(m.di, 0.1 + 0.05 * step as f32);
            conv_any(m.k, layer, &x, &mut st1, &mut u1);
            conv_fixed::<{ PAPER_CONV - 1 }>(layer, &x, &mut st2, &mut u2);
            assert_eq!((&u1, &st1), (&u2, &st2), "step {step}");
        }
    }

    #[test]
    fn the_blocked_scan_matches_the_general_one_and_its_portable_twin() {
        let m = Mamba::from_bundle(&Bundle::embedded()).expect("weights");
        assert_eq!(m.n, STATE);
        let layer = &m.layers[0];
        // a channel count that leaves a partial block of eight
        let di = m.di - 3;
        let wave =
            |k: usize, f: f32| -> Vec<f32> { (0..k).map(|i| (i as f32 * f).sin()).collect() };
        let (b, cm) = (wave(STATE, 0.7), wave(STATE, 1.3));
        let delta: Vec<f32> = wave(di, 0.11).iter().map(|v| 0.05 + 0.04 * v).collect();
        let u = wave(di, 0.23);
        let h0 = wave(di * STATE, 0.017);
        let (mut h1, mut h2, mut h3) = (h0.clone(), h0.clone(), h0);
        let (mut y1, mut y2, mut y3) = (vec![0.0; di], vec![0.0; di], vec![0.0; di]);
        for _ in 0..3 {
            scan16::<false>(layer, &mut h1, (&b, &cm), (&delta, &u, &mut y1));
            scan_any(STATE, layer, &mut h2, (&b, &cm), (&delta, &u, &mut y2));
            #[cfg(target_arch = "x86_64")]
            if kernels::simd_available() {
                // SAFETY: the CPU has AVX2 and FMA
                unsafe { scan16_avx2(layer, &mut h3, (&b, &cm), (&delta, &u, &mut y3)) };
            }
        }
        assert_eq!(h1, h2, "the same state update");
        // y = C . h + D u, 17 products summed in another order: each within
        // gamma_17 sum |terms| of the exact sum (Higham, section 3.1), so twice that apart
        let roundoff = f64::from(f32::EPSILON) / 2.0;
        let gamma = 17.0 * roundoff / (1.0 - 17.0 * roundoff);
        for (c, (p, q)) in y1.iter().zip(&y2).enumerate() {
            let h = &h2[c * STATE..(c + 1) * STATE];
            let terms: f64 = cm
                .iter()
                .zip(h)
                .map(|(a, b)| (f64::from(*a) * f64::from(*b)).abs())
                .sum::<f64>()
                + (f64::from(layer.d_skip[c]) * f64::from(u[c])).abs();
            assert!(
                f64::from((p - q).abs()) <= 2.0 * gamma * terms,
                "channel {c}: {p} against {q}"
            );
        }
        #[cfg(target_arch = "x86_64")]
        if kernels::simd_available() {
            assert_eq!((h3, y3), (h1, y1), "AVX2 and portable: the same bits");
        }
    }

    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn scan16_avx2(
        layer: &Layer,
        ssm: &mut [f32],
        bc: (&[f32], &[f32]),
        duy: (&[f32], &[f32], &mut [f32]),
    ) {
        scan16::<true>(layer, ssm, bc, duy);
    }

    #[test]
    fn sizes_and_spreads_a_file_gets_wrong_are_refused_by_name() {
        // a model.json's size: refused before anything is allocated for it
        let mut b = Bundle::embedded();
        b.meta.hyper.n_layers = 1 << 60;
        let e = Mamba::from_bundle(&b)
            .expect_err("too many layers")
            .to_string();
        assert!(e.contains("hyper.n_layers"), "{e}");
        let mut b = Bundle::embedded();
        b.meta.hyper.d_inner = Some(usize::MAX / 2 + 1);
        let e = Mamba::from_bundle(&b).expect_err("too wide").to_string();
        assert!(e.contains("hyper.d_inner"), "{e}");
        // an input spread of zero, which every input is divided by
        let bundle = Bundle::embedded();
        let st = SafeTensors::deserialize(bundle.weights.as_deref().expect("weights"))
            .expect("safetensors");
        let mut std: Vec<f32> = st
            .tensor("norm_std")
            .expect("norm_std")
            .data()
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect();
        std[0] = 0.0;
        let bytes: Vec<u8> = std.iter().flat_map(|v| v.to_le_bytes()).collect();
        let mut tensors: Vec<(String, TensorView<'_>)> = st.tensors();
        for (name, view) in tensors.iter_mut() {
            if name == "norm_std" {
                *view = TensorView::new(Dtype::F32, vec![std.len()], &bytes).expect("view");
            }
        }
        let mut b = bundle.clone();
        b.weights = Some(Cow::Owned(
            safetensors::serialize(tensors, None).expect("serialize"),
        ));
        let e = Mamba::from_bundle(&b).expect_err("zero spread").to_string();
        assert!(e.contains("norm_std"), "{e}");
    }

    #[test]
    fn other_dtypes_are_refused_with_the_tensor_named() {
        let bundle = Bundle::embedded();
        let st = SafeTensors::deserialize(bundle.weights.as_deref().expect("weights"))
            .expect("safetensors");
        let mut tensors: Vec<(String, TensorView<'_>)> = st.tensors();
        let data = vec![0u8; 8 * 8];
        for (name, view) in tensors.iter_mut() {
            if name == "head.bias" {
                *view = TensorView::new(Dtype::F64, vec![8], &data).expect("view");
            }
        }
        let mut b = bundle.clone();
        b.weights = Some(Cow::Owned(
            safetensors::serialize(tensors, None).expect("serialize"),
        ));
        let e = Mamba::from_bundle(&b).expect_err("f64 refused").to_string();
        assert!(e.contains("head.bias") && e.contains("F64"), "{e}");
    }
}
