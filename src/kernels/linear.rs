//! A linear layer over token rows: `y[m, n] = Σ_k x[m, k] · w[k, n] (+ b[n])`, x and y row
//! major (tokens × channels), with an optional layer norm of each x row before the product
//! and element-wise steps after it (scale, GELU, a residual add).
//!
//! Why a kernel of our own: tract plans each of the network's ~50 weight matrix products as
//! a packing pass over the activations and a matmul, and the layer norms, biases, GELUs and
//! residual adds around them as separate passes (see `docs/performance.md`). Here the
//! weights are packed once at load time, the activations are read in place, and everything
//! around the product happens while a row block is in L1.
//!
//! * **Arithmetic.** Each output is `fma(x[m,k], w[k,n], acc)` over k = 0, 1, … from acc = 0,
//!   then `+ b[n]` — what tract's matmul kernels and its separate bias Add do, so the
//!   product is bitwise equal to tract's. The layer norm calls tract-linalg's own row kernels
//!   (sum, then RMS normalization, then the affine Mul and Add), and GELU its erf kernel, in
//!   the order of tract's `LayerNorm` and `GeluExact` ops: the fused op gives tract's bits.
//! * **Register tiles.** AVX-512: 8 rows × 32 columns (16 accumulators); AVX2+FMA: 6 rows ×
//!   16 columns (12); aarch64 NEON: 6 rows × 16 columns (24 of its 32 registers); a portable
//!   path with `f32::mul_add` (the same fused rounding, so the same bits, on any target). The widest path the CPU runs is chosen at run time
//!   ([`KernelPath::detect`]). Every element gets the same arithmetic whatever tile, path or
//!   row block it falls in, so the result does not depend on the thread count.
//! * **Threads.** Rows are split into blocks of [`ROW_BLOCK`] (a multiple of both tile
//!   heights); blocks are the tasks of the runtime's worker pool.

use super::cpu::KernelPath;
use super::linear_int8::{Int8Path, QuantWeights};

/// Columns per packed weight panel (one AVX-512 register, two AVX2 registers).
const PANEL: usize = 16;
/// Rows of a task: a multiple of both tile heights (8 and 6).
pub(crate) const ROW_BLOCK: usize = 24;
/// Longest row (K) a layer-norm prologue accepts: its scratch lives on the stack.
pub(crate) const MAX_NORM_LEN: usize = 1024;
/// Rows of the largest tile.
const MAX_TILE_ROWS: usize = 8;

/// Why weights or a call were refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct LinearError(pub &'static str);

impl std::fmt::Display for LinearError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::error::Error for LinearError {}

/// A K × N weight matrix packed in panels of 16 columns, and the bias.
#[derive(Debug, Clone, PartialEq)]
pub struct LinearWeights {
    k: usize,
    n: usize,
    /// Panel p holds, for each k, columns p·16.. (zero past N):
    /// `panels[(p·K + k)·16 + j] = w[k, p·16 + j]`.
    panels: Vec<f32>,
    /// N values padded with zeros to whole panels, when the layer has a bias.
    bias: Option<Vec<f32>>,
}

impl LinearWeights {
    /// Packs a K × N matrix given by `w(k, n)` (any layout) and an optional bias of N values.
    pub fn new(
        k: usize,
        n: usize,
        w: impl Fn(usize, usize) -> f32,
        bias: Option<&[f32]>,
    ) -> Result<LinearWeights, LinearError> {
        if k == 0 || n == 0 {
            return Err(LinearError("no rows or columns"));
        }
        if bias.is_some_and(|b| b.len() != n) {
            return Err(LinearError("bias is not N values"));
        }
        let panels_n = n.div_ceil(PANEL);
        let mut panels = vec![0f32; panels_n * k * PANEL];
        for p in 0..panels_n {
            for kk in 0..k {
                for j in 0..PANEL.min(n - p * PANEL) {
                    panels[(p * k + kk) * PANEL + j] = w(kk, p * PANEL + j);
                }
            }
        }
        let bias = bias.map(|b| {
            let mut padded = b.to_vec();
            padded.resize(panels_n * PANEL, 0.0);
            padded
        });
        Ok(LinearWeights { k, n, panels, bias })
    }

    /// Packs row-major K × N `w`.
    pub fn from_kn(
        w: &[f32],
        k: usize,
        n: usize,
        bias: Option<&[f32]>,
    ) -> Result<LinearWeights, LinearError> {
        if k.checked_mul(n) != Some(w.len()) {
            return Err(LinearError("weights are not K × N"));
        }
        LinearWeights::new(k, n, |kk, nn| w[kk * n + nn], bias)
    }

    /// Input channels.
    pub fn k(&self) -> usize {
        self.k
    }

    /// Output channels.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Whether a bias is added.
    pub fn has_bias(&self) -> bool {
        self.bias.is_some()
    }

    #[inline(always)]
    fn w(&self, k: usize, n: usize) -> f32 {
        self.panels[((n / PANEL) * self.k + k) * PANEL + n % PANEL]
    }
}

/// A layer norm over each x row before the product: `(x − mean) / √(var + eps)`, then
/// `· gamma` and `+ beta` when given — tract's `LayerNorm` followed by the affine Mul and Add
/// it declutters ONNX `LayerNormalization` into.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerNorm {
    pub eps: f32,
    pub gamma: Option<Vec<f32>>,
    pub beta: Option<Vec<f32>>,
}

/// One element-wise step after the product (and its bias), in order.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// `y + b[j]` per output channel j (N values): a bias Add that comes after another
    /// step, as tract leaves one when it splits a product over a concatenated input into
    /// partial products summed as residuals.
    Bias(std::sync::Arc<[f32]>),
    /// `y · s`.
    Scale(f32),
    /// GELU, `0.5·y·(1 + erf(y/√2))` as tract's `GeluExact` computes it.
    Gelu,
    /// `y + r` with r the residual input (same shape as y).
    Residual,
}

/// The weights of a layer: f32, or int8 with its scales (the integer path of
/// [`super::linear_int8`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Weights {
    F32(LinearWeights),
    Int8(QuantWeights),
}

impl Weights {
    /// Input channels.
    pub fn k(&self) -> usize {
        match self {
            Weights::F32(w) => w.k,
            Weights::Int8(w) => w.k(),
        }
    }

    /// Output channels.
    pub fn n(&self) -> usize {
        match self {
            Weights::F32(w) => w.n,
            Weights::Int8(w) => w.n(),
        }
    }

    /// Whether a bias is added.
    pub fn has_bias(&self) -> bool {
        match self {
            Weights::F32(w) => w.has_bias(),
            Weights::Int8(w) => w.has_bias(),
        }
    }
}

/// The operands of one call.
#[derive(Clone, Copy)]
pub struct Linear<'a> {
    pub weights: &'a Weights,
    pub norm: Option<&'a LayerNorm>,
    pub steps: &'a [Step],
}

/// tract-linalg's row kernels, fetched once per process (each fetch allocates a box).
struct TractKernels {
    sum: Box<dyn tract_onnx::tract_core::tract_linalg::reduce::Reduce<f32>>,
    rms_norm: fn(&mut [f32], f32),
    erf: Box<dyn tract_onnx::tract_core::tract_linalg::element_wise::ElementWise<f32>>,
    /// Whether the sum and RMS kernels are tract's generic ones (which
    /// [`super::layer_norm`] reproduces several rows at a time).
    rows: super::layer_norm::TractRowKernels,
}

fn tract_kernels() -> Result<&'static TractKernels, LinearError> {
    use tract_onnx::tract_core::tract_linalg::routines::{rms_norm_f32, Func};
    static K: std::sync::OnceLock<Option<TractKernels>> = std::sync::OnceLock::new();
    K.get_or_init(|| {
        Some(TractKernels {
            sum: Func::ReduceSum.reduce_f32().ok()?,
            rms_norm: rms_norm_f32().ok()?,
            erf: Func::Erf.ew_f32().ok()?,
            rows: super::layer_norm::TractRowKernels::detect(),
        })
    })
    .as_ref()
    .ok_or(LinearError(
        "tract-linalg has no sum, rms_norm or erf kernel here",
    ))
}

/// Makes sure tract-linalg's kernels are fetched (start-up work, so that the first frame
/// does not allocate).
pub fn prepare() -> Result<(), LinearError> {
    tract_kernels().map(|_| ())
}

/// Runs the layer on `m` rows: `x` is m × K, `residual` (required when a step needs it)
/// and `out` m × N, all dense. Row blocks of [`ROW_BLOCK`] go to the current worker pool.
/// Allocates nothing.
pub fn linear(
    layer: &Linear<'_>,
    x: &[f32],
    residual: Option<&[f32]>,
    m: usize,
    out: &mut [f32],
) -> Result<(), LinearError> {
    let (k, n) = (layer.weights.k(), layer.weights.n());
    if m.checked_mul(k) != Some(x.len()) {
        return Err(LinearError("input is not M × K"));
    }
    if m.checked_mul(n) != Some(out.len()) {
        return Err(LinearError("output is not M × N"));
    }
    let needs_residual = layer.steps.contains(&Step::Residual);
    if layer
        .steps
        .iter()
        .any(|s| matches!(s, Step::Bias(b) if b.len() != n))
    {
        return Err(LinearError("a bias step is not N values"));
    }
    match residual {
        Some(r) if r.len() != out.len() => return Err(LinearError("residual is not M × N")),
        None if needs_residual => return Err(LinearError("a residual step without its input")),
        _ => {}
    }
    if let Some(norm) = layer.norm {
        check_norm(norm, k)?;
    }
    let kernels = tract_kernels()?;
    let path = KernelPath::detect();
    let int8 = Int8Path::detect();
    super::workers::par_chunks_mut(out, ROW_BLOCK * n, &|block, out_rows| {
        let r0 = block * ROW_BLOCK;
        let rows = out_rows.len() / n;
        let xs = &x[r0 * k..(r0 + rows) * k];
        let res = residual.map(|r| &r[r0 * n..(r0 + rows) * n]);
        // Shapes were checked above; an error here would be a bug of this function.
        let _ = block_rows(layer, kernels, (path, int8), xs, res, rows, out_rows);
    })
    .map_err(|_| LinearError("a row block panicked"))
}

/// Several layers over the same `x` (m × K) with the same layer norm before them and no
/// residual step — the q, k and v projections of an attention block: each tile of rows is
/// normalized once, then every layer's product runs over it (its output `outs[i]`,
/// m × N_i), then each layer's steps over its row block. Per layer, the same bits as
/// [`linear`]: the rows are normalized as [`linear`] normalizes them, in the same tiles.
/// At most `MAX_GROUP` (4) layers, all of one [`tile_height`]. Allocates nothing.
pub fn linear_group(
    layers: &[Linear<'_>],
    x: &[f32],
    m: usize,
    outs: &mut [&mut [f32]],
) -> Result<(), LinearError> {
    let Some(first) = layers.first() else {
        return Err(LinearError("a group without layers"));
    };
    if layers.len() != outs.len() || layers.len() > super::workers::MAX_GROUP {
        return Err(LinearError(
            "one output per layer, at most MAX_GROUP layers",
        ));
    }
    let k = first.weights.k();
    let paths = (KernelPath::detect(), Int8Path::detect());
    let tile = tile_rows(first.weights, paths);
    for (layer, out) in layers.iter().zip(outs.iter()) {
        let n = layer.weights.n();
        if layer.weights.k() != k || layer.norm != first.norm {
            return Err(LinearError(
                "the layers of a group read the same normed rows",
            ));
        }
        if tile_rows(layer.weights, paths) != tile {
            return Err(LinearError(
                "the layers of a group take tiles of one height",
            ));
        }
        if layer.steps.contains(&Step::Residual) {
            return Err(LinearError("a residual step in a group"));
        }
        if m.checked_mul(n) != Some(out.len()) {
            return Err(LinearError("output is not M × N"));
        }
        if layer
            .steps
            .iter()
            .any(|s| matches!(s, Step::Bias(b) if b.len() != n))
        {
            return Err(LinearError("a bias step is not N values"));
        }
    }
    if m.checked_mul(k) != Some(x.len()) {
        return Err(LinearError("input is not M × K"));
    }
    if let Some(norm) = first.norm {
        check_norm(norm, k)?;
    }
    let kernels = tract_kernels()?;
    let mut chunks = [0usize; super::workers::MAX_GROUP];
    for (c, layer) in chunks.iter_mut().zip(layers) {
        *c = ROW_BLOCK * layer.weights.n();
    }
    let chunks = &chunks[..layers.len()];
    if m == 0 {
        return Ok(());
    }
    super::workers::par_chunks_group_mut(outs, chunks, &|block, parts| {
        let r0 = block * ROW_BLOCK;
        let rows = parts[0].len() / first.weights.n();
        let xs = &x[r0 * k..(r0 + rows) * k];
        // Shapes were checked above; an error here would be a bug of this function.
        let _ = each_tile(first.norm, kernels, xs, rows, k, tile, &mut |xt, t0, tr| {
            for (layer, out) in layers.iter().zip(parts.iter_mut()) {
                let n = layer.weights.n();
                product_tile(
                    layer.weights,
                    paths,
                    xt,
                    tr,
                    &mut out[t0 * n..(t0 + tr) * n],
                );
            }
        });
        for (layer, out) in layers.iter().zip(parts.iter_mut()) {
            let _ = steps(layer.steps, kernels, paths.0, None, out, layer.weights.n());
        }
    })
    .map_err(|e| LinearError(e.0))
}

/// The layer norm's own checks (row length, γ and β lengths).
fn check_norm(norm: &LayerNorm, k: usize) -> Result<(), LinearError> {
    if k > MAX_NORM_LEN {
        return Err(LinearError("layer-norm rows longer than MAX_NORM_LEN"));
    }
    if norm.gamma.as_ref().is_some_and(|g| g.len() != k)
        || norm.beta.as_ref().is_some_and(|b| b.len() != k)
    {
        return Err(LinearError("layer-norm gamma or beta is not K values"));
    }
    Ok(())
}

/// The layer norm alone (tract's `LayerNorm` and its affine Mul and Add, for a norm whose
/// output goes elsewhere than into linear layers): `x` and `out` are rows × K, dense. Row
/// blocks of [`ROW_BLOCK`] go to the current worker pool, each normalized eight rows at a
/// time in SIMD lanes where [`super::layer_norm`] applies and row by row with tract's
/// kernels otherwise — tract's bits either way, with the rows' sums split where tract splits
/// them in its own tensor (which sits where `out` does, modulo 16 bytes, in nexo's
/// allocations). Allocates nothing.
pub fn layer_norm(
    norm: &LayerNorm,
    x: &[f32],
    k: usize,
    out: &mut [f32],
) -> Result<(), LinearError> {
    if k == 0 || k > MAX_NORM_LEN || !x.len().is_multiple_of(k) {
        return Err(LinearError("rows are not K floats (0 < K ≤ MAX_NORM_LEN)"));
    }
    if out.len() != x.len() {
        return Err(LinearError("output is not rows × K"));
    }
    if norm.gamma.as_ref().is_some_and(|g| g.len() != k)
        || norm.beta.as_ref().is_some_and(|b| b.len() != k)
    {
        return Err(LinearError("layer-norm gamma or beta is not K values"));
    }
    let kernels = tract_kernels()?;
    let all = super::workers::par_chunks_try_mut(out, ROW_BLOCK * k, &|block, out_rows| {
        let mut ok = true;
        let r0 = block * ROW_BLOCK;
        let rows = out_rows.len() / k;
        let xs = &x[r0 * k..(r0 + rows) * k];
        for t0 in (0..rows).step_by(super::layer_norm::LANES) {
            let tr = super::layer_norm::LANES.min(rows - t0);
            let src = &xs[t0 * k..(t0 + tr) * k];
            let dst = &mut out_rows[t0 * k..(t0 + tr) * k];
            // SAFETY: f32 and MaybeUninit<f32> have the same layout; the lanes only write.
            let uninit = unsafe { &mut *(dst as *mut [f32] as *mut [std::mem::MaybeUninit<f32>]) };
            let lanes = super::layer_norm::normalize_rows(
                src,
                uninit,
                tr,
                k,
                norm,
                kernels.rows,
                kernels.rms_norm,
            );
            if !lanes {
                dst.copy_from_slice(src);
                for row in dst.chunks_exact_mut(k) {
                    ok &= normalize(row, norm, kernels).is_ok();
                }
            }
        }
        if ok {
            Ok(())
        } else {
            Err(())
        }
    })
    .map_err(|_| LinearError("a row block panicked"))?;
    if !all {
        return Err(LinearError("tract's row kernels failed"));
    }
    Ok(())
}

/// The tile height `weights` take on this CPU's kernel paths: layers share a prologue
/// ([`linear_group`]) only when it is the same.
pub fn tile_height(weights: &Weights) -> usize {
    tile_rows(weights, (KernelPath::detect(), Int8Path::detect()))
}

/// The tile height of `weights` on these kernel paths.
fn tile_rows(weights: &Weights, (path, int8): (KernelPath, Int8Path)) -> usize {
    match (weights, path) {
        (Weights::Int8(w), _) => w.path_for(int8).tile(),
        (_, KernelPath::Avx512) => 8,
        (_, KernelPath::Avx2 | KernelPath::Neon) => 6,
        _ => MAX_TILE_ROWS,
    }
}

/// One row block: the product tile by tile (with the layer norm of each tile's rows first),
/// then the steps over the block.
fn block_rows(
    layer: &Linear<'_>,
    kernels: &TractKernels,
    paths: (KernelPath, Int8Path),
    x: &[f32],
    residual: Option<&[f32]>,
    rows: usize,
    out: &mut [f32],
) -> Result<(), LinearError> {
    let (k, n) = (layer.weights.k(), layer.weights.n());
    let tile = tile_rows(layer.weights, paths);
    each_tile(layer.norm, kernels, x, rows, k, tile, &mut |xt, t0, tr| {
        product_tile(
            layer.weights,
            paths,
            xt,
            tr,
            &mut out[t0 * n..(t0 + tr) * n],
        )
    })?;
    steps(layer.steps, kernels, paths.0, residual, out, n)
}

/// Calls `f(x_tile, first_row, tile_rows)` for the `rows` rows of `x` (K floats each) in
/// tiles of `tile` rows, each tile layer-normed first when `norm` is given.
fn each_tile(
    norm: Option<&LayerNorm>,
    kernels: &TractKernels,
    x: &[f32],
    rows: usize,
    k: usize,
    tile: usize,
    f: &mut dyn FnMut(&[f32], usize, usize),
) -> Result<(), LinearError> {
    // Layer-normed rows of one tile, placed at the source rows' address modulo 64 bytes:
    // tract's sum kernel splits a row at alignment boundaries (its summation order depends
    // on the address), so each row must sit where tract's own tensor has it, whatever the
    // tile height (6-row tiles over odd K moved rows off it on aarch64).
    const ALIGN_FLOATS: usize = 16;
    #[repr(C, align(64))]
    struct Scratch([std::mem::MaybeUninit<f32>; MAX_TILE_ROWS * MAX_NORM_LEN + ALIGN_FLOATS]);
    let mut scratch =
        Scratch([std::mem::MaybeUninit::uninit(); MAX_TILE_ROWS * MAX_NORM_LEN + ALIGN_FLOATS]);
    for t0 in (0..rows).step_by(tile) {
        let tr = tile.min(rows - t0);
        let xt: &[f32] = match norm {
            None => &x[t0 * k..(t0 + tr) * k],
            Some(norm) => {
                let src = &x[t0 * k..(t0 + tr) * k];
                let shift = (src.as_ptr() as usize % 64) / 4;
                let s = &mut scratch.0[shift..shift + tr * k];
                let lanes = super::layer_norm::normalize_rows(
                    src,
                    s,
                    tr,
                    k,
                    norm,
                    kernels.rows,
                    kernels.rms_norm,
                );
                if !lanes {
                    for (d, v) in s.iter_mut().zip(src) {
                        d.write(*v);
                    }
                }
                // SAFETY: every one of the tr·k elements was written, by the lanes or just
                // above.
                let s = unsafe { &mut *(s as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) };
                if !lanes {
                    for row in s.chunks_exact_mut(k) {
                        normalize(row, norm, kernels)?;
                    }
                }
                s
            }
        };
        f(xt, t0, tr);
    }
    Ok(())
}

/// One tile's product, `tr` rows of `xt` into `o`.
fn product_tile(
    weights: &Weights,
    (path, int8): (KernelPath, Int8Path),
    xt: &[f32],
    tr: usize,
    o: &mut [f32],
) {
    match weights {
        Weights::F32(w) => product(w, path, xt, tr, o),
        Weights::Int8(w) => super::linear_int8::product(w, int8, xt, tr, o),
    }
}

/// The element-wise steps over a block's output (`n` columns).
fn steps(
    steps: &[Step],
    kernels: &TractKernels,
    path: KernelPath,
    residual: Option<&[f32]>,
    out: &mut [f32],
    n: usize,
) -> Result<(), LinearError> {
    let mut residual = residual;
    for step in steps {
        match step {
            Step::Bias(b) => {
                for row in out.chunks_exact_mut(n) {
                    super::elementwise::add(row, b, path);
                }
            }
            Step::Scale(s) => super::elementwise::scale(out, *s, path),
            Step::Gelu => gelu(out, kernels, path)?,
            Step::Residual => {
                let r = residual.take().ok_or(LinearError("residual used twice"))?;
                super::elementwise::add(out, r, path);
            }
        }
    }
    Ok(())
}

/// tract's `LayerNorm` row (sum kernel, mean, centre, RMS-norm kernel), then the affine
/// Mul and Add as tract's separate nodes round them. (What [`super::layer_norm`] does for
/// several rows at once where tract's kernels are the generic ones.)
fn normalize(row: &mut [f32], norm: &LayerNorm, kernels: &TractKernels) -> Result<(), LinearError> {
    let sum = kernels
        .sum
        .run_with_params(row, ())
        .map_err(|_| LinearError("tract's sum kernel failed"))?;
    let mean = sum / row.len() as f32;
    row.iter_mut().for_each(|v| *v -= mean);
    (kernels.rms_norm)(row, norm.eps);
    if let Some(g) = &norm.gamma {
        row.iter_mut().zip(g).for_each(|(v, g)| *v *= *g);
    }
    if let Some(b) = &norm.beta {
        row.iter_mut().zip(b).for_each(|(v, b)| *v += *b);
    }
    Ok(())
}

/// tract's `GeluExact` on f32: `s = y·(1/√2)`, `erf(s)` by tract's kernel, `(y·0.5)·(e + 1)`.
fn gelu(y: &mut [f32], kernels: &TractKernels, path: KernelPath) -> Result<(), LinearError> {
    const CHUNK: usize = 1024;
    let c = 2f32.sqrt().recip();
    #[repr(C, align(64))]
    struct Buf([std::mem::MaybeUninit<f32>; CHUNK]);
    let mut buf = Buf([std::mem::MaybeUninit::uninit(); CHUNK]);
    for chunk in y.chunks_mut(CHUNK) {
        let s = &mut buf.0[..chunk.len()];
        super::elementwise::mul_into(s, chunk, c, path);
        // SAFETY: every one of the chunk.len() elements was written just above.
        let s = unsafe { &mut *(s as *mut [std::mem::MaybeUninit<f32>] as *mut [f32]) };
        kernels
            .erf
            .run(s)
            .map_err(|_| LinearError("tract's erf kernel failed"))?;
        super::elementwise::gelu_finish(chunk, s, path);
    }
    Ok(())
}

/// `out = x · w (+ b)` for `rows` (≤ the path's tile height) rows.
fn product(w: &LinearWeights, path: KernelPath, x: &[f32], rows: usize, out: &mut [f32]) {
    match path {
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 => {
            // SAFETY: the CPU has AVX-512F (what `detect` found); x is rows × K and out
            // rows × N with rows ≤ 8, all the tile loop relies on.
            unsafe { avx512::rows(w, x, rows, out) }
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx2 => {
            // SAFETY: the CPU has AVX2 and FMA; shapes as above with rows ≤ 6.
            unsafe { avx2::rows(w, x, rows, out) }
        }
        #[cfg(target_arch = "aarch64")]
        KernelPath::Neon => {
            // SAFETY: NEON is present (what `detect` found); shapes as above with rows ≤ 6.
            unsafe { neon::rows(w, x, rows, out) }
        }
        _ => portable_rows(w, x, rows, out),
    }
}

/// The portable path: the same fused multiply-adds in the same order (`mul_add` rounds once,
/// like the SIMD FMAs), so the same bits as the SIMD paths.
fn portable_rows(w: &LinearWeights, x: &[f32], rows: usize, out: &mut [f32]) {
    let (k, n) = (w.k, w.n);
    for r in 0..rows {
        let xr = &x[r * k..(r + 1) * k];
        for c in 0..n {
            let mut acc = 0f32;
            for (kk, xv) in xr.iter().enumerate() {
                acc = xv.mul_add(w.w(kk, c), acc);
            }
            if let Some(b) = &w.bias {
                acc += b[c];
            }
            out[r * n + c] = acc;
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use std::arch::x86_64::*;

    /// R rows × two panels (32 columns) at panel `p`, or one panel when `two` is false.
    ///
    /// # Safety
    /// AVX-512F present; `x` holds R rows of K floats; panel p (and p + 1 when `two`) exists;
    /// `out` holds R rows of `n` floats from which columns p·16 .. p·16 + `cols` are written
    /// (cols ≤ 16 or 32); `bias` is null or has whole panels.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn tile<const R: usize, const TWO: bool>(
        w: &LinearWeights,
        x: *const f32,
        p: usize,
        out: *mut f32,
        cols: usize,
    ) {
        let two = TWO;
        let (k, n) = (w.k, w.n);
        // SAFETY: every pointer stays inside the buffers of the contract.
        unsafe {
            let p0 = w.panels.as_ptr().add(p * k * PANEL);
            let p1 = if two { p0.add(k * PANEL) } else { p0 };
            let mut acc = [[_mm512_setzero_ps(); 2]; R];
            for kk in 0..k {
                let w0 = _mm512_loadu_ps(p0.add(kk * PANEL));
                let w1 = _mm512_loadu_ps(p1.add(kk * PANEL));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = _mm512_set1_ps(*x.add(r * k + kk));
                    a[0] = _mm512_fmadd_ps(xv, w0, a[0]);
                    if two {
                        a[1] = _mm512_fmadd_ps(xv, w1, a[1]);
                    }
                }
            }
            if let Some(b) = &w.bias {
                let b0 = _mm512_loadu_ps(b.as_ptr().add(p * PANEL));
                let b1 = if two {
                    _mm512_loadu_ps(b.as_ptr().add((p + 1) * PANEL))
                } else {
                    b0
                };
                for a in acc.iter_mut() {
                    a[0] = _mm512_add_ps(a[0], b0);
                    a[1] = _mm512_add_ps(a[1], b1);
                }
            }
            let (m0, m1) = store_masks(cols, two);
            for (r, a) in acc.iter().enumerate() {
                let dst = out.add(r * n + p * PANEL);
                _mm512_mask_storeu_ps(dst, m0, a[0]);
                if m1 != 0 {
                    _mm512_mask_storeu_ps(dst.add(PANEL), m1, a[1]);
                }
            }
        }
    }

    /// The store masks of the two registers of a tile row for `cols` valid columns
    /// (computed without arithmetic that could overflow, outside the SIMD body).
    #[inline(never)]
    fn store_masks(cols: usize, two: bool) -> (__mmask16, __mmask16) {
        const FULL: u32 = 0xFFFF;
        let lanes = |n: usize| -> __mmask16 { (FULL >> (16 - n.min(16) as u32)) as __mmask16 };
        let m0 = if cols == 0 { 0 } else { lanes(cols) };
        let m1 = if two && cols > PANEL {
            lanes(cols - PANEL)
        } else {
            0
        };
        (m0, m1)
    }

    /// [`tile`] over two panels.
    ///
    /// # Safety
    /// As `tile` with TWO.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn pair<const R: usize>(
        w: &LinearWeights,
        x: *const f32,
        p: usize,
        out: *mut f32,
        cols: usize,
    ) {
        // SAFETY: the caller's contract is tile's.
        unsafe { tile::<R, true>(w, x, p, out, cols) }
    }

    /// [`tile`] over one panel.
    ///
    /// # Safety
    /// As `tile` without TWO.
    #[inline]
    #[target_feature(enable = "avx512f")]
    unsafe fn single<const R: usize>(
        w: &LinearWeights,
        x: *const f32,
        p: usize,
        out: *mut f32,
        cols: usize,
    ) {
        // SAFETY: the caller's contract is tile's.
        unsafe { tile::<R, false>(w, x, p, out, cols) }
    }

    /// All column panels of `rows` (≤ 8) rows.
    ///
    /// # Safety
    /// AVX-512F present; x is rows × K, out rows × N.
    #[target_feature(enable = "avx512f")]
    pub(super) unsafe fn rows(w: &LinearWeights, x: &[f32], rows: usize, out: &mut [f32]) {
        let panels = w.n.div_ceil(PANEL);
        let (xp, op) = (x.as_ptr(), out.as_mut_ptr());
        let mut p = 0;
        while p < panels {
            let two = p + 1 < panels;
            let cols = (w.n - p * PANEL).min(if two { 2 * PANEL } else { PANEL });
            // SAFETY: rows ≤ 8 rows of x and out (the caller's contract); panel p (and p+1
            // when two) exists; cols counts the columns left in them.
            unsafe {
                if two {
                    with_rows!(rows, pair, (w, xp, p, op, cols), [1, 2, 3, 4, 5, 6, 7, 8]);
                } else {
                    with_rows!(rows, single, (w, xp, p, op, cols), [1, 2, 3, 4, 5, 6, 7, 8]);
                }
            }
            p += if two { 2 } else { 1 };
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// R rows × one panel (16 columns, two registers) at panel `p`.
    ///
    /// # Safety
    /// AVX2+FMA present; `x` holds R rows of K floats; panel p exists; `out` holds R rows of
    /// `n` floats from which columns p·16 .. p·16 + `cols` (≤ 16) are written; `bias` has
    /// whole panels.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn tile<const R: usize>(
        w: &LinearWeights,
        x: *const f32,
        p: usize,
        out: *mut f32,
        cols: usize,
    ) {
        let (k, n) = (w.k, w.n);
        // SAFETY: every pointer stays inside the buffers of the contract.
        unsafe {
            let pw = w.panels.as_ptr().add(p * k * PANEL);
            let mut acc = [[_mm256_setzero_ps(); 2]; R];
            for kk in 0..k {
                let w0 = _mm256_loadu_ps(pw.add(kk * PANEL));
                let w1 = _mm256_loadu_ps(pw.add(kk * PANEL + 8));
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = _mm256_broadcast_ss(&*x.add(r * k + kk));
                    a[0] = _mm256_fmadd_ps(xv, w0, a[0]);
                    a[1] = _mm256_fmadd_ps(xv, w1, a[1]);
                }
            }
            if let Some(b) = &w.bias {
                let b0 = _mm256_loadu_ps(b.as_ptr().add(p * PANEL));
                let b1 = _mm256_loadu_ps(b.as_ptr().add(p * PANEL + 8));
                for a in acc.iter_mut() {
                    a[0] = _mm256_add_ps(a[0], b0);
                    a[1] = _mm256_add_ps(a[1], b1);
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let dst = out.add(r * n + p * PANEL);
                if cols == PANEL {
                    _mm256_storeu_ps(dst, a[0]);
                    _mm256_storeu_ps(dst.add(8), a[1]);
                } else {
                    let mut tmp = [0f32; PANEL];
                    _mm256_storeu_ps(tmp.as_mut_ptr(), a[0]);
                    _mm256_storeu_ps(tmp.as_mut_ptr().add(8), a[1]);
                    std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, cols);
                }
            }
        }
    }

    /// All column panels of `rows` (≤ 6) rows.
    ///
    /// # Safety
    /// AVX2+FMA present; x is rows × K, out rows × N.
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn rows(w: &LinearWeights, x: &[f32], rows: usize, out: &mut [f32]) {
        let (xp, op) = (x.as_ptr(), out.as_mut_ptr());
        for p in 0..w.n.div_ceil(PANEL) {
            let cols = (w.n - p * PANEL).min(PANEL);
            // SAFETY: rows ≤ 6 rows of x and out; panel p exists; cols ≤ 16 are left.
            unsafe {
                with_rows!(rows, tile, (w, xp, p, op, cols), [1, 2, 3, 4, 5, 6]);
            }
        }
    }
}

#[cfg(target_arch = "aarch64")]
mod neon {
    use super::*;
    use std::arch::aarch64::*;

    /// R rows × one panel (16 columns, four registers) at panel `p`.
    ///
    /// # Safety
    /// `x` holds R rows of K floats; panel p exists; `out` holds R rows of `n` floats from
    /// which columns p·16 .. p·16 + `cols` (≤ 16) are written; `bias` has whole panels.
    #[inline]
    unsafe fn tile<const R: usize>(
        w: &LinearWeights,
        x: *const f32,
        p: usize,
        out: *mut f32,
        cols: usize,
    ) {
        let (k, n) = (w.k, w.n);
        // SAFETY: every pointer stays inside the buffers of the contract.
        unsafe {
            let pw = w.panels.as_ptr().add(p * k * PANEL);
            let mut acc = [[vdupq_n_f32(0.0); 4]; R];
            for kk in 0..k {
                let wk = pw.add(kk * PANEL);
                let wv = [
                    vld1q_f32(wk),
                    vld1q_f32(wk.add(4)),
                    vld1q_f32(wk.add(8)),
                    vld1q_f32(wk.add(12)),
                ];
                for (r, a) in acc.iter_mut().enumerate() {
                    let xv = vld1q_dup_f32(x.add(r * k + kk));
                    for (ai, wi) in a.iter_mut().zip(&wv) {
                        *ai = vfmaq_f32(*ai, xv, *wi);
                    }
                }
            }
            if let Some(b) = &w.bias {
                let bp = b.as_ptr().add(p * PANEL);
                for a in acc.iter_mut() {
                    for (i, ai) in a.iter_mut().enumerate() {
                        *ai = vaddq_f32(*ai, vld1q_f32(bp.add(4 * i)));
                    }
                }
            }
            for (r, a) in acc.iter().enumerate() {
                let dst = out.add(r * n + p * PANEL);
                if cols == PANEL {
                    for (i, ai) in a.iter().enumerate() {
                        vst1q_f32(dst.add(4 * i), *ai);
                    }
                } else {
                    let mut tmp = [0f32; PANEL];
                    for (i, ai) in a.iter().enumerate() {
                        vst1q_f32(tmp.as_mut_ptr().add(4 * i), *ai);
                    }
                    std::ptr::copy_nonoverlapping(tmp.as_ptr(), dst, cols);
                }
            }
        }
    }

    /// All column panels of `rows` (≤ 6) rows.
    ///
    /// # Safety
    /// x is rows × K, out rows × N.
    pub(super) unsafe fn rows(w: &LinearWeights, x: &[f32], rows: usize, out: &mut [f32]) {
        let (xp, op) = (x.as_ptr(), out.as_mut_ptr());
        for p in 0..w.n.div_ceil(PANEL) {
            let cols = (w.n - p * PANEL).min(PANEL);
            // SAFETY: rows ≤ 6 rows of x and out; panel p exists; cols ≤ 16 are left.
            unsafe {
                with_rows!(rows, tile, (w, xp, p, op, cols), [1, 2, 3, 4, 5, 6]);
            }
        }
    }
}

/// The paths this CPU can run, widest last: what tests compare bitwise.
pub fn paths() -> Vec<KernelPath> {
    KernelPath::all()
        .into_iter()
        .filter(|p| p.supported())
        .collect()
}

/// [`product`] on one path, for tests and benches (rows ≤ the path's tile height is not
/// required here: the rows are tiled).
pub fn product_on(w: &LinearWeights, path: KernelPath, x: &[f32], m: usize, out: &mut [f32]) {
    let tile = match path {
        KernelPath::Avx512 => 8,
        KernelPath::Avx2 | KernelPath::Neon => 6,
        KernelPath::Scalar => MAX_TILE_ROWS,
    };
    let path = if path.supported() {
        path
    } else {
        KernelPath::Scalar
    };
    let (k, n) = (w.k, w.n);
    for t0 in (0..m).step_by(tile) {
        let tr = tile.min(m - t0);
        product(
            w,
            path,
            &x[t0 * k..(t0 + tr) * k],
            tr,
            &mut out[t0 * n..(t0 + tr) * n],
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::layer_norm::{normalize_rows, TractRms, TractRowKernels, LANES};

    fn rand(n: usize, seed: &mut u64) -> Vec<f32> {
        (0..n)
            .map(|_| {
                *seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((*seed >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 6.0
            })
            .collect()
    }

    /// Why a group compares tile heights rather than weight kinds: on AVX2, 8-bit int8
    /// weights holding −128 take the portable integer path, whose tile is not their
    /// siblings', and 7-bit ones yet another.
    #[test]
    fn int8_layers_of_one_kind_can_take_different_tiles() {
        use crate::kernels::linear_int8::QuantWeights;
        let layer = |top: i8| {
            Weights::Int8(
                QuantWeights::new(
                    4,
                    4,
                    |r, c| if r == c { top } else { 1 },
                    1.0,
                    &[1.0; 4],
                    None,
                )
                .unwrap(),
            )
        };
        let avx2 = (KernelPath::Avx2, Int8Path::Avx2);
        let [min, wide, narrow] =
            [layer(i8::MIN), layer(100), layer(63)].map(|w| tile_rows(&w, avx2));
        assert_ne!(min, wide);
        assert_ne!(wide, narrow);
        let vnni = (KernelPath::Avx512, Int8Path::Avx512Vnni);
        assert_eq!(
            tile_rows(&layer(i8::MIN), vnni),
            tile_rows(&layer(63), vnni)
        );
    }

    /// Layer norms over K to test: no affine terms, gamma and beta, gamma alone.
    fn norms(k: usize, seed: &mut u64) -> [LayerNorm; 3] {
        let gamma = rand(k, seed);
        let beta = rand(k, seed);
        [
            LayerNorm {
                eps: 1e-5,
                gamma: None,
                beta: None,
            },
            LayerNorm {
                eps: 1e-6,
                gamma: Some(gamma.clone()),
                beta: Some(beta),
            },
            LayerNorm {
                eps: 0.0,
                gamma: Some(gamma),
                beta: None,
            },
        ]
    }

    /// The lanes give the bits of tract's kernels row by row, on every split of the sum
    /// (row starts at each 4-byte offset of a 64-byte line), with and without the affine
    /// terms, at 1..=8 rows, with tails past the last whole 8 columns, at magnitudes whose
    /// order of summation shows, and with NaN and infinities in a row.
    #[test]
    fn lanes_layer_norm_is_tracts_row_by_row() {
        let kernels = tract_kernels().unwrap();
        let host = TractRowKernels::detect();
        if !(host.generic_sum && crate::kernels::cpu::uses_avx2()) {
            eprintln!("tract's sum kernel is not the generic one here, or no AVX2: skipped");
            return;
        }
        // Where the lanes reproduce tract's RMS kernel, also the path that calls it row by
        // row.
        let mut modes = vec![host];
        if host.rms != TractRms::Other {
            modes.push(TractRowKernels {
                rms: TractRms::Other,
                ..host
            });
        }
        let mut seed = 7u64;
        let mut checked = 0;
        for k in [4usize, 8, 12, 20, 64, 100, 256] {
            let norms = norms(k, &mut seed);
            for rows in 1..=LANES {
                for offset in 0..16 {
                    let mut x = rand(offset + rows * k + 16, &mut seed);
                    // Large and small values side by side, so that order changes the sum.
                    for (i, v) in x.iter_mut().enumerate() {
                        if i % 5 == 0 {
                            *v *= 1e6;
                        }
                    }
                    if rows > 2 && k > 8 {
                        x[offset + k + 3] = f32::NAN;
                        x[offset + 2 * k + 1] = f32::INFINITY;
                    }
                    let src = &x[offset..offset + rows * k];
                    // Where a buffer must start to sit at src's address modulo 64 bytes
                    // (tract's sum splits a row by its address).
                    let like_src = |base: usize| {
                        (16 - (base % 64) / 4 + (src.as_ptr() as usize % 64) / 4) % 16
                    };
                    for norm in &norms {
                        let mut wbuf = vec![0f32; rows * k + 32];
                        let shift = like_src(wbuf.as_ptr() as usize);
                        let want = &mut wbuf[shift..shift + rows * k];
                        want.copy_from_slice(src);
                        for row in want.chunks_exact_mut(k) {
                            normalize(row, norm, kernels).unwrap();
                        }
                        for &mode in &modes {
                            let mut buf =
                                vec![std::mem::MaybeUninit::<f32>::uninit(); rows * k + 32];
                            let shift = like_src(buf.as_ptr() as usize);
                            let dst = &mut buf[shift..shift + rows * k];
                            let ok =
                                normalize_rows(src, dst, rows, k, norm, mode, kernels.rms_norm);
                            assert!(ok, "k {k} rows {rows}: the lanes refused");
                            // SAFETY: normalize_rows wrote every element (it returned true).
                            let got: Vec<f32> =
                                dst.iter().map(|v| unsafe { v.assume_init() }).collect();
                            for (i, (g, w)) in got.iter().zip(want.iter()).enumerate() {
                                assert!(
                                    g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                                    "k {k} rows {rows} offset {offset} mode {mode:?} element {i}: {g} vs {w}"
                                );
                            }
                            checked += 1;
                        }
                    }
                }
            }
        }
        assert!(checked > 0);
    }

    /// Shapes the lanes do not take are refused without a write (the caller then runs the
    /// row-by-row path).
    #[test]
    fn lanes_layer_norm_refuses_what_it_does_not_reproduce() {
        let kernels = tract_kernels().unwrap();
        let host = TractRowKernels::detect();
        let norm = LayerNorm {
            eps: 1e-5,
            gamma: None,
            beta: None,
        };
        let x = vec![1f32; 9 * 6];
        // Refused, and the destination (a sentinel) left as it was.
        let refuses = |rows: usize, k: usize, mode: TractRowKernels| {
            let mut d = vec![std::mem::MaybeUninit::new(-7f32); rows * k];
            let ok = normalize_rows(
                &x[..rows * k],
                &mut d,
                rows,
                k,
                &norm,
                mode,
                kernels.rms_norm,
            );
            // SAFETY: every element was initialized with the sentinel.
            !ok && d.iter().all(|v| unsafe { v.assume_init() } == -7.0)
        };
        // K not a multiple of 4, more rows than lanes, no rows, a tract without the generic
        // sum.
        assert!(refuses(3, 6, host));
        assert!(refuses(9, 4, host));
        assert!(refuses(0, 4, host));
        let off = TractRowKernels {
            generic_sum: false,
            rms: TractRms::Other,
        };
        assert!(refuses(2, 4, off));
        // The same shape is taken where the host has what the lanes reproduce.
        if host.generic_sum && crate::kernels::cpu::uses_avx2() {
            assert!(!refuses(2, 4, host));
        }
    }

    /// tract's x86-64 AVX-512 RMS kernel as scalar code: the order of its operations, so
    /// that hosts without AVX-512 test the lanes that reproduce it.
    fn avx512_order_rms(row: &mut [f32], eps: f32) {
        let whole = row.len() / 64 * 64;
        let mut sum = 0f32;
        if whole > 0 {
            let mut acc = [0f32; 64];
            for (i, x) in row[..whole].iter().enumerate() {
                acc[i % 64] = x.mul_add(*x, acc[i % 64]);
            }
            let t: [f32; 16] =
                std::array::from_fn(|l| (acc[l] + acc[16 + l]) + (acc[32 + l] + acc[48 + l]));
            let h: [f32; 8] = std::array::from_fn(|l| t[l] + t[l + 8]);
            let q: [f32; 4] = std::array::from_fn(|l| h[l] + h[l + 4]);
            sum = (q[0] + q[2]) + (q[1] + q[3]);
        }
        for x in &row[whole..] {
            sum += x * x;
        }
        let inv = (sum / row.len() as f32 + eps).sqrt().recip();
        row.iter_mut().for_each(|v| *v *= inv);
    }

    /// The lanes in AVX-512 RMS order give the bits of that order row by row (on any AVX2
    /// host), and the scalar model of it is tract's kernel where the host runs that kernel:
    /// rows of one chunk and less, several chunks, chunks and a tail, with and without the
    /// affine terms, magnitudes whose order shows, and NaN and infinities in a row.
    #[test]
    fn lanes_layer_norm_in_avx512_rms_order_is_that_kernels() {
        let kernels = tract_kernels().unwrap();
        let host = TractRowKernels::detect();
        if !(host.generic_sum && crate::kernels::cpu::uses_avx2()) {
            eprintln!("tract's sum kernel is not the generic one here, or no AVX2: skipped");
            return;
        }
        let mut seed = 11u64;
        let mut checked = 0;
        for k in [4usize, 60, 64, 68, 128, 192, 200, 256] {
            let mut x = rand(LANES * k, &mut seed);
            for (i, v) in x.iter_mut().enumerate() {
                if i % 7 == 0 {
                    *v *= 1e5;
                }
            }
            if host.rms == TractRms::Avx512 {
                for row in x.chunks_exact(k) {
                    let (mut a, mut b) = (row.to_vec(), row.to_vec());
                    avx512_order_rms(&mut a, 1e-5);
                    (kernels.rms_norm)(&mut b, 1e-5);
                    let same = a.iter().zip(&b).all(|(a, b)| a.to_bits() == b.to_bits());
                    assert!(
                        same,
                        "k {k}: the scalar model is not tract's AVX-512 kernel"
                    );
                }
            }
            x[k + 5] = f32::NAN;
            x[3 * k + 2] = f32::NEG_INFINITY;
            let norms = norms(k, &mut seed);
            for rows in [1, 3, LANES] {
                let src = &x[..rows * k];
                for norm in &norms {
                    let run = |rms: TractRms| {
                        let mut d = vec![std::mem::MaybeUninit::<f32>::uninit(); rows * k];
                        let mode = TractRowKernels { rms, ..host };
                        let ok = normalize_rows(src, &mut d, rows, k, norm, mode, avx512_order_rms);
                        assert!(ok, "k {k} rows {rows}: the lanes refused");
                        // SAFETY: normalize_rows wrote every element (it returned true).
                        d.iter()
                            .map(|v| unsafe { v.assume_init() })
                            .collect::<Vec<f32>>()
                    };
                    let (got, want) = (run(TractRms::Avx512), run(TractRms::Other));
                    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
                        assert!(
                            g.to_bits() == w.to_bits() || (g.is_nan() && w.is_nan()),
                            "k {k} rows {rows} element {i}: {g} vs {w}"
                        );
                    }
                    checked += 1;
                }
            }
        }
        assert!(checked > 0);
    }
}
