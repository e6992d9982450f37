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
//! * The AVX2+FMA version is chosen at run time when the CPU has it, else a scalar version
//!   of the same algorithm runs. Both sum in a fixed order, so a given machine gives the
//!   same bits on every run (not necessarily the same bits as the other version).
//! * Online softmax per row: running max `m` and sum `l`; for each key block
//!   `m' = max(m, max_j s_j)`, `p_j = exp(s_j − m')`, `l = l·exp(m − m') + Σ p_j`,
//!   `o = o·exp(m − m') + Σ p_j v_j`; at the end `O = o · (1/l)`. `exp` is a Cephes-style
//!   polynomial (≈1 ulp on the softmax range x ≤ 0), exactly 0 below ln(FLT_MIN).

/// Query rows per block (the register tile height of both micro-kernels).
pub const ROWS: usize = 6;
/// Keys per online-softmax block.
pub const BLOCK_K: usize = 128;
/// Keys per packed Kᵀ panel (two AVX registers).
pub const PANEL: usize = 16;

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

/// A writable strided matrix view (same addressing as [`Mat`]).
#[derive(Debug)]
pub struct MatMut<'a> {
    pub data: &'a mut [f32],
    pub offset: usize,
    pub rows: usize,
    pub cols: usize,
    pub row_stride: usize,
    pub col_stride: usize,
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
}

impl<'a> MatMut<'a> {
    /// A dense row-major view of `data` (rows × cols).
    pub fn dense(data: &'a mut [f32], rows: usize, cols: usize) -> MatMut<'a> {
        MatMut {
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
}

impl AttentionScratch {
    /// Scratch for problems with up to `max_lk` keys, query/key dim `d` and value dim `dv`.
    pub fn new(max_lk: usize, d: usize, dv: usize) -> AttentionScratch {
        let lkp = round_up(max_lk.max(1), PANEL);
        AttentionScratch {
            max_lk,
            d,
            dv,
            kt: vec![0.0; lkp * d],
            v: vec![0.0; lkp * dv],
            q: vec![0.0; ROWS * d],
            s: vec![0.0; ROWS * BLOCK_K],
            o: vec![0.0; ROWS * dv],
        }
    }

    /// Whether a problem with `lk` keys and dims `d`, `dv` fits.
    pub fn fits(&self, lk: usize, d: usize, dv: usize) -> bool {
        lk <= self.max_lk && d == self.d && dv == self.dv
    }

    /// Bytes reserved.
    pub fn bytes(&self) -> usize {
        4 * (self.kt.len() + self.v.len() + self.q.len() + self.s.len() + self.o.len())
    }
}

/// Whether the AVX2+FMA kernels run on this machine.
#[inline]
pub fn uses_avx2() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// `out = softmax(q·kᵀ + bias) · v` over the last (key) axis, for one (batch, head).
/// Shapes: q Lq × d, k Lk × d, v Lk × dv, bias Lq × Lk, out Lq × dv. Allocates nothing.
pub fn attention(
    q: Mat<'_>,
    k: Mat<'_>,
    v: Mat<'_>,
    bias: Option<Mat<'_>>,
    out: &mut MatMut<'_>,
    scratch: &mut AttentionScratch,
) -> Result<(), AttentionError> {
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
    if lq == 0 || dv == 0 {
        return Ok(());
    }
    pack(&k, &v, scratch);
    #[cfg(target_arch = "x86_64")]
    if uses_avx2() && dv.is_multiple_of(8) {
        // SAFETY: the CPU supports AVX2 and FMA (checked just above); every view was checked
        // in bounds and the scratch fits the problem, which is all the kernel relies on.
        unsafe { avx2::run(&q, bias.as_ref(), out, scratch, lk) };
        return Ok(());
    }
    scalar_run(&q, bias.as_ref(), out, scratch, lk);
    Ok(())
}

/// Packs K into Kᵀ panels (zero-padded to a whole panel) and V densely.
fn pack(k: &Mat<'_>, v: &Mat<'_>, s: &mut AttentionScratch) {
    let (lk, d, dv) = (k.rows, k.cols, v.cols);
    let panels = lk.div_ceil(PANEL);
    for p in 0..panels {
        let panel = &mut s.kt[p * d * PANEL..(p + 1) * d * PANEL];
        for j in 0..PANEL {
            let key = p * PANEL + j;
            if key < lk {
                for kk in 0..d {
                    panel[kk * PANEL + j] = k.at(key, kk);
                }
            } else {
                for kk in 0..d {
                    panel[kk * PANEL + j] = 0.0;
                }
            }
        }
    }
    for j in 0..lk {
        let row = &mut s.v[j * dv..(j + 1) * dv];
        if v.col_stride == 1 {
            let o = v.offset + j * v.row_stride;
            row.copy_from_slice(&v.data[o..o + dv]);
        } else {
            for (e, x) in row.iter_mut().enumerate() {
                *x = v.at(j, e);
            }
        }
    }
}

/// Gathers query rows r0.. (zero rows past the end) into the ROWS × d block.
fn gather_q(q: &Mat<'_>, r0: usize, dst: &mut [f32]) {
    let d = q.cols;
    for r in 0..ROWS {
        let row = &mut dst[r * d..(r + 1) * d];
        if r0 + r < q.rows {
            if q.col_stride == 1 {
                let o = q.offset + (r0 + r) * q.row_stride;
                row.copy_from_slice(&q.data[o..o + d]);
            } else {
                for (kk, x) in row.iter_mut().enumerate() {
                    *x = q.at(r0 + r, kk);
                }
            }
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
        let base = out.offset + (r0 + r) * out.row_stride;
        if out.col_stride == 1 {
            for (y, x) in out.data[base..base + dv].iter_mut().zip(src) {
                *y = *x * inv;
            }
        } else {
            for (e, x) in src.iter().enumerate() {
                out.data[base + e * out.col_stride] = *x * inv;
            }
        }
    }
}

// Cephes expf constants.
const EXP_HI: f32 = 88.376_26;
/// ln(FLT_MIN): below this exp is a denormal or 0; the kernels return exactly 0.
const EXP_LO: f32 = -87.336_55;
const LOG2E: f32 = std::f32::consts::LOG2_E;
const LN2_HI: f32 = 0.693_359_4;
const LN2_LO: f32 = -2.121_944_4e-4;
const P0: f32 = 1.987_569_1e-4;
const P1: f32 = 1.398_199_9e-3;
const P2: f32 = 8.333_452e-3;
const P3: f32 = 4.166_579_6e-2;
const P4: f32 = 0.166_666_65;
const P5: f32 = 0.5;

/// The scalar twin of the AVX2 `exp` (same polynomial).
#[inline]
fn exp_scalar(x: f32) -> f32 {
    if x.is_nan() {
        return x;
    }
    if x < EXP_LO {
        return 0.0;
    }
    let x = x.min(EXP_HI);
    let fx = (x * LOG2E).round_ties_even();
    let r = x - fx * LN2_HI - fx * LN2_LO;
    let r2 = r * r;
    let mut y = P0;
    y = y * r + P1;
    y = y * r + P2;
    y = y * r + P3;
    y = y * r + P4;
    y = y * r + P5;
    y = y * r2 + r + 1.0;
    y * f32::from_bits((((fx as i32) + 127) as u32) << 23)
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
        ..
    } = s;
    for r0 in (0..lq).step_by(ROWS) {
        let rows = ROWS.min(lq - r0);
        gather_q(q, r0, qb);
        let mut m = [f32::NEG_INFINITY; ROWS];
        let mut l = [0f32; ROWS];
        o.fill(0.0);
        for c0 in (0..lk).step_by(BLOCK_K) {
            let cols = BLOCK_K.min(lk - c0);
            for r in 0..ROWS {
                for j in 0..cols {
                    let key = c0 + j;
                    let panel = &kt[(key / PANEL) * d * PANEL..];
                    let mut acc = 0f32;
                    for kk in 0..d {
                        acc += qb[r * d + kk] * panel[kk * PANEL + key % PANEL];
                    }
                    sc[r * BLOCK_K + j] = acc;
                }
            }
            if let Some(b) = bias {
                add_bias(b, r0, c0, rows, cols, sc);
            }
            let alpha = softmax_block_scalar(sc, cols, &mut m, &mut l);
            for r in 0..ROWS {
                let orow = &mut o[r * dv..(r + 1) * dv];
                for x in orow.iter_mut() {
                    *x *= alpha[r];
                }
                for j in 0..cols {
                    let p = sc[r * BLOCK_K + j];
                    let vrow = &v[(c0 + j) * dv..(c0 + j + 1) * dv];
                    for (x, y) in orow.iter_mut().zip(vrow) {
                        *x += p * *y;
                    }
                }
            }
        }
        write_out(o, &l, r0, rows, out);
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// exp of 8 lanes (Cephes polynomial; exactly 0 below ln(FLT_MIN)).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn exp8(x: __m256) -> __m256 {
        let keep = _mm256_cmp_ps::<_CMP_GE_OQ>(x, _mm256_set1_ps(EXP_LO));
        let x = _mm256_min_ps(
            _mm256_max_ps(x, _mm256_set1_ps(EXP_LO)),
            _mm256_set1_ps(EXP_HI),
        );
        let fx = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(
            _mm256_mul_ps(x, _mm256_set1_ps(LOG2E)),
        );
        let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(LN2_HI), x);
        let r = _mm256_fnmadd_ps(fx, _mm256_set1_ps(LN2_LO), r);
        let r2 = _mm256_mul_ps(r, r);
        let mut y = _mm256_set1_ps(P0);
        y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P1));
        y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P2));
        y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P3));
        y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P4));
        y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(P5));
        y = _mm256_fmadd_ps(y, r2, _mm256_add_ps(r, _mm256_set1_ps(1.0)));
        let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(fx),
            _mm256_set1_epi32(127),
        ));
        _mm256_and_ps(_mm256_mul_ps(y, _mm256_castsi256_ps(e)), keep)
    }

    /// Horizontal sum in a fixed order.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn hsum(v: __m256) -> f32 {
        let lo = _mm256_castps256_ps128(v);
        let hi = _mm256_extractf128_ps::<1>(v);
        let s = _mm_add_ps(lo, hi);
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_movehdup_ps(s));
        _mm_cvtss_f32(s)
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn hmax(v: __m256) -> f32 {
        let lo = _mm256_castps256_ps128(v);
        let hi = _mm256_extractf128_ps::<1>(v);
        let s = _mm_max_ps(lo, hi);
        let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_max_ss(s, _mm_movehdup_ps(s));
        _mm_cvtss_f32(s)
    }

    /// S[ROWS × 16·panels] = Q[ROWS × d] · Kᵀ panels, stored with row stride BLOCK_K.
    ///
    /// # Safety
    /// AVX2+FMA present; `q` holds ROWS·d floats, `kt` panels·d·PANEL, `s` ROWS·BLOCK_K
    /// with 16·panels ≤ BLOCK_K.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn qk(q: *const f32, kt: *const f32, d: usize, panels: usize, s: *mut f32) {
        for p in 0..panels {
            // SAFETY: pointer arithmetic stays inside the buffers described in the contract.
            unsafe {
                let b = kt.add(p * d * PANEL);
                let mut acc = [[_mm256_setzero_ps(); 2]; ROWS];
                for kk in 0..d {
                    let b0 = _mm256_loadu_ps(b.add(kk * PANEL));
                    let b1 = _mm256_loadu_ps(b.add(kk * PANEL + 8));
                    for (r, a) in acc.iter_mut().enumerate() {
                        let x = _mm256_broadcast_ss(&*q.add(r * d + kk));
                        a[0] = _mm256_fmadd_ps(x, b0, a[0]);
                        a[1] = _mm256_fmadd_ps(x, b1, a[1]);
                    }
                }
                for (r, a) in acc.iter().enumerate() {
                    let dst = s.add(r * BLOCK_K + p * PANEL);
                    _mm256_storeu_ps(dst, a[0]);
                    _mm256_storeu_ps(dst.add(8), a[1]);
                }
            }
        }
    }

    /// Online-softmax update for one score block (see `softmax_block_scalar`).
    ///
    /// # Safety
    /// AVX2+FMA present; `s` holds ROWS·BLOCK_K floats; cols ≤ BLOCK_K.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn softmax_block(
        s: *mut f32,
        cols: usize,
        m: &mut [f32; ROWS],
        l: &mut [f32; ROWS],
    ) -> [f32; ROWS] {
        let mut alpha = [0f32; ROWS];
        let full = cols / 8 * 8;
        for r in 0..ROWS {
            // SAFETY: row r spans s[r·BLOCK_K .. r·BLOCK_K + cols], inside the buffer.
            unsafe {
                let row = s.add(r * BLOCK_K);
                let mut vm = _mm256_set1_ps(f32::NEG_INFINITY);
                let mut j = 0;
                while j < full {
                    vm = _mm256_max_ps(vm, _mm256_loadu_ps(row.add(j)));
                    j += 8;
                }
                let mut bm = hmax(vm);
                for j in full..cols {
                    bm = bm.max(*row.add(j));
                }
                let mn = m[r].max(bm);
                alpha[r] = exp_scalar(m[r] - mn);
                let vmn = _mm256_set1_ps(mn);
                let mut vs = _mm256_setzero_ps();
                let mut j = 0;
                while j < full {
                    let e = exp8(_mm256_sub_ps(_mm256_loadu_ps(row.add(j)), vmn));
                    _mm256_storeu_ps(row.add(j), e);
                    vs = _mm256_add_ps(vs, e);
                    j += 8;
                }
                let mut sum = hsum(vs);
                for j in full..cols {
                    let e = exp_scalar(*row.add(j) - mn);
                    *row.add(j) = e;
                    sum += e;
                }
                l[r] = l[r] * alpha[r] + sum;
                m[r] = mn;
            }
        }
        alpha
    }

    /// O[ROWS × dv] = O·alpha + P[ROWS × cols] · V[cols × dv] (dv a multiple of 8).
    ///
    /// # Safety
    /// AVX2+FMA present; `p` holds ROWS·BLOCK_K floats, `v` cols·dv, `o` ROWS·dv.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn pv(
        p: *const f32,
        v: *const f32,
        cols: usize,
        dv: usize,
        o: *mut f32,
        alpha: &[f32; ROWS],
    ) {
        let mut e0 = 0;
        while e0 + 16 <= dv {
            // SAFETY: columns e0..e0+16 of o and v are inside their buffers (e0 + 16 ≤ dv).
            unsafe {
                let mut acc = [[_mm256_setzero_ps(); 2]; ROWS];
                for (r, a) in acc.iter_mut().enumerate() {
                    let al = _mm256_set1_ps(alpha[r]);
                    a[0] = _mm256_mul_ps(_mm256_loadu_ps(o.add(r * dv + e0)), al);
                    a[1] = _mm256_mul_ps(_mm256_loadu_ps(o.add(r * dv + e0 + 8)), al);
                }
                for j in 0..cols {
                    let v0 = _mm256_loadu_ps(v.add(j * dv + e0));
                    let v1 = _mm256_loadu_ps(v.add(j * dv + e0 + 8));
                    for (r, a) in acc.iter_mut().enumerate() {
                        let x = _mm256_broadcast_ss(&*p.add(r * BLOCK_K + j));
                        a[0] = _mm256_fmadd_ps(x, v0, a[0]);
                        a[1] = _mm256_fmadd_ps(x, v1, a[1]);
                    }
                }
                for (r, a) in acc.iter().enumerate() {
                    _mm256_storeu_ps(o.add(r * dv + e0), a[0]);
                    _mm256_storeu_ps(o.add(r * dv + e0 + 8), a[1]);
                }
            }
            e0 += 16;
        }
        if e0 < dv {
            // SAFETY: dv is a multiple of 8, so columns e0..e0+8 are inside the buffers.
            unsafe {
                let mut acc = [_mm256_setzero_ps(); ROWS];
                for (r, a) in acc.iter_mut().enumerate() {
                    *a = _mm256_mul_ps(
                        _mm256_loadu_ps(o.add(r * dv + e0)),
                        _mm256_set1_ps(alpha[r]),
                    );
                }
                for j in 0..cols {
                    let v0 = _mm256_loadu_ps(v.add(j * dv + e0));
                    for (r, a) in acc.iter_mut().enumerate() {
                        let x = _mm256_broadcast_ss(&*p.add(r * BLOCK_K + j));
                        *a = _mm256_fmadd_ps(x, v0, *a);
                    }
                }
                for (r, a) in acc.iter().enumerate() {
                    _mm256_storeu_ps(o.add(r * dv + e0), *a);
                }
            }
        }
    }

    /// The blocked loop over query rows and key blocks.
    ///
    /// # Safety
    /// AVX2+FMA present; K and V packed into `s` for `lk` keys; dv a multiple of 8; the
    /// views in bounds and the scratch fitting (checked by `attention`).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn run(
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
            ..
        } = s;
        for r0 in (0..lq).step_by(ROWS) {
            let rows = ROWS.min(lq - r0);
            gather_q(q, r0, qb);
            let mut m = [f32::NEG_INFINITY; ROWS];
            let mut l = [0f32; ROWS];
            o.fill(0.0);
            for c0 in (0..lk).step_by(BLOCK_K) {
                let cols = BLOCK_K.min(lk - c0);
                let panels = cols.div_ceil(PANEL);
                // SAFETY: qb is ROWS·d, kt holds ceil(lk/PANEL) panels of d·PANEL (so the
                // panels of this block exist: c0 is a multiple of PANEL), sc is
                // ROWS·BLOCK_K and 16·panels ≤ BLOCK_K.
                unsafe {
                    qk(
                        qb.as_ptr(),
                        kt.as_ptr().add(c0 * d),
                        d,
                        panels,
                        sc.as_mut_ptr(),
                    )
                };
                if let Some(b) = bias {
                    add_bias(b, r0, c0, rows, cols, sc);
                }
                // SAFETY: sc is ROWS·BLOCK_K, cols ≤ BLOCK_K.
                let alpha = unsafe { softmax_block(sc.as_mut_ptr(), cols, &mut m, &mut l) };
                // SAFETY: v holds lk·dv packed floats, so keys c0..c0+cols exist; o is
                // ROWS·dv; dv is a multiple of 8.
                unsafe {
                    pv(
                        sc.as_ptr(),
                        v.as_ptr().add(c0 * dv),
                        cols,
                        dv,
                        o.as_mut_ptr(),
                        &alpha,
                    )
                };
            }
            write_out(o, &l, r0, rows, out);
        }
    }
}
