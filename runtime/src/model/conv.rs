//! The backbone's convolutions, statedrive's own: a chain of unpadded 2-D
//! convolutions (each with its bias and an optional ELU) from an NCHW input
//! to an NCHW output, computed in NHWC inside.
//!
//! Owns the arithmetic and its memory plan, nothing of tract:
//! [`ConvChain`] holds the packed weights (built once, at plan time),
//! [`ChainScratch`] the buffers a run writes (allocated once per session),
//! and [`ConvChain::run`] computes a frame into them without allocating.
//!
//! The method: a direct convolution as register-blocked outer products.
//! Activations are NHWC, so for one output pixel and one kernel row the
//! inputs it reads (every kernel column, every input channel) are one
//! contiguous run of `kw · C` floats; the weights of a block of output
//! channels are packed per kernel row as `[kw · C][block]`, so a
//! micro-kernel of R pixels by V vectors of 8 output channels does R · V
//! fused multiply-adds per step: one weight vector load per V, one
//! broadcast per pixel. Output channels are split into blocks, and kernel
//! rows into passes, so that the weights one pass reads (about 24 KiB) stay
//! in L1; the partial sums of a pass live in an accumulator buffer between
//! passes. A layer's channel count that is not a multiple of 8 is padded
//! with zero weights in the accumulator only: the activations a layer hands
//! the next keep their exact width. Lanes: AVX2+FMA (8 wide) on x86_64 when
//! CPUID has them, NEON (two 4-wide registers per 8 channels) on aarch64,
//! and plain Rust (the same order of sums, unfused) everywhere else.
//!
//! Why by hand: tract 0.23 runs these convolutions through its lazy im2col
//! and a general matrix product, 1.4× onnxruntime's time on the widest one
//! (conv 2, 24 → 36 channels, 5 × 5, stride 2); no crate offers a direct
//! convolution on plain slices with x86 and NEON paths.
//!
//! Never allocates in [`ConvChain::run`], never panics (sizes are checked
//! once per call against the chain's, then every pointer offset stays in
//! the buffers those sizes describe), reads no clock, does no I/O.
//! Non-finite inputs give non-finite outputs, as any convolution does.

#![allow(unsafe_code)]

use crate::model::kernels::{self, Isa};

/// Weights that one pass of the micro-kernel reads, at most (bytes): a
/// comfortable share of a 32 KiB L1 data cache, the rest for the inputs.
const PANEL_BYTES: usize = 24 * 1024;
/// Vectors of 8 output channels a micro-kernel holds, at most.
const MAX_V: usize = 6;
/// Accumulator registers a micro-kernel holds (R · V), at most: 12 of the
/// 16 AVX2 registers, the rest for the weights and a broadcast.
const MAX_ACC: usize = 12;

/// Why a chain cannot be built or run.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ConvError {
    /// A layer's sizes do not fit together or are empty.
    Shape(String),
    /// A buffer handed to `run` is not the chain's size.
    Buffer(String),
}

impl std::fmt::Display for ConvError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            ConvError::Shape(s) => write!(f, "convolution chain: {s}"),
            ConvError::Buffer(s) => write!(f, "convolution chain: {s}"),
        }
    }
}

impl std::error::Error for ConvError {}

/// One convolution as the model holds it: OIHW weights, a bias per output
/// channel, a stride (the same both ways), no padding, no dilation, one
/// group, and optionally ELU with this α after it.
#[derive(Debug, Clone)]
pub struct ConvSpec {
    /// `[c_out, c_in, kh, kw]`, row-major.
    pub weight: Vec<f32>,
    /// `c_out` values.
    pub bias: Vec<f32>,
    /// Output channels.
    pub c_out: usize,
    /// Input channels.
    pub c_in: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride along both axes.
    pub stride: usize,
    /// ELU's α when an ELU follows.
    pub elu: Option<f32>,
}

/// A layer, packed for the micro-kernel.
#[derive(Debug, Clone, PartialEq)]
struct Layer {
    c_in: usize,
    c_out: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    elu: Option<f32>,
    in_h: usize,
    in_w: usize,
    out_h: usize,
    out_w: usize,
    /// Vectors of 8 output channels per block.
    v: usize,
    /// Blocks of `8 · v` output channels.
    blocks: usize,
    /// Pixels per micro-kernel tile.
    r: usize,
    /// Kernel rows per pass.
    rows_per_pass: usize,
    /// `[block][ky][kw · c_in][8 · v]`, zero in the padded channels.
    panels: Vec<f32>,
    /// `blocks · 8 · v` values, zero in the padded channels.
    bias: Vec<f32>,
}

impl Layer {
    fn c_pad(&self) -> usize {
        self.blocks * self.v * 8
    }
}

/// A chain of convolutions from an NCHW input of fixed size, packed.
#[derive(Debug, Clone, PartialEq)]
pub struct ConvChain {
    layers: Vec<Layer>,
}

/// The buffers one run writes: two NHWC activations and the accumulator.
#[derive(Debug, Clone, Default)]
pub struct ChainScratch {
    a: Vec<f32>,
    b: Vec<f32>,
    acc: Vec<f32>,
}

impl ConvChain {
    /// Pack `specs` for an input of `c × h × w` (batch 1).
    pub fn new(specs: &[ConvSpec], c: usize, h: usize, w: usize) -> Result<ConvChain, ConvError> {
        if specs.is_empty() {
            return Err(ConvError::Shape("no layers".into()));
        }
        let (mut c, mut h, mut w) = (c, h, w);
        let mut layers = Vec::with_capacity(specs.len());
        for (i, s) in specs.iter().enumerate() {
            let bad = |m: String| ConvError::Shape(format!("layer {i}: {m}"));
            if s.c_in != c {
                return Err(bad(format!("takes {} channels, its input has {c}", s.c_in)));
            }
            if s.c_out == 0 || s.kh == 0 || s.kw == 0 || s.stride == 0 {
                return Err(bad("a size is zero".into()));
            }
            if s.kh > h || s.kw > w {
                return Err(bad(format!(
                    "kernel {}×{} larger than its input {h}×{w}",
                    s.kh, s.kw
                )));
            }
            if s.weight.len() != s.c_out * s.c_in * s.kh * s.kw || s.bias.len() != s.c_out {
                return Err(bad(format!(
                    "{} weights and {} biases for [{}, {}, {}, {}]",
                    s.weight.len(),
                    s.bias.len(),
                    s.c_out,
                    s.c_in,
                    s.kh,
                    s.kw
                )));
            }
            let out_h = (h - s.kh) / s.stride + 1;
            let out_w = (w - s.kw) / s.stride + 1;
            let layer = pack(s, h, w, out_h, out_w);
            layers.push(layer);
            (c, h, w) = (s.c_out, out_h, out_w);
        }
        Ok(ConvChain { layers })
    }

    /// The input's `[c, h, w]`.
    pub fn input_shape(&self) -> [usize; 3] {
        let l = &self.layers[0];
        [l.c_in, l.in_h, l.in_w]
    }

    /// The output's `[c, h, w]`.
    pub fn output_shape(&self) -> [usize; 3] {
        let l = &self.layers[self.layers.len() - 1];
        [l.c_out, l.out_h, l.out_w]
    }

    /// Multiply-adds per run.
    pub fn macs(&self) -> u64 {
        self.layers
            .iter()
            .map(|l| (l.out_h * l.out_w * l.c_out * l.c_in * l.kh * l.kw) as u64)
            .sum()
    }

    /// The lengths of the two activation buffers and of the accumulator.
    fn buffer_sizes(&self) -> (usize, usize) {
        let act = self
            .layers
            .iter()
            .map(|l| (l.in_h * l.in_w * l.c_in).max(l.out_h * l.out_w * l.c_out))
            .max()
            .unwrap_or(0);
        let acc = self
            .layers
            .iter()
            .map(|l| l.out_h * l.out_w * l.c_pad())
            .max()
            .unwrap_or(0);
        (act, acc)
    }

    /// Buffers sized for this chain (start-up: allocates).
    pub fn scratch(&self) -> ChainScratch {
        let (act, acc) = self.buffer_sizes();
        ChainScratch {
            a: vec![0.0; act],
            b: vec![0.0; act],
            acc: vec![0.0; acc],
        }
    }

    /// A description per layer, for the plan's dump.
    pub fn describe(&self) -> String {
        self.layers
            .iter()
            .map(|l| {
                format!(
                    "{}→{} {}×{}/{}{} (tile {}×{}, {} block(s), {} row(s) a pass)",
                    l.c_in,
                    l.c_out,
                    l.kh,
                    l.kw,
                    l.stride,
                    if l.elu.is_some() { "+elu" } else { "" },
                    l.r,
                    l.v * 8,
                    l.blocks,
                    l.rows_per_pass
                )
            })
            .collect::<Vec<_>>()
            .join("; ")
    }

    /// Run the chain on `input` (NCHW, `input_shape`) into `output` (NCHW,
    /// `output_shape`), with `scratch` from [`ConvChain::scratch`].
    pub fn run(
        &self,
        isa: Isa,
        scratch: &mut ChainScratch,
        input: &[f32],
        output: &mut [f32],
    ) -> Result<(), ConvError> {
        let [c, h, w] = self.input_shape();
        let [oc, oh, ow] = self.output_shape();
        if input.len() != c * h * w {
            return Err(ConvError::Buffer(format!(
                "input of {} values, expected {c}×{h}×{w}",
                input.len()
            )));
        }
        if output.len() != oc * oh * ow {
            return Err(ConvError::Buffer(format!(
                "output of {} values, expected {oc}×{oh}×{ow}",
                output.len()
            )));
        }
        let (act, n_acc) = self.buffer_sizes();
        if scratch.a.len() < act || scratch.b.len() < act || scratch.acc.len() < n_acc {
            return Err(ConvError::Buffer("scratch not made for this chain".into()));
        }
        // NCHW → NHWC.
        nchw_to_nhwc(input, &mut scratch.a[..c * h * w], c, h * w);
        let ChainScratch { a, b, acc } = scratch;
        let (mut src, mut dst) = (a, b);
        for l in &self.layers {
            let n_in = l.in_h * l.in_w * l.c_in;
            let n_out = l.out_h * l.out_w * l.c_out;
            layer(isa, l, &src[..n_in], acc, &mut dst[..n_out]);
            std::mem::swap(&mut src, &mut dst);
        }
        // The last activations (NHWC, in `src` after the swap) → NCHW.
        let pixels = oh * ow;
        for (p, px) in src[..pixels * oc].chunks_exact(oc).enumerate() {
            for (ch, v) in px.iter().enumerate() {
                if let Some(o) = output.get_mut(ch * pixels + p) {
                    *o = *v;
                }
            }
        }
        Ok(())
    }
}

impl ConvChain {
    /// A linear layer `y[m] = x[m] · W (+ bias)` on `m` rows of `k`, as the
    /// chain computes it: a 1 × 1 convolution over a one-row image of `m`
    /// pixels with `k` channels, whose NHWC layouts are the row-major
    /// `[m, k]` and `[m, n]`. `weight` is `[k, n]`, row-major.
    pub fn linear(
        weight: &[f32],
        bias: Option<&[f32]>,
        m: usize,
        k: usize,
        n: usize,
    ) -> Result<ConvChain, ConvError> {
        if weight.len() != k * n || bias.is_some_and(|b| b.len() != n) {
            return Err(ConvError::Shape(format!(
                "a linear layer of {} weights for [{k}, {n}]",
                weight.len()
            )));
        }
        // OIHW [n, k, 1, 1] is W transposed.
        let mut oihw = vec![0.0f32; k * n];
        for (i, row) in weight.chunks_exact(n).enumerate() {
            for (o, w) in row.iter().enumerate() {
                if let Some(d) = oihw.get_mut(o * k + i) {
                    *d = *w;
                }
            }
        }
        let spec = ConvSpec {
            weight: oihw,
            bias: bias.map_or_else(|| vec![0.0; n], <[f32]>::to_vec),
            c_out: n,
            c_in: k,
            kh: 1,
            kw: 1,
            stride: 1,
            elu: None,
        };
        ConvChain::new(&[spec], k, 1, m)
    }

    /// A one-layer, one-pass chain (a [`ConvChain::linear`]) on NHWC data as
    /// it lies: `input` `[m, k]` → `output` `[m, n]`, plus `residual`
    /// (`[m, n]`) when given. No scratch, no allocation.
    pub fn run_rows(
        &self,
        isa: Isa,
        input: &[f32],
        residual: Option<&[f32]>,
        output: &mut [f32],
    ) -> Result<(), ConvError> {
        let [l] = self.layers.as_slice() else {
            return Err(ConvError::Shape("run_rows takes a one-layer chain".into()));
        };
        if l.rows_per_pass != l.kh {
            return Err(ConvError::Shape("run_rows takes a one-pass layer".into()));
        }
        let n_in = l.in_h * l.in_w * l.c_in;
        let n_out = l.out_h * l.out_w * l.c_out;
        if input.len() != n_in
            || output.len() != n_out
            || residual.is_some_and(|r| r.len() != n_out)
        {
            return Err(ConvError::Buffer(format!(
                "rows: input {} (expected {n_in}), output {} (expected {n_out})",
                input.len(),
                output.len()
            )));
        }
        layer(isa, l, input, &mut [], output);
        if let Some(r) = residual {
            for (o, r) in output.iter_mut().zip(r) {
                *o += *r;
            }
        }
        Ok(())
    }
}

/// One self-attention core on a `qkv` matrix: `tokens` rows of `3 · heads
/// · dim` (q, k, v, each head by head, as the exporter's `qkv` product
/// lays them), into `[tokens, heads, dim]`: per head `softmax(scale · q
/// kᵀ) v`, rows of the softmax over the tokens. Its products run on the
/// convolution's micro-kernel; kᵀ and v are packed per head into
/// [`AttentionScratch`] (start-up: allocated once).
#[derive(Debug, Clone, PartialEq)]
pub struct Attention {
    /// Rows (tokens).
    pub tokens: usize,
    /// Heads.
    pub heads: usize,
    /// Width of a head.
    pub dim: usize,
    /// The scores' factor (`dim^-1/2` in the model).
    pub scale: f32,
}

/// The packed operands and the scores of one head.
#[derive(Debug, Clone, Default)]
pub struct AttentionScratch {
    kt: Vec<f32>,
    v: Vec<f32>,
    scores: Vec<f32>,
}

/// Blocks of output columns for a product of `n` columns: (vectors a
/// block, blocks).
fn col_blocks(n: usize) -> (usize, usize) {
    let vectors = n.div_ceil(8);
    let v = if vectors <= MAX_V {
        vectors
    } else if !vectors.is_multiple_of(4) && vectors.is_multiple_of(5) {
        5
    } else {
        4
    };
    let v = vectors.div_ceil(vectors.div_ceil(v));
    (v, vectors.div_ceil(v))
}

impl Attention {
    /// Buffers for this shape.
    pub fn scratch(&self) -> AttentionScratch {
        let (t, d) = (self.tokens, self.dim);
        let (kv, kb) = col_blocks(t);
        let (vv, vb) = col_blocks(d);
        AttentionScratch {
            kt: vec![0.0; kb * kv * 8 * d],
            v: vec![0.0; vb * vv * 8 * t],
            scores: vec![0.0; t * t],
        }
    }

    /// `qkv` `[tokens, 3 · heads · dim]` → `out` `[tokens, heads · dim]`.
    pub fn run(
        &self,
        isa: Isa,
        scratch: &mut AttentionScratch,
        qkv: &[f32],
        out: &mut [f32],
    ) -> Result<(), ConvError> {
        let (t, h, d) = (self.tokens, self.heads, self.dim);
        let (kv, kb) = col_blocks(t);
        let (vv, vb) = col_blocks(d);
        if t == 0 || h == 0 || d == 0 {
            return Err(ConvError::Shape("attention of an empty shape".into()));
        }
        if qkv.len() != t * 3 * h * d || out.len() != t * h * d {
            return Err(ConvError::Buffer(format!(
                "attention: qkv of {} values (expected {t}×{}), out of {} (expected {})",
                qkv.len(),
                3 * h * d,
                out.len(),
                t * h * d
            )));
        }
        if scratch.kt.len() < kb * kv * 8 * d
            || scratch.v.len() < vb * vv * 8 * t
            || scratch.scores.len() < t * t
        {
            return Err(ConvError::Buffer(
                "attention scratch not made for this shape".into(),
            ));
        }
        let row = 3 * h * d;
        for head in 0..h {
            // kᵀ packed, the scale folded in: [block][e][8·kv] (token
            // columns, zero past the last).
            let kc = kv * 8;
            for (m, qkv_row) in qkv.chunks_exact(row).enumerate() {
                let (blk, lane) = (m / kc, m % kc);
                let Some(k_row) = qkv_row.get((h + head) * d..(h + head + 1) * d) else {
                    continue;
                };
                let Some(dst) = scratch.kt.get_mut(blk * d * kc + lane..) else {
                    continue;
                };
                for (x, p) in k_row.iter().zip(dst.iter_mut().step_by(kc)) {
                    *p = *x * self.scale;
                }
            }
            // v packed: [block][m][8·vv], a row's block at a time.
            let vc = vv * 8;
            for (m, qkv_row) in qkv.chunks_exact(row).enumerate() {
                let Some(v_row) = qkv_row.get((2 * h + head) * d..(2 * h + head + 1) * d) else {
                    continue;
                };
                for (blk, chunk) in v_row.chunks(vc).enumerate() {
                    if let Some(dst) = scratch
                        .v
                        .get_mut((blk * t + m) * vc..(blk * t + m) * vc + chunk.len())
                    {
                        dst.copy_from_slice(chunk);
                    }
                }
            }
            let q = &qkv[head * d..];
            let AttentionScratch { kt, v, scores } = scratch;
            products(isa, q, row, d, t, kv, kb, kt, scores, t);
            kernels::softmax_rows(isa, &mut scores[..t * t], t);
            let dst = &mut out[head * d..];
            products(isa, scores, t, t, d, vv, vb, v, dst, h * d);
        }
        Ok(())
    }
}

/// `dst[r][c] = Σ_j a[r · a_stride + j] · B[j][c]` for `rows` rows of `k`
/// terms and `n` columns, B packed as `[block][k][8·v]`, `dst` rows
/// `dst_stride` apart. Sizes as [`Attention::run`] checked them.
#[allow(clippy::too_many_arguments)]
fn products(
    isa: Isa,
    a: &[f32],
    a_stride: usize,
    k: usize,
    n: usize,
    v: usize,
    blocks: usize,
    b: &[f32],
    dst: &mut [f32],
    dst_stride: usize,
) {
    let rows = a
        .len()
        .div_ceil(a_stride)
        .min(dst.len().div_ceil(dst_stride));
    match kernels::runnable(isa) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `runnable` gave Avx2Fma, so CPUID reports AVX2 and FMA;
        // sizes as the caller checked.
        Isa::Avx2Fma => unsafe {
            x86::products(a, a_stride, k, n, v, blocks, b, dst, dst_stride, rows)
        },
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        // SAFETY: NEON is baseline on this target; sizes as above.
        Isa::Neon => unsafe {
            neon::products(a, a_stride, k, n, v, blocks, b, dst, dst_stride, rows)
        },
        // SAFETY: sizes as above.
        _ => unsafe {
            products_with::<Plain>(a, a_stride, k, n, v, blocks, b, dst, dst_stride, rows)
        },
    }
}

/// Zeros for a tile's bias (at most `MAX_V` vectors).
static ZEROS: [f32; MAX_V * 8] = [0.0; MAX_V * 8];

/// # Safety
/// `a` holds `rows` rows of `k` at `a_stride`; `b` `blocks · k · 8v`; `dst`
/// `rows` rows of `n` at `dst_stride`.
#[inline(always)]
#[allow(clippy::too_many_arguments)]
unsafe fn products_with<S: Lanes8>(
    a: &[f32],
    a_stride: usize,
    k: usize,
    n: usize,
    v: usize,
    blocks: usize,
    b: &[f32],
    dst: &mut [f32],
    dst_stride: usize,
    rows: usize,
) {
    let cb = v * 8;
    let r_max = (MAX_ACC / v).max(1);
    let (a, dst) = (a.as_ptr(), dst.as_mut_ptr());
    for blk in 0..blocks {
        let lanes = n.saturating_sub(blk * cb).min(cb);
        let Some(panel) = b.get(blk * k * cb..) else {
            return;
        };
        let pass = Pass {
            row_stride: 0,
            rows: 1,
            k,
            pix: a_stride,
            panel: panel.as_ptr(),
            bias: ZEROS.as_ptr(),
            first: true,
            last: true,
            lanes,
            elu: None,
        };
        let mut r = 0;
        while r < rows {
            let m = r_max.min(rows - r);
            // SAFETY: rows r..r + m of `a` and `dst`, this block's columns.
            unsafe {
                let out = dst.add(r * dst_stride + blk * cb);
                let io = Io {
                    x: a.add(r * a_stride),
                    acc: out,
                    acc_pix: dst_stride,
                    dst: out,
                    dst_pix: dst_stride,
                };
                tile_dispatch::<S>(v, m, &pass, &io);
            }
            r += m;
        }
    }
}

fn nchw_to_nhwc(src: &[f32], dst: &mut [f32], c: usize, pixels: usize) {
    // Pixel-major: every plane read in order, every pixel written whole.
    for (p, px) in dst.chunks_exact_mut(c).take(pixels).enumerate() {
        for (ch, d) in px.iter_mut().enumerate() {
            if let Some(v) = src.get(ch * pixels + p) {
                *d = *v;
            }
        }
    }
}

/// The micro-kernel's shape and the pass size for one layer, and its packed weights.
fn pack(s: &ConvSpec, in_h: usize, in_w: usize, out_h: usize, out_w: usize) -> Layer {
    let k = s.kw * s.c_in;
    let vectors = s.c_out.div_ceil(8);
    // One block when the channels fit a micro-kernel; else blocks of 4 (or
    // 3) vectors, whose tiles (3 × 4 or 4 × 3) load the fewest values per
    // multiply-add; narrower while a one-row panel exceeds PANEL_BYTES.
    let mut v = if vectors <= MAX_V {
        vectors
    } else if !vectors.is_multiple_of(4) && vectors.is_multiple_of(3) {
        3
    } else {
        4
    };
    while v > 1 && k * v * 8 * 4 > PANEL_BYTES {
        v -= 1;
    }
    // As many blocks, as even as they can be (6 vectors: 3 + 3, not 4 + 2).
    let v = vectors.div_ceil(vectors.div_ceil(v));
    let blocks = vectors.div_ceil(v);
    let r = (MAX_ACC / v).clamp(1, out_w.max(1));
    let row_bytes = k * v * 8 * 4;
    let rows_per_pass = (PANEL_BYTES / row_bytes.max(1)).clamp(1, s.kh);
    let cb = v * 8;
    let mut panels = vec![0.0f32; blocks * s.kh * k * cb];
    for o in 0..s.c_out {
        let (blk, lane) = (o / cb, o % cb);
        for ci in 0..s.c_in {
            for ky in 0..s.kh {
                for kx in 0..s.kw {
                    let src = ((o * s.c_in + ci) * s.kh + ky) * s.kw + kx;
                    let j = kx * s.c_in + ci;
                    let dst = ((blk * s.kh + ky) * k + j) * cb + lane;
                    panels[dst] = s.weight[src];
                }
            }
        }
    }
    let mut bias = vec![0.0f32; blocks * cb];
    bias[..s.c_out].copy_from_slice(&s.bias);
    Layer {
        c_in: s.c_in,
        c_out: s.c_out,
        kh: s.kh,
        kw: s.kw,
        stride: s.stride,
        elu: s.elu,
        in_h,
        in_w,
        out_h,
        out_w,
        v,
        blocks,
        r,
        rows_per_pass,
        panels,
        bias,
    }
}

/// One layer: NHWC `src` → NHWC `dst` (exact width), bias and ELU
/// included; `acc` holds the partial sums between passes. The caller has
/// sized `src` and `dst` from `l`, and `acc` from the chain.
fn layer(isa: Isa, l: &Layer, src: &[f32], acc: &mut [f32], dst: &mut [f32]) {
    let passes = l.kh.div_ceil(l.rows_per_pass);
    if passes > 1 && acc.len() < l.out_h * l.out_w * l.c_pad() {
        return;
    }
    match kernels::runnable(isa) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: `runnable` gave Avx2Fma, so CPUID reports AVX2 and FMA; the
        // buffers are the layer's sizes (`ConvChain::run` checked them).
        Isa::Avx2Fma => unsafe { x86::layer(l, src, acc, dst) },
        #[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
        // SAFETY: NEON is baseline on this target; sizes as above.
        Isa::Neon => unsafe { neon::layer(l, src, acc, dst) },
        // SAFETY: sizes as above.
        _ => unsafe { layer_with::<Plain>(l, src, acc, dst) },
    }
}

/// Eight lanes of f32: one AVX2 register, two NEON ones, or a plain array.
trait Lanes8: Copy {
    unsafe fn load(p: *const f32) -> Self;
    unsafe fn store(self, p: *mut f32);
    unsafe fn splat(x: f32) -> Self;
    /// `self + a · b`.
    unsafe fn mul_add(self, a: Self, b: Self) -> Self;
    /// ELU, as [`kernels::elu`] computes it.
    unsafe fn elu(self, alpha: f32) -> Self;
    /// The first `n` lanes (at most 8) to `p`.
    #[inline(always)]
    unsafe fn store_first(self, p: *mut f32, n: usize) {
        let mut t = [0.0f32; 8];
        // SAFETY: `t` holds 8 floats; the caller passes `n` writable ones.
        unsafe {
            self.store(t.as_mut_ptr());
            std::ptr::copy_nonoverlapping(t.as_ptr(), p, n.min(8));
        }
    }
}

#[derive(Clone, Copy)]
struct Plain([f32; 8]);

impl Lanes8 for Plain {
    #[inline(always)]
    unsafe fn load(p: *const f32) -> Self {
        // SAFETY: the caller passes 8 readable floats.
        Plain(unsafe { std::ptr::read_unaligned(p as *const [f32; 8]) })
    }
    #[inline(always)]
    unsafe fn store(self, p: *mut f32) {
        // SAFETY: the caller passes 8 writable floats.
        unsafe { std::ptr::write_unaligned(p as *mut [f32; 8], self.0) }
    }
    #[inline(always)]
    unsafe fn splat(x: f32) -> Self {
        Plain([x; 8])
    }
    #[inline(always)]
    unsafe fn mul_add(self, a: Self, b: Self) -> Self {
        let mut o = self.0;
        for ((o, a), b) in o.iter_mut().zip(a.0).zip(b.0) {
            *o += a * b;
        }
        Plain(o)
    }
    #[inline(always)]
    unsafe fn elu(self, alpha: f32) -> Self {
        Plain(self.0.map(|x| kernels::elu_one(x, alpha)))
    }
}

/// Every pass of every block of one layer, with lanes `S`.
///
/// # Safety
/// `src` holds `in_h · in_w · c_in` values, `dst` `out_h · out_w · c_out`,
/// and `acc` `out_h · out_w · c_pad` when the layer takes more than one
/// pass (and `S` runs on this machine).
#[inline(always)]
unsafe fn layer_with<S: Lanes8>(l: &Layer, src: &[f32], acc: &mut [f32], dst: &mut [f32]) {
    let k = l.kw * l.c_in;
    let cb = l.v * 8;
    let c_pad = l.c_pad();
    let row_stride = l.in_w * l.c_in;
    let pix = l.stride * l.c_in;
    let src = src.as_ptr();
    let acc = acc.as_mut_ptr();
    let dst = dst.as_mut_ptr();
    for blk in 0..l.blocks {
        // The block's real channels (the last block may end in padding).
        let lanes = l.c_out.saturating_sub(blk * cb).min(cb);
        let Some(bias) = l.bias.get(blk * cb..) else {
            return;
        };
        let mut ky0 = 0;
        while ky0 < l.kh {
            let rows = l.rows_per_pass.min(l.kh - ky0);
            let (first, last) = (ky0 == 0, ky0 + rows == l.kh);
            // In range by construction (`pack`); a chain that broke it computes nothing.
            let Some(panel) = l.panels.get((blk * l.kh + ky0) * k * cb..) else {
                return;
            };
            let pass = Pass {
                row_stride,
                rows,
                k,
                pix,
                panel: panel.as_ptr(),
                bias: bias.as_ptr(),
                first,
                last,
                lanes,
                elu: l.elu,
            };
            for oy in 0..l.out_h {
                // SAFETY: the row oy · stride + ky0 + rows − 1 < in_h (unpadded
                // conv), so every read below is inside `src`.
                let row = unsafe { src.add((oy * l.stride + ky0) * row_stride) };
                let mut ox = 0;
                while ox < l.out_w {
                    let n = l.r.min(l.out_w - ox);
                    let px = oy * l.out_w + ox;
                    // SAFETY: pixels px..px + n, channels of this block: inside
                    // `acc` (padded) and `dst` (exact, `lanes` of them); their
                    // inputs inside `src`.
                    unsafe {
                        let io = Io {
                            x: row.add(ox * pix),
                            acc: acc.add(px * c_pad + blk * cb),
                            acc_pix: c_pad,
                            dst: dst.add(px * l.c_out + blk * cb),
                            dst_pix: l.c_out,
                        };
                        tile_dispatch::<S>(l.v, n, &pass, &io);
                    }
                    ox += n;
                }
            }
            ky0 += rows;
        }
    }
}

/// What every tile of one pass shares.
struct Pass {
    /// Floats from one input row to the next.
    row_stride: usize,
    /// Kernel rows in this pass.
    rows: usize,
    /// `kw · c_in`: the contiguous inputs of one pixel and kernel row.
    k: usize,
    /// Floats from one output pixel's inputs to the next's.
    pix: usize,
    /// This pass's weights, `[rows][k][8V]`.
    panel: *const f32,
    /// The block's bias, 8V values.
    bias: *const f32,
    /// Start from the bias (else from `acc`).
    first: bool,
    /// Finish into `dst`, ELU applied (else into `acc`).
    last: bool,
    /// Real channels of the block, of its 8V.
    lanes: usize,
    elu: Option<f32>,
}

/// One tile's pointers.
struct Io {
    x: *const f32,
    acc: *mut f32,
    acc_pix: usize,
    dst: *mut f32,
    dst_pix: usize,
}

/// The micro-kernel for `v` vectors and `n` pixels (each within its maximum).
#[inline(always)]
unsafe fn tile_dispatch<S: Lanes8>(v: usize, n: usize, pass: &Pass, io: &Io) {
    macro_rules! go {
        ($v:literal, $($r:literal),+) => {
            match n {
                $($r => unsafe { tile::<S, $r, $v>(pass, io) },)+
                _ => {}
            }
        };
    }
    match v {
        1 => go!(1, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12),
        2 => go!(2, 1, 2, 3, 4, 5, 6),
        3 => go!(3, 1, 2, 3, 4),
        4 => go!(4, 1, 2, 3),
        5 => go!(5, 1, 2),
        6 => go!(6, 1, 2),
        _ => {}
    }
}

/// R pixels × V vectors of 8 output channels: `acc += Σ_rows Σ_j x[r][j] · w[j]`.
///
/// # Safety
/// For each of `rows` kernel rows `ky`, pixel `r` reads `k` floats from
/// `x + ky · row_stride + r · pix`, the weights `k · 8V` floats from `panel +
/// ky · k · 8V`; `acc + r · acc_pix` holds 8V floats, `dst + r · dst_pix`
/// `lanes`.
#[inline(always)]
unsafe fn tile<S: Lanes8, const R: usize, const V: usize>(p: &Pass, io: &Io) {
    unsafe {
        let mut c = [[S::splat(0.0); V]; R];
        for (r, cr) in c.iter_mut().enumerate() {
            for (v, cv) in cr.iter_mut().enumerate() {
                *cv = if p.first {
                    S::load(p.bias.add(v * 8))
                } else {
                    S::load(io.acc.add(r * io.acc_pix + v * 8))
                };
            }
        }
        for ky in 0..p.rows {
            let xr = io.x.add(ky * p.row_stride);
            let w = p.panel.add(ky * p.k * V * 8);
            for j in 0..p.k {
                let wj = w.add(j * V * 8);
                // Whichever order keeps fewer values live beside the R · V sums.
                if R <= V {
                    let mut b = [S::splat(0.0); R];
                    for (r, b) in b.iter_mut().enumerate() {
                        *b = S::splat(*xr.add(r * p.pix + j));
                    }
                    for v in 0..V {
                        let wv = S::load(wj.add(v * 8));
                        for (cr, b) in c.iter_mut().zip(b) {
                            cr[v] = cr[v].mul_add(b, wv);
                        }
                    }
                } else {
                    let mut wv = [S::splat(0.0); V];
                    for (v, wv) in wv.iter_mut().enumerate() {
                        *wv = S::load(wj.add(v * 8));
                    }
                    for (r, cr) in c.iter_mut().enumerate() {
                        let b = S::splat(*xr.add(r * p.pix + j));
                        for (cv, wv) in cr.iter_mut().zip(wv) {
                            *cv = cv.mul_add(b, wv);
                        }
                    }
                }
            }
        }
        for (r, cr) in c.iter().enumerate() {
            for (v, cv) in cr.iter().enumerate() {
                if !p.last {
                    cv.store(io.acc.add(r * io.acc_pix + v * 8));
                    continue;
                }
                let out = match p.elu {
                    Some(alpha) => cv.elu(alpha),
                    None => *cv,
                };
                let n = p.lanes.saturating_sub(v * 8);
                let at = io.dst.add(r * io.dst_pix + v * 8);
                if n >= 8 {
                    out.store(at);
                } else if n > 0 {
                    out.store_first(at, n);
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::*;
    use std::arch::x86_64::*;

    #[derive(Clone, Copy)]
    struct Avx(__m256);

    impl Lanes8 for Avx {
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            Avx(unsafe { _mm256_loadu_ps(p) })
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            unsafe { _mm256_storeu_ps(p, self.0) }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> Self {
            Avx(unsafe { _mm256_set1_ps(x) })
        }
        #[inline(always)]
        unsafe fn mul_add(self, a: Self, b: Self) -> Self {
            Avx(unsafe { _mm256_fmadd_ps(a.0, b.0, self.0) })
        }
        #[inline(always)]
        unsafe fn elu(self, alpha: f32) -> Self {
            unsafe {
                let zero = _mm256_setzero_ps();
                let e = kernels::x86::exp8(_mm256_min_ps(self.0, zero));
                let neg =
                    _mm256_mul_ps(_mm256_set1_ps(alpha), _mm256_sub_ps(e, _mm256_set1_ps(1.0)));
                let pos = _mm256_cmp_ps::<_CMP_GT_OQ>(self.0, zero);
                Avx(_mm256_blendv_ps(neg, self.0, pos))
            }
        }
    }

    /// # Safety
    /// AVX2 and FMA present; sizes as [`layer_with`] says.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn layer(l: &Layer, src: &[f32], acc: &mut [f32], dst: &mut [f32]) {
        unsafe { layer_with::<Avx>(l, src, acc, dst) }
    }

    /// # Safety
    /// AVX2 and FMA present; sizes as [`products_with`] says.
    #[target_feature(enable = "avx2,fma")]
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn products(
        a: &[f32],
        a_stride: usize,
        k: usize,
        n: usize,
        v: usize,
        blocks: usize,
        b: &[f32],
        dst: &mut [f32],
        dst_stride: usize,
        rows: usize,
    ) {
        unsafe { products_with::<Avx>(a, a_stride, k, n, v, blocks, b, dst, dst_stride, rows) }
    }
}

#[cfg(all(target_arch = "aarch64", target_feature = "neon"))]
mod neon {
    use super::*;
    use std::arch::aarch64::*;

    #[derive(Clone, Copy)]
    struct Neon(float32x4_t, float32x4_t);

    impl Lanes8 for Neon {
        #[inline(always)]
        unsafe fn load(p: *const f32) -> Self {
            unsafe { Neon(vld1q_f32(p), vld1q_f32(p.add(4))) }
        }
        #[inline(always)]
        unsafe fn store(self, p: *mut f32) {
            unsafe {
                vst1q_f32(p, self.0);
                vst1q_f32(p.add(4), self.1);
            }
        }
        #[inline(always)]
        unsafe fn splat(x: f32) -> Self {
            unsafe { Neon(vdupq_n_f32(x), vdupq_n_f32(x)) }
        }
        #[inline(always)]
        unsafe fn mul_add(self, a: Self, b: Self) -> Self {
            unsafe { Neon(vfmaq_f32(self.0, a.0, b.0), vfmaq_f32(self.1, a.1, b.1)) }
        }
        #[inline(always)]
        unsafe fn elu(self, alpha: f32) -> Self {
            unsafe {
                let one = |x: float32x4_t| {
                    let zero = vdupq_n_f32(0.0);
                    let e = kernels::neon::exp4(vminq_f32(x, zero));
                    let neg = vmulq_f32(vdupq_n_f32(alpha), vsubq_f32(e, vdupq_n_f32(1.0)));
                    vbslq_f32(vcgtq_f32(x, zero), x, neg)
                };
                Neon(one(self.0), one(self.1))
            }
        }
    }

    /// # Safety
    /// Sizes as [`layer_with`] says (NEON is baseline on this target).
    pub(super) unsafe fn layer(l: &Layer, src: &[f32], acc: &mut [f32], dst: &mut [f32]) {
        unsafe { layer_with::<Neon>(l, src, acc, dst) }
    }

    /// # Safety
    /// Sizes as [`products_with`] says (NEON is baseline on this target).
    #[allow(clippy::too_many_arguments)]
    pub(super) unsafe fn products(
        a: &[f32],
        a_stride: usize,
        k: usize,
        n: usize,
        v: usize,
        blocks: usize,
        b: &[f32],
        dst: &mut [f32],
        dst_stride: usize,
        rows: usize,
    ) {
        unsafe { products_with::<Neon>(a, a_stride, k, n, v, blocks, b, dst, dst_stride, rows) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(c_out: usize, c_in: usize, k: usize, stride: usize, seed: u64, elu: bool) -> ConvSpec {
        let mut s = seed;
        let mut next = move || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 0.4
        };
        ConvSpec {
            weight: (0..c_out * c_in * k * k).map(|_| next()).collect(),
            bias: (0..c_out).map(|_| next()).collect(),
            c_out,
            c_in,
            kh: k,
            kw: k,
            stride,
            elu: elu.then_some(1.0),
        }
    }

    /// The definition, in f64, NCHW.
    fn reference(specs: &[ConvSpec], input: &[f32], c: usize, h: usize, w: usize) -> Vec<f64> {
        let mut x: Vec<f64> = input.iter().map(|v| f64::from(*v)).collect();
        let (mut c, mut h, mut w) = (c, h, w);
        for s in specs {
            let oh = (h - s.kh) / s.stride + 1;
            let ow = (w - s.kw) / s.stride + 1;
            let mut y = vec![0.0f64; s.c_out * oh * ow];
            for o in 0..s.c_out {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut sum = f64::from(s.bias[o]);
                        for ci in 0..c {
                            for ky in 0..s.kh {
                                for kx in 0..s.kw {
                                    let wv = s.weight[((o * c + ci) * s.kh + ky) * s.kw + kx];
                                    let xv =
                                        x[(ci * h + oy * s.stride + ky) * w + ox * s.stride + kx];
                                    sum += f64::from(wv) * xv;
                                }
                            }
                        }
                        if let Some(a) = s.elu
                            && sum <= 0.0
                        {
                            sum = f64::from(a) * sum.exp_m1();
                        }
                        y[(o * oh + oy) * ow + ox] = sum;
                    }
                }
            }
            (x, c, h, w) = (y, s.c_out, oh, ow);
        }
        x
    }

    fn check(specs: &[ConvSpec], c: usize, h: usize, w: usize) {
        let chain = ConvChain::new(specs, c, h, w).unwrap();
        let input: Vec<f32> = (0..c * h * w)
            .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
            .collect();
        let want = reference(specs, &input, c, h, w);
        let [oc, oh, ow] = chain.output_shape();
        assert_eq!(want.len(), oc * oh * ow);
        for isa in Isa::available() {
            let mut scratch = chain.scratch();
            let mut out = vec![f32::NAN; oc * oh * ow];
            chain.run(isa, &mut scratch, &input, &mut out).unwrap();
            let worst = out
                .iter()
                .zip(&want)
                .map(|(g, w)| (f64::from(*g) - w).abs() / (1.0 + w.abs()))
                .fold(0.0f64, f64::max);
            // f32 sums of up to 600 terms over five layers, against f64.
            assert!(worst < 1e-4, "{isa:?} {}: off by {worst}", chain.describe());
            // A second run over the same scratch gives the same bits.
            let mut again = vec![0.0; out.len()];
            chain.run(isa, &mut scratch, &input, &mut again).unwrap();
            assert!(
                out.iter()
                    .zip(&again)
                    .all(|(a, b)| a.to_bits() == b.to_bits())
            );
        }
    }

    #[test]
    fn the_backbone_matches_the_definition() {
        let specs = [
            spec(24, 3, 5, 2, 1, true),
            spec(36, 24, 5, 2, 2, true),
            spec(48, 36, 5, 2, 3, true),
            spec(64, 48, 3, 1, 4, true),
            spec(64, 64, 3, 1, 5, true),
        ];
        check(&specs, 3, 88, 200);
    }

    #[test]
    fn odd_sizes_match_the_definition() {
        // Channel counts off the 8-lane grid, widths off every tile, one
        // pixel wide, a layer without ELU, a kernel as large as its input.
        check(&[spec(5, 2, 3, 1, 7, false)], 2, 7, 9);
        check(
            &[spec(13, 3, 2, 3, 8, true), spec(1, 13, 1, 1, 9, false)],
            3,
            11,
            17,
        );
        check(
            &[spec(70, 9, 3, 2, 10, true), spec(17, 70, 2, 1, 11, true)],
            9,
            9,
            13,
        );
        check(&[spec(8, 4, 5, 1, 12, true)], 4, 5, 5);
        check(&[spec(3, 1, 1, 1, 13, false)], 1, 1, 1);
    }

    #[test]
    fn a_linear_layer_matches_the_definition() {
        for (m, k, n) in [
            (73, 64, 576),
            (73, 192, 64),
            (5, 3, 7),
            (1, 128, 64),
            (13, 9, 40),
        ] {
            let w: Vec<f32> = (0..k * n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.01)
                .collect();
            let b: Vec<f32> = (0..n).map(|i| i as f32 * 0.01).collect();
            let x: Vec<f32> = (0..m * k)
                .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
                .collect();
            let res: Vec<f32> = (0..m * n).map(|i| (i % 7) as f32 * 0.1).collect();
            let chain = ConvChain::linear(&w, Some(&b), m, k, n).unwrap();
            for isa in Isa::available() {
                let mut y = vec![f32::NAN; m * n];
                chain.run_rows(isa, &x, Some(&res), &mut y).unwrap();
                for r in 0..m {
                    for c in 0..n {
                        let want: f64 = (0..k)
                            .map(|i| f64::from(x[r * k + i]) * f64::from(w[i * n + c]))
                            .sum::<f64>()
                            + f64::from(b[c])
                            + f64::from(res[r * n + c]);
                        let got = f64::from(y[r * n + c]);
                        assert!(
                            (got - want).abs() <= 1e-5 * (1.0 + want.abs()),
                            "{isa:?} [{m},{k},{n}] ({r},{c}): {got} vs {want}"
                        );
                    }
                }
            }
        }
        assert!(ConvChain::linear(&[0.0; 5], None, 2, 2, 3).is_err());
        let chain = ConvChain::linear(&[0.0; 6], None, 2, 2, 3).unwrap();
        assert!(
            chain
                .run_rows(Isa::Scalar, &[0.0; 3], None, &mut [0.0; 6])
                .is_err()
        );
        assert!(
            chain
                .run_rows(Isa::Scalar, &[0.0; 4], Some(&[0.0; 5]), &mut [0.0; 6])
                .is_err()
        );
    }

    #[test]
    fn attention_matches_the_definition() {
        for (t, h, d) in [(73, 3, 64), (5, 2, 3), (17, 1, 40), (1, 2, 8)] {
            let att = Attention {
                tokens: t,
                heads: h,
                dim: d,
                scale: (d as f32).powf(-0.5),
            };
            let qkv: Vec<f32> = (0..t * 3 * h * d)
                .map(|i| ((i * 7919 % 1013) as f32 / 1013.0 - 0.5) * 2.0)
                .collect();
            let at = |n: usize, which: usize, head: usize, e: usize| {
                f64::from(qkv[n * 3 * h * d + (which * h + head) * d + e])
            };
            let mut want = vec![0.0f64; t * h * d];
            for head in 0..h {
                for n in 0..t {
                    let s: Vec<f64> = (0..t)
                        .map(|m| {
                            (0..d)
                                .map(|e| at(n, 0, head, e) * at(m, 1, head, e))
                                .sum::<f64>()
                                * f64::from(att.scale)
                        })
                        .collect();
                    let max = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                    let z: f64 = s.iter().map(|x| (x - max).exp()).sum();
                    for c in 0..d {
                        want[(n * h + head) * d + c] = (0..t)
                            .map(|m| (s[m] - max).exp() / z * at(m, 2, head, c))
                            .sum();
                    }
                }
            }
            for isa in Isa::available() {
                let mut scratch = att.scratch();
                let mut out = vec![f32::NAN; t * h * d];
                att.run(isa, &mut scratch, &qkv, &mut out).unwrap();
                for (g, w) in out.iter().zip(&want) {
                    assert!(
                        (f64::from(*g) - w).abs() <= 1e-5 * (1.0 + w.abs()),
                        "{isa:?} [{t},{h},{d}]: {g} vs {w}"
                    );
                }
            }
        }
        let att = Attention {
            tokens: 4,
            heads: 1,
            dim: 2,
            scale: 1.0,
        };
        let mut scratch = att.scratch();
        assert!(
            att.run(Isa::Scalar, &mut scratch, &[0.0; 5], &mut [0.0; 8])
                .is_err()
        );
        assert!(
            att.run(
                Isa::Scalar,
                &mut AttentionScratch::default(),
                &[0.0; 24],
                &mut [0.0; 8]
            )
            .is_err()
        );
    }

    #[test]
    fn impossible_chains_and_wrong_buffers_are_refused() {
        assert!(ConvChain::new(&[], 3, 8, 8).is_err());
        assert!(ConvChain::new(&[spec(4, 2, 3, 1, 1, true)], 3, 8, 8).is_err());
        assert!(ConvChain::new(&[spec(4, 3, 9, 1, 1, true)], 3, 8, 8).is_err());
        let mut s = spec(4, 3, 3, 1, 1, true);
        s.bias.pop();
        assert!(ConvChain::new(&[s], 3, 8, 8).is_err());
        let chain = ConvChain::new(&[spec(4, 3, 3, 1, 1, true)], 3, 8, 8).unwrap();
        let mut scratch = chain.scratch();
        let mut out = vec![0.0; 4 * 6 * 6];
        assert!(
            chain
                .run(Isa::Scalar, &mut scratch, &[0.0; 10], &mut out)
                .is_err()
        );
        assert!(
            chain
                .run(Isa::Scalar, &mut scratch, &[0.0; 192], &mut out[..5])
                .is_err()
        );
        let mut small = ChainScratch::default();
        assert!(
            chain
                .run(Isa::Scalar, &mut small, &[0.0; 192], &mut out)
                .is_err()
        );
        // NaN in, NaN out of the sums it reaches (before any ELU); no panic.
        let plain = ConvChain::new(&[spec(4, 3, 3, 1, 1, false)], 3, 8, 8).unwrap();
        let mut input = vec![0.5; 192];
        input[0] = f32::NAN;
        for isa in Isa::available() {
            plain.run(isa, &mut scratch, &input, &mut out).unwrap();
            assert!(out[0].is_nan() && out[1].is_finite(), "{isa:?}");
        }
    }
}
