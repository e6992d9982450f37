//! Fused attention for one (batch, head) problem: `O = softmax(Q·Kᵀ + B) · V`, computed in
//! blocks of [`ROWS`] query rows × [`BLOCK_K`] keys with an online softmax, so no Lq × Lk
//! matrix exists beyond one ROWS × BLOCK_K block of scores.
//!
//! * Q is Lq × d, K is Lk × d, V is Lk × dv, the optional additive bias B is Lq × Lk and O
//!   is Lq × dv, each given as a strided view (row and column strides in elements, 0 for a
//!   broadcast axis), so the tract op hands its tensors over without transposing them. The
//!   softmax scale is expected to be folded into Q (the shipped model does that).
//! * Per problem K is packed once into column panels of Kᵀ ([`PANEL`] keys × d) and V into
//!   a dense Lk × dv block; per row block Q is gathered into ROWS × d. All of it lives in an
//!   [`AttentionScratch`] reserved (and prefaulted) up front: a call allocates nothing.
//! * Four builds of the same loop: AVX-512 (`avx512.rs`, 16 lanes, value dims that are a
//!   multiple of 16), AVX2+FMA (`avx2.rs`, 8 lanes), aarch64 NEON (`neon.rs`, 4 lanes, value
//!   dims that are a multiple of 4) and scalar. The widest one the CPU runs is chosen at run
//!   time ([`KernelPath::detect`]; `NEXO_AVX512=0` rules AVX-512 out, `NEXO_NEON=0` NEON).
//!   Each sums in a fixed order, so a given machine gives the same bits on every run (not
//!   necessarily the same bits as another path: AVX-512 and AVX2 differ by rounding in the
//!   row sums only).
//! * With [`Scores::Int8`] (the int8 network's option, off by default) the scores are exact
//!   integer sums of 8-bit queries and 7-bit smoothed keys on the AVX-512 VNNI or AVX2 loop
//!   ([`int8`]); the rest of the loop is the same.
//! * With [`Scores::Bf16`] (off by default) Q, K, V and the probabilities are rounded to
//!   bf16 and both products summed two terms per instruction on the AVX-512 BF16 loop
//!   ([`bfloat16`]); the softmax stays f32.
//! * Online softmax per row: running max `m` and sum `l`; for each key block
//!   `m' = max(m, max_j s_j)`, `p_j = exp(s_j − m')`, `l = l·exp(m − m') + Σ p_j`,
//!   `o = o·exp(m − m') + Σ p_j v_j`; at the end `O = o · (1/l)`. `exp` is a Cephes-style
//!   polynomial (≈1 ulp on the softmax range x ≤ 0), exactly 0 below ln(FLT_MIN).

// The polynomial and its constants, shared with the SIMD twins (`use super::*`).
pub(crate) use super::expf::*;

/// Query rows per block (the register tile height of both micro-kernels).
pub const ROWS: usize = 6;
/// Keys per online-softmax block.
pub const BLOCK_K: usize = 128;
// The AVX-512 bf16 softmax writes its probabilities 32 keys (16 pairs) at a time into rows of
// `BLOCK_K / 2` pairs: a block that is not a whole number of those would run past the last
// row of the scratch (measured: 112 and 144 corrupt the heap).
const _: () = assert!(BLOCK_K.is_multiple_of(32));
/// Keys per packed Kᵀ panel (two AVX registers).
pub const PANEL: usize = 16;

/// How the scores `Q·Kᵀ` are formed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub enum Scores {
    /// f32 fused multiply-adds.
    #[default]
    F32,
    /// Exact integer sums of 8-bit queries and 7-bit smoothed keys, rescaled to f32
    /// ([`int8`]'s scheme); the softmax and `P·V` stay f32.
    Int8,
    /// Q, K, V and P rounded to bf16, and both products (`Q·Kᵀ` and `P·V`) summed in f32 two
    /// terms at a time as `vdpbf16ps` sums them ([`bfloat16`]'s scheme); the softmax stays f32.
    Bf16,
}

impl Scores {
    /// The name the runtime reports.
    pub fn name(self) -> &'static str {
        match self {
            Scores::F32 => "f32",
            Scores::Int8 => "int8",
            Scores::Bf16 => "bf16",
        }
    }
}

/// A read-only strided matrix view: element (r, c) is `data[offset + r·row_stride +
/// c·col_stride]`.
#[derive(Debug, Clone, Copy)]
pub struct Mat<'a> {
    pub data: &'a [f32],
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
}

/// A writable strided matrix view (same addressing as [`Mat`]). Held as a pointer and a
/// length so that the tasks of one parallel job can each write their own rows of one
/// tensor (see [`MatMut::shared`]); the kernel checks the view against the length before it
/// writes.
#[derive(Debug)]
pub struct MatMut<'a> {
    data: *mut f32,
    len: usize,
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
    _borrow: std::marker::PhantomData<&'a mut [f32]>,
}

/// Why a call was refused (checked before anything is written).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AttentionError(pub &'static str);

impl std::fmt::Display for AttentionError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.0)
    }
}

impl std::error::Error for AttentionError {}

fn last_index(offset: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> Option<usize> {
    if rows == 0 || cols == 0 {
        return Some(offset);
    }
    (rows - 1)
        .checked_mul(rs)?
        .checked_add((cols - 1).checked_mul(cs)?)?
        .checked_add(offset)
}

impl<'a> Mat<'a> {
    /// A dense row-major view of `data` (rows × cols).
    pub fn dense(data: &'a [f32], rows: usize, cols: usize) -> Mat<'a> {
        Mat {
            data,
            offset: 0,
            rows,
            cols,
            row_stride: cols,
            col_stride: 1,
        }
    }

    fn in_bounds(&self) -> bool {
        let last = last_index(
            self.offset,
            self.rows,
            self.cols,
            self.row_stride,
            self.col_stride,
        );
        matches!(last, Some(i) if self.rows == 0 || self.cols == 0 || i < self.data.len())
    }

    #[inline(always)]
    fn at(&self, r: usize, c: usize) -> f32 {
        self.data[self.offset + r * self.row_stride + c * self.col_stride]
    }

    /// Copies row r into `dst` (`cols` long).
    fn row_into(&self, r: usize, dst: &mut [f32]) {
        if self.col_stride == 1 {
            let o = self.offset + r * self.row_stride;
            dst.copy_from_slice(&self.data[o..o + self.cols]);
        } else {
            for (c, x) in dst.iter_mut().enumerate() {
                *x = self.at(r, c);
            }
        }
    }
}

impl<'a> MatMut<'a> {
    /// A dense row-major view of `data` (rows × cols).
    pub fn dense(data: &'a mut [f32], rows: usize, cols: usize) -> MatMut<'a> {
        MatMut::strided(data, 0, rows, cols, cols, 1)
    }

    /// A strided view of `data`.
    pub fn strided(
        data: &'a mut [f32],
        offset: usize,
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> MatMut<'a> {
        MatMut {
            data: data.as_mut_ptr(),
            len: data.len(),
            offset,
            rows,
            cols,
            row_stride,
            col_stride,
            _borrow: std::marker::PhantomData,
        }
    }

    /// A strided view of `len` floats at `data` that other views of the same buffer may
    /// write at the same time.
    ///
    /// # Safety
    /// `data` must be valid for writes of `len` floats for `'a`, and no other view or
    /// reference may read or write the elements this view addresses while it lives.
    pub unsafe fn shared(
        data: *mut f32,
        len: usize,
        offset: usize,
        rows: usize,
        cols: usize,
        row_stride: usize,
        col_stride: usize,
    ) -> MatMut<'a> {
        MatMut {
            data,
            len,
            offset,
            rows,
            cols,
            row_stride,
            col_stride,
            _borrow: std::marker::PhantomData,
        }
    }

    fn in_bounds(&self) -> bool {
        let last = last_index(
            self.offset,
            self.rows,
            self.cols,
            self.row_stride,
            self.col_stride,
        );
        matches!(last, Some(i) if self.rows == 0 || self.cols == 0 || i < self.len)
    }

    /// Row r (`cols` contiguous elements) as a slice, where the view's columns are
    /// contiguous (`col_stride` 1); None otherwise.
    fn row_mut(&mut self, r: usize) -> Option<&mut [f32]> {
        if self.col_stride != 1 || r >= self.rows {
            return None;
        }
        let start = self.offset + r * self.row_stride;
        assert!(
            start + self.cols <= self.len,
            "attention output row out of its view"
        );
        // SAFETY: start + cols ≤ len and the pointer is valid for `len` writes (constructor
        // contract); no one else touches this view's elements while it lives, and the slice
        // borrows the view mutably.
        Some(unsafe { std::slice::from_raw_parts_mut(self.data.add(start), self.cols) })
    }

    /// Writes element (r, c), which `in_bounds` covers.
    #[inline(always)]
    fn set(&mut self, r: usize, c: usize, x: f32) {
        let i = self.offset + r * self.row_stride + c * self.col_stride;
        assert!(i < self.len, "attention output index out of its view");
        // SAFETY: i < len and the pointer is valid for `len` writes (constructor contract);
        // no one else touches this element while the view lives.
        unsafe { *self.data.add(i) = x };
    }
}

fn round_up(n: usize, m: usize) -> usize {
    n.div_ceil(m) * m
}

/// Working memory for [`attention`], sized for a maximum key count and head dims. Reserved
/// and written once at construction (so its pages are resident); calls only reuse it.
#[derive(Debug, Clone)]
pub struct AttentionScratch {
    max_lk: usize,
    d: usize,
    dv: usize,
    /// Kᵀ in panels: panel p holds keys p·PANEL.. as d rows of PANEL floats.
    kt: Vec<f32>,
    /// V, dense Lk × dv.
    v: Vec<f32>,
    /// The current ROWS × d query block.
    q: Vec<f32>,
    /// ROWS × BLOCK_K scores, then probabilities.
    s: Vec<f32>,
    /// ROWS × dv unnormalized output accumulators.
    o: Vec<f32>,
    /// The integer scores' buffers, when the scratch is for [`Scores::Int8`].
    i8s: Option<int8::Int8Scratch>,
    /// The bf16 buffers (K, V, the query block, P), when the scratch is for [`Scores::Bf16`].
    bf: Option<bfloat16::Bf16Scratch>,
}

impl AttentionScratch {
    /// Scratch for problems with up to `max_lk` keys, query/key dim `d` and value dim `dv`.
    pub fn new(max_lk: usize, d: usize, dv: usize) -> AttentionScratch {
        AttentionScratch::for_scores(max_lk, d, dv, Scores::F32)
    }

    /// Scratch as [`AttentionScratch::new`] for problems whose scores are formed as
    /// `scores` says (only the buffers that takes are reserved).
    pub fn for_scores(max_lk: usize, d: usize, dv: usize, scores: Scores) -> AttentionScratch {
        let lkp = round_up(max_lk.max(1), PANEL);
        let (int8, bf) = (scores == Scores::Int8, scores == Scores::Bf16);
        AttentionScratch {
            max_lk,
            d,
            dv,
            kt: vec![0.0; if scores == Scores::F32 { lkp * d } else { 0 }],
            v: vec![0.0; if bf { 0 } else { lkp * dv }],
            q: vec![0.0; ROWS * d],
            s: vec![0.0; ROWS * BLOCK_K],
            o: vec![0.0; ROWS * dv],
            i8s: int8.then(|| int8::Int8Scratch::new(max_lk, d)),
            bf: bf.then(|| bfloat16::Bf16Scratch::new(max_lk, d, dv)),
        }
    }

    /// How the problems this scratch is for form their scores.
    pub fn scores(&self) -> Scores {
        match (&self.i8s, &self.bf) {
            (Some(_), _) => Scores::Int8,
            (_, Some(_)) => Scores::Bf16,
            _ => Scores::F32,
        }
    }

    /// Whether a problem with `lk` keys and dims `d`, `dv` fits.
    pub fn fits(&self, lk: usize, d: usize, dv: usize) -> bool {
        lk <= self.max_lk && d == self.d && dv == self.dv
    }

    /// Bytes reserved.
    pub fn bytes(&self) -> usize {
        4 * (self.kt.len() + self.v.len() + self.q.len() + self.s.len() + self.o.len())
            + self.i8s.as_ref().map_or(0, |i| i.bytes())
            + self.bf.as_ref().map_or(0, |b| b.bytes())
    }
}

pub use super::cpu::{uses_avx2, uses_avx512, KernelPath};

/// The path a problem with value dim `dv` takes when at most `path` is allowed: AVX-512
/// needs dv a multiple of 16, AVX2 a multiple of 8, NEON a multiple of 4.
fn for_value_dim(path: KernelPath, dv: usize) -> KernelPath {
    match path {
        KernelPath::Avx512 if dv.is_multiple_of(16) => KernelPath::Avx512,
        KernelPath::Avx512 | KernelPath::Avx2 if dv.is_multiple_of(8) => KernelPath::Avx2,
        KernelPath::Neon if dv.is_multiple_of(4) => KernelPath::Neon,
        _ => KernelPath::Scalar,
    }
}

/// The path a problem with value dim `dv` and integer scores takes when at most `path` is
/// allowed: the AVX-512 loop with `vpdpbusd` where the CPU has VNNI, else the AVX2 loop
/// (`vpmaddubsw`), else the portable one (correct everywhere, slower than the f32 SIMD
/// paths: see [`int8_scores_fast`]).
pub fn int8_scores_path(path: KernelPath, dv: usize) -> KernelPath {
    match for_value_dim(path, dv) {
        KernelPath::Avx512 if super::cpu::uses_avx512_vnni() => KernelPath::Avx512,
        KernelPath::Avx512 | KernelPath::Avx2 => KernelPath::Avx2,
        _ => KernelPath::Scalar,
    }
}

/// The path a problem with value dim `dv` and bf16 products takes when at most `path` is
/// allowed: the AVX-512 loop where the CPU has AVX-512 BF16, else the portable one (correct
/// everywhere, far slower than the f32 SIMD paths: see [`bf16_fast`]).
pub fn bf16_path(path: KernelPath, dv: usize) -> KernelPath {
    match for_value_dim(path, dv) {
        KernelPath::Avx512 if super::cpu::uses_avx512_bf16() => KernelPath::Avx512,
        _ => KernelPath::Scalar,
    }
}

/// Whether this CPU runs [`Scores::Bf16`] on a SIMD path (AVX-512 BF16, and AVX-512 not
/// ruled out): elsewhere the runtime keeps f32 products.
pub fn bf16_fast() -> bool {
    bf16_path(KernelPath::detect(), 16) == KernelPath::Avx512
}

/// The kernel that [`Scores::Bf16`] takes on this CPU (as reported).
pub fn bf16_kernel() -> &'static str {
    if bf16_fast() {
        "avx512-bf16"
    } else {
        "portable"
    }
}

/// Whether this CPU forms integer scores on a SIMD path (x86-64 with AVX2): elsewhere they
/// would run the portable loop, slower than the f32 SIMD paths, and the runtime keeps f32
/// scores.
pub fn int8_scores_fast() -> bool {
    matches!(
        int8_scores_path(KernelPath::detect(), 16),
        KernelPath::Avx512 | KernelPath::Avx2
    )
}

/// The integer kernel that [`Scores::Int8`] takes on this CPU (as reported).
pub fn int8_scores_kernel() -> &'static str {
    match int8_scores_path(KernelPath::detect(), 16) {
        KernelPath::Avx512 => "avx512-vnni",
        KernelPath::Avx2 => "avx2",
        _ => "portable",
    }
}

/// `out = softmax(q·kᵀ + bias) · v` over the last (key) axis, for one (batch, head).
/// Shapes: q Lq × d, k Lk × d, v Lk × dv, bias Lq × Lk, out Lq × dv. Allocates nothing.
/// Runs the widest path of [`KernelPath::detect`].
pub fn attention(
    q: Mat<'_>,
    k: Mat<'_>,
    v: Mat<'_>,
    bias: Option<Mat<'_>>,
    out: &mut MatMut<'_>,
    scratch: &mut AttentionScratch,
) -> Result<(), AttentionError> {
    attention_on(KernelPath::detect(), q, k, v, bias, out, scratch)
}

/// [`attention_on`] with f32 scores.
pub fn attention_on(
    path: KernelPath,
    q: Mat<'_>,
    k: Mat<'_>,
    v: Mat<'_>,
    bias: Option<Mat<'_>>,
    out: &mut MatMut<'_>,
    scratch: &mut AttentionScratch,
) -> Result<(), AttentionError> {
    attention_with(path, Scores::F32, q, k, v, bias, out, scratch)
}

/// [`attention`] on at most `path` (narrower when the value dim needs it, or when the CPU
/// has no integer kernel of that width), with the scores formed as `scores` says. Refuses
/// a path this CPU does not run, and a scratch made for other scores.
#[allow(clippy::too_many_arguments)]
pub fn attention_with(
    path: KernelPath,
    scores: Scores,
    q: Mat<'_>,
    k: Mat<'_>,
    v: Mat<'_>,
    bias: Option<Mat<'_>>,
    out: &mut MatMut<'_>,
    scratch: &mut AttentionScratch,
) -> Result<(), AttentionError> {
    if !path.supported() {
        return Err(AttentionError("this CPU does not run that kernel path"));
    }
    let (lq, d, lk, dv) = (q.rows, q.cols, k.rows, v.cols);
    if k.cols != d {
        return Err(AttentionError("k has another head dim than q"));
    }
    if v.rows != lk {
        return Err(AttentionError("v has another key count than k"));
    }
    if out.rows != lq || out.cols != dv {
        return Err(AttentionError("out is not Lq × dv"));
    }
    if let Some(b) = &bias {
        if b.rows != lq || b.cols != lk {
            return Err(AttentionError("bias is not Lq × Lk"));
        }
        if !b.in_bounds() {
            return Err(AttentionError("bias view out of bounds"));
        }
    }
    if !(q.in_bounds() && k.in_bounds() && v.in_bounds() && out.in_bounds()) {
        return Err(AttentionError("view out of bounds"));
    }
    if lk == 0 {
        return Err(AttentionError("no keys"));
    }
    if !scratch.fits(lk, d, dv) {
        return Err(AttentionError("scratch too small for this problem"));
    }
    if scratch.scores() != scores {
        return Err(AttentionError("scratch made for other scores"));
    }
    if lq == 0 || dv == 0 {
        return Ok(());
    }
    let chosen = match scores {
        Scores::Int8 => int8_scores_path(path, dv),
        Scores::Bf16 => bf16_path(path, dv),
        Scores::F32 => for_value_dim(path, dv),
    };
    if let Some(b) = scratch.bf.as_mut() {
        pack_bf16(chosen, &k, &v, b);
    } else {
        pack_v(&v, scratch);
        if let Some(i8s) = scratch.i8s.as_mut() {
            int8::pack_k(&k, i8s);
        } else {
            pack_k(&k, scratch);
        }
    }
    // What every kernel below relies on: the CPU runs the path (`path.supported()` above;
    // AVX-512 CPUs have AVX2 and FMA; integer scores take AVX-512 only with VNNI, see
    // `int8_scores_path`, bf16 products only with AVX-512 BF16, see `bf16_path`), dv is a multiple of the path's width (`for_value_dim`), every view
    // was checked in bounds, the scratch fits the problem and holds the buffers of its
    // scores, and K and V are packed into them.
    match chosen {
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 if scores == Scores::Bf16 => {
            // SAFETY: as said above the match (BF16 present).
            unsafe { avx512::run_bf16(&q, bias.as_ref(), out, scratch, lk) }
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 if scores == Scores::Int8 => {
            // SAFETY: as said above the match (VNNI present).
            unsafe { avx512::run_i8(&q, bias.as_ref(), out, scratch, lk) }
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx512 => {
            // SAFETY: as said above the match.
            unsafe { avx512::run(&q, bias.as_ref(), out, scratch, lk) }
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx2 if scores == Scores::Int8 => {
            // SAFETY: as said above the match.
            unsafe { avx2::run_i8(&q, bias.as_ref(), out, scratch, lk) }
        }
        #[cfg(target_arch = "x86_64")]
        KernelPath::Avx2 => {
            // SAFETY: as said above the match.
            unsafe { avx2::run(&q, bias.as_ref(), out, scratch, lk) }
        }
        #[cfg(target_arch = "aarch64")]
        KernelPath::Neon => {
            // SAFETY: as said above the match.
            unsafe { neon::run(&q, bias.as_ref(), out, scratch, lk) }
        }
        _ => scalar_run(&q, bias.as_ref(), out, scratch, lk),
    }
    Ok(())
}

/// Rounds K and V into the bf16 scratch: with the AVX-512 BF16 conversions where the kernel
/// runs there and the rows are contiguous, else the portable code (the same bits).
fn pack_bf16(chosen: KernelPath, k: &Mat<'_>, v: &Mat<'_>, b: &mut bfloat16::Bf16Scratch) {
    #[cfg(target_arch = "x86_64")]
    if chosen == KernelPath::Avx512 {
        if k.col_stride == 1 {
            // SAFETY: the AVX-512 path with bf16 is chosen only where the CPU has AVX-512
            // BF16 (`bf16_path`); k was checked in bounds and the scratch to fit it.
            unsafe { avx512::pack_k_bf16(k, b) };
        } else {
            bfloat16::pack_k(k, b);
        }
        if v.col_stride == 1 {
            // SAFETY: as above; dv is a multiple of 16 on this path (`for_value_dim`).
            unsafe { avx512::pack_v_bf16(v, b) };
        } else {
            bfloat16::pack_v(v, b);
        }
        return;
    }
    let _ = chosen;
    bfloat16::pack_k(k, b);
    bfloat16::pack_v(v, b);
}

/// Packs K into Kᵀ panels (zero-padded to a whole panel). A key's dims go down one column
/// of its panel; with contiguous rows each key is one slice, read once (no per-element
/// address arithmetic or bounds checks: this runs once per problem, on every path).
fn pack_k(k: &Mat<'_>, s: &mut AttentionScratch) {
    let (lk, d) = (k.rows, k.cols);
    let panels = lk.div_ceil(PANEL);
    for p in 0..panels {
        let panel = &mut s.kt[p * d * PANEL..(p + 1) * d * PANEL];
        for j in 0..PANEL {
            let key = p * PANEL + j;
            let column = panel[j..].iter_mut().step_by(PANEL);
            if key >= lk {
                column.for_each(|x| *x = 0.0);
            } else if k.col_stride == 1 {
                let o = k.offset + key * k.row_stride;
                for (x, y) in column.zip(&k.data[o..o + d]) {
                    *x = *y;
                }
            } else {
                for (kk, x) in column.enumerate() {
                    *x = k.at(key, kk);
                }
            }
        }
    }
}

/// Packs V densely.
fn pack_v(v: &Mat<'_>, s: &mut AttentionScratch) {
    let (lk, dv) = (v.rows, v.cols);
    for j in 0..lk {
        v.row_into(j, &mut s.v[j * dv..(j + 1) * dv]);
    }
}

/// Gathers query rows r0.. (zero rows past the end) into the ROWS × d block.
fn gather_q(q: &Mat<'_>, r0: usize, dst: &mut [f32]) {
    let d = q.cols;
    for r in 0..ROWS {
        let row = &mut dst[r * d..(r + 1) * d];
        if r0 + r < q.rows {
            q.row_into(r0 + r, row);
        } else {
            row.fill(0.0);
        }
    }
}

/// Adds the bias block (rows r0.., keys c0..c0+cols) to the scores.
fn add_bias(b: &Mat<'_>, r0: usize, c0: usize, rows: usize, cols: usize, s: &mut [f32]) {
    for r in 0..rows {
        let srow = &mut s[r * BLOCK_K..r * BLOCK_K + cols];
        if b.col_stride == 1 {
            let o = b.offset + (r0 + r) * b.row_stride + c0;
            for (x, y) in srow.iter_mut().zip(&b.data[o..o + cols]) {
                *x += *y;
            }
        } else {
            for (j, x) in srow.iter_mut().enumerate() {
                *x += b.at(r0 + r, c0 + j);
            }
        }
    }
}

/// Writes rows r0..r0+rows of the output: o · (1/l).
fn write_out(o: &[f32], l: &[f32; ROWS], r0: usize, rows: usize, out: &mut MatMut<'_>) {
    let dv = out.cols;
    for r in 0..rows {
        let inv = 1.0 / l[r];
        let src = &o[r * dv..(r + 1) * dv];
        if let Some(dst) = out.row_mut(r0 + r) {
            for (y, x) in dst.iter_mut().zip(src) {
                *y = *x * inv;
            }
        } else {
            for (e, x) in src.iter().enumerate() {
                out.set(r0 + r, e, *x * inv);
            }
        }
    }
}

/// Updates the running max/sum of `rows` rows for one score block (keys 0..cols valid);
/// turns the scores into probabilities; returns the rescale factors exp(m_old − m_new).
fn softmax_block_scalar(
    s: &mut [f32],
    cols: usize,
    m: &mut [f32; ROWS],
    l: &mut [f32; ROWS],
) -> [f32; ROWS] {
    let mut alpha = [0f32; ROWS];
    for r in 0..ROWS {
        let row = &mut s[r * BLOCK_K..r * BLOCK_K + cols];
        let bm = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        let mn = m[r].max(bm);
        alpha[r] = exp_scalar(m[r] - mn);
        let mut sum = 0f32;
        for x in row.iter_mut() {
            *x = exp_scalar(*x - mn);
            sum += *x;
        }
        l[r] = l[r] * alpha[r] + sum;
        m[r] = mn;
    }
    alpha
}

fn scalar_run(
    q: &Mat<'_>,
    bias: Option<&Mat<'_>>,
    out: &mut MatMut<'_>,
    s: &mut AttentionScratch,
    lk: usize,
) {
    let (lq, d, dv) = (q.rows, q.cols, out.cols);
    let AttentionScratch {
        kt,
        v,
        q: qb,
        s: sc,
        o,
        i8s,
        bf,
        ..
    } = s;
    for r0 in (0..lq).step_by(ROWS) {
        let rows = ROWS.min(lq - r0);
        gather_q(q, r0, qb);
        if let Some(i8s) = i8s.as_mut() {
            int8::quantize_q(qb, d, i8s);
        }
        if let Some(b) = bf.as_mut() {
            bfloat16::pack_q(qb, d, b);
        }
        let mut m = [f32::NEG_INFINITY; ROWS];
        let mut l = [0f32; ROWS];
        o.fill(0.0);
        for c0 in (0..lk).step_by(BLOCK_K) {
            let cols = BLOCK_K.min(lk - c0);
            if let Some(i8s) = i8s.as_ref() {
                int8::qk_scalar(i8s, c0, cols, sc);
            }
            if let Some(b) = bf.as_ref() {
                bfloat16::qk_scalar(b, c0, cols, sc);
            }
            let f32_scores = i8s.is_none() && bf.is_none();
            for r in 0..ROWS * f32_scores as usize {
                for j in 0..cols {
                    let key = c0 + j;
                    let panel = &kt[(key / PANEL) * d * PANEL..];
                    // Fused multiply-adds in order of d, as the SIMD paths and tract's
                    // matmul kernels form the dots (the same scores to the last bit).
                    let mut acc = 0f32;
                    for kk in 0..d {
                        acc = qb[r * d + kk].mul_add(panel[kk * PANEL + key % PANEL], acc);
                    }
                    sc[r * BLOCK_K + j] = acc;
                }
            }
            if let Some(b) = bias {
                add_bias(b, r0, c0, rows, cols, sc);
            }
            let alpha = softmax_block_scalar(sc, cols, &mut m, &mut l);
            if let Some(b) = bf.as_mut() {
                bfloat16::pack_p(sc, cols, &mut b.pp);
                bfloat16::pv_scalar(b, c0, cols, dv, o, &alpha);
                continue;
            }
            for r in 0..ROWS {
                let orow = &mut o[r * dv..(r + 1) * dv];
                for x in orow.iter_mut() {
                    *x *= alpha[r];
                }
                for j in 0..cols {
                    let p = sc[r * BLOCK_K + j];
                    let vrow = &v[(c0 + j) * dv..(c0 + j + 1) * dv];
                    for (x, y) in orow.iter_mut().zip(vrow) {
                        *x = p.mul_add(*y, *x);
                    }
                }
            }
        }
        write_out(o, &l, r0, rows, out);
    }
}

/// The query block's rounding in [`blocked_loop`] for the scores of `$kind` (nothing for
/// f32).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! prepare_q {
    (f32, $i8s:ident, $bf:ident, $qb:ident, $d:ident) => {
        let _ = (&$i8s, &$bf);
    };
    (int8, $i8s:ident, $bf:ident, $qb:ident, $d:ident) => {
        if let Some(i8s) = $i8s.as_mut() {
            int8::quantize_q($qb, $d, i8s);
        }
    };
    (bf16, $i8s:ident, $bf:ident, $qb:ident, $d:ident) => {
        let _ = &$i8s;
        if let Some(b) = $bf.as_mut() {
            // SAFETY: qb is ROWS·d, the bf16 query block ROWS·d2; the CPU has AVX-512 BF16
            // (the `run_bf16` contract).
            unsafe { pack_q_bf16($qb, $d, b) };
        }
    };
}

/// One key block's scores in [`blocked_loop`]: `qk` on f32, `qk_i8` on the integer buffers,
/// `qk_bf16` on the bf16 ones (only the modules with such a kernel expand those).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! score_block {
    (f32, $i8s:ident, $bf:ident, $qb:ident, $kt:ident, $d:ident, $c0:ident, $panels:ident, $sc:ident) => {
        // SAFETY: qb is ROWS·d, kt holds ceil(lk/PANEL) panels of d·PANEL (so the panels
        // of this block exist: c0 is a multiple of PANEL), sc is ROWS·BLOCK_K and
        // 16·panels ≤ BLOCK_K.
        unsafe {
            qk(
                $qb.as_ptr(),
                $kt.as_ptr().add($c0 * $d),
                $d,
                $panels,
                $sc.as_mut_ptr(),
            )
        }
    };
    (bf16, $i8s:ident, $bf:ident, $qb:ident, $kt:ident, $d:ident, $c0:ident, $panels:ident, $sc:ident) => {
        let _ = (&$i8s, &$kt, &$qb);
        if let Some(b) = $bf.as_ref() {
            // SAFETY: the bf16 scratch holds ceil(lk/PANEL) panels of d2·PANEL pairs (so the
            // panels of this block exist: c0 is a multiple of PANEL); qq is ROWS·d2; sc is
            // ROWS·BLOCK_K and 16·panels ≤ BLOCK_K; the CPU has AVX-512 BF16 (the
            // `run_bf16` contract).
            unsafe {
                qk_bf16(
                    b.qq.as_ptr(),
                    b.kt.as_ptr().add($c0 * b.d2),
                    b.d2,
                    $panels,
                    $sc.as_mut_ptr(),
                )
            }
        }
    };
    (int8, $i8s:ident, $bf:ident, $qb:ident, $kt:ident, $d:ident, $c0:ident, $panels:ident, $sc:ident) => {
        // (The f32 panels are empty in an integer scratch.)
        let _ = &$kt;
        if let Some(i8s) = $i8s.as_ref() {
            // SAFETY: the integer scratch holds ceil(lk/PANEL) panels of d4·PANEL bytes and
            // per-key scales and corrections for them (so those of this block exist: c0 is
            // a multiple of PANEL); qq is ROWS·d4; sc is ROWS·BLOCK_K and 16·panels ≤
            // BLOCK_K; the CPU has the integer kernel's features (the `run_i8` contract).
            unsafe {
                qk_i8(
                    i8s.qq.as_ptr(),
                    &i8s.qs,
                    i8s.kq.as_ptr().add($c0 * i8s.d4),
                    i8s.ks.as_ptr().add($c0),
                    i8s.kc.as_ptr().add($c0),
                    i8s.d4 / int8::GROUP,
                    $panels,
                    $sc.as_mut_ptr(),
                )
            }
        }
    };
}

/// One key block's online-softmax update in [`blocked_loop`]: `softmax_block` in place on
/// the f32 scores, or (bf16) `softmax_block_bf16`, which writes the probabilities as the
/// pairs `pv_bf16` reads. Evaluates to the rows' rescale factors.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! softmax_step {
    (bf16, $bf:ident, $sc:ident, $cols:ident, $m:ident, $l:ident) => {
        match $bf.as_mut() {
            // SAFETY: sc is ROWS·BLOCK_K and pp ROWS·P_PAIRS, cols ≤ BLOCK_K; the CPU has
            // AVX-512 BF16 (the `run_bf16` contract).
            Some(b) => unsafe {
                softmax_block_bf16($sc.as_ptr(), $cols, &mut $m, &mut $l, b.pp.as_mut_ptr())
            },
            // SAFETY: sc is ROWS·BLOCK_K, cols ≤ BLOCK_K.
            None => unsafe { softmax_block($sc.as_mut_ptr(), $cols, &mut $m, &mut $l) },
        }
    };
    ($kind:tt, $bf:ident, $sc:ident, $cols:ident, $m:ident, $l:ident) => {{
        let _ = &$bf;
        // SAFETY: sc is ROWS·BLOCK_K, cols ≤ BLOCK_K.
        unsafe { softmax_block($sc.as_mut_ptr(), $cols, &mut $m, &mut $l) }
    }};
}

/// One key block's `o = o·alpha + P·V` in [`blocked_loop`]: `pv` on the f32 probabilities,
/// or (bf16) the probabilities rounded into pairs and `pv_bf16`.
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! pv_block {
    (bf16, $bf:ident, $sc:ident, $v:ident, $c0:ident, $cols:ident, $dv:ident, $o:ident, $alpha:ident) => {
        let _ = &$v;
        if let Some(b) = $bf.as_mut() {
            // SAFETY: sc is ROWS·BLOCK_K and pp ROWS·P_PAIRS, cols ≤ BLOCK_K; the bf16 V holds
            // the pairs of keys c0..c0+cols (c0 is even, V is padded to whole panels); o is
            // ROWS·dv; dv is a multiple of 16; the CPU has AVX-512 BF16 (the `run_bf16`
            // contract).
            // (`softmax_step` wrote the probabilities into pp.)
            unsafe {
                pv_bf16(
                    b.pp.as_ptr(),
                    b.v.as_ptr().add($c0 / 2 * $dv),
                    $cols,
                    $dv,
                    $o.as_mut_ptr(),
                    &$alpha,
                )
            }
        }
    };
    ($kind:tt, $bf:ident, $sc:ident, $v:ident, $c0:ident, $cols:ident, $dv:ident, $o:ident, $alpha:ident) => {
        let _ = &$bf;
        // SAFETY: v holds lk·dv packed floats, so keys c0..c0+cols exist; o is
        // ROWS·dv; dv is a multiple of the module's width (the `run` contract).
        unsafe {
            pv(
                $sc.as_ptr(),
                $v.as_ptr().add($c0 * $dv),
                $cols,
                $dv,
                $o.as_mut_ptr(),
                &$alpha,
            )
        };
    };
}

/// The blocked loop over query rows and key blocks, written once for the SIMD builds: it
/// calls the `qk`, `softmax_block` and `pv` of the module it expands in, inside that
/// module's `run` (so with its target features).
///
/// Its unsafe blocks rely on the contract of the `run` it expands in: the CPU has the
/// module's features; K and V are packed into the scratch for `lk` keys; dv is a multiple of
/// the module's width; the views are in bounds and the scratch fits (what `attention`
/// checks).
#[cfg(any(target_arch = "x86_64", target_arch = "aarch64"))]
macro_rules! blocked_loop {
    ($q:ident, $bias:ident, $out:ident, $s:ident, $lk:ident, $kind:tt) => {{
        let (lq, d, dv) = ($q.rows, $q.cols, $out.cols);
        let AttentionScratch {
            kt,
            v,
            q: qb,
            s: sc,
            o,
            i8s,
            bf,
            ..
        } = $s;
        for r0 in (0..lq).step_by(ROWS) {
            let rows = ROWS.min(lq - r0);
            gather_q($q, r0, qb);
            prepare_q!($kind, i8s, bf, qb, d);
            let mut m = [f32::NEG_INFINITY; ROWS];
            let mut l = [0f32; ROWS];
            o.fill(0.0);
            for c0 in (0..$lk).step_by(BLOCK_K) {
                let cols = BLOCK_K.min($lk - c0);
                let panels = cols.div_ceil(PANEL);
                score_block!($kind, i8s, bf, qb, kt, d, c0, panels, sc);
                if let Some(b) = $bias {
                    add_bias(b, r0, c0, rows, cols, sc);
                }
                let alpha = softmax_step!($kind, bf, sc, cols, m, l);
                pv_block!($kind, bf, sc, v, c0, cols, dv, o, alpha);
            }
            write_out(o, &l, r0, rows, $out);
        }
    }};
}

pub(crate) mod bfloat16;
pub(crate) mod int8;

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
mod avx512;
#[cfg(target_arch = "aarch64")]
mod neon;
