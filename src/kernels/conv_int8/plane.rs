//! The image quantized once into bytes, and a band's quads gathered from those bytes: what
//! [`super::pack`] gives from the f32 unfolded band (the layout of
//! [`crate::kernels::unfold::unfold_rows`]), bit for bit, without the f32 matrix between
//! them (K × pixels floats through the L2 cache) and without quantizing each pixel once per
//! kernel tap.
//!
//! Each quad row takes four k (channel, kernel row, kernel column); for an output row each
//! names a source row of the plane (or none: a padding row, or k past K, gives byte 128,
//! i.e. q = 0) and a first column `ox·sx + kx − px`.
//! * **AVX-512 (F, BW, VL)**: 16 output pixels at a time, each source row read with a
//!   masked byte load (the columns outside the image are neither read nor faulted, and
//!   take 128), the stride-2 columns taken by one narrowing move.
//! * **AVX2**: 8 output pixels at a time, an 8-byte load (stride 1) or a 16-byte load and a
//!   byte shuffle (stride 2) where the chunk's columns are inside the image; the chunks at
//!   the image's edges gather their bytes one by one.
//!
//! Column strides other than 1 and 2, and other CPUs, take the two steps (unfold, then
//! [`super::pack`]): [`unfold_pack`] says so by returning `Ok(false)`.

#[cfg(target_arch = "x86_64")]
use super::GROUP;
use super::{byte, ConvInt8Error, ConvQuantWeights};
use crate::kernels::cpu::KernelPath;
use crate::kernels::unfold::Window;

/// Quantizes a whole image into bytes `q + 128` (the u8 of the quads), for
/// [`unfold_pack`]: one pass over the f32 image instead of one per kernel tap. Checks the
/// lengths before writing.
pub fn quantize_plane(
    w: &ConvQuantWeights,
    x: &[f32],
    plane: &mut [u8],
) -> Result<(), ConvInt8Error> {
    quantize_plane_on(KernelPath::detect(), w, x, plane)
}

/// [`quantize_plane`] on the vector width of `path` (where the CPU has it; the portable
/// loop otherwise): every path writes the same bytes.
pub fn quantize_plane_on(
    path: KernelPath,
    w: &ConvQuantWeights,
    x: &[f32],
    plane: &mut [u8],
) -> Result<(), ConvInt8Error> {
    if x.len() != plane.len() {
        return Err(ConvInt8Error("plane of another length than the image"));
    }
    #[allow(unused_mut)]
    let mut from = 0;
    #[cfg(target_arch = "x86_64")]
    match path {
        KernelPath::Avx512 if path.supported() && std::is_x86_feature_detected!("avx512bw") => {
            // SAFETY: AVX-512F/BW present (checked); lengths equal (checked).
            unsafe { avx512::quantize_plane(x, w.x_scale, plane) };
            from = x.len() / 16 * 16;
        }
        KernelPath::Avx512 | KernelPath::Avx2 if KernelPath::Avx2.supported() => {
            // SAFETY: AVX2 present (checked); lengths equal (checked).
            unsafe { avx2::quantize_plane(x, w.x_scale, plane) };
            from = x.len() / 32 * 32;
        }
        _ => {}
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = path;
    for (d, v) in plane[from..].iter_mut().zip(&x[from..]) {
        *d = byte(*v, w.x_scale) as u8;
    }
    Ok(())
}

/// The loop that unfolds from the byte plane for `win` on `path`, if any.
fn plane_loop(path: KernelPath, win: &Window) -> Option<KernelPath> {
    #[cfg(target_arch = "x86_64")]
    {
        let fits = matches!(win.stride[1], 1 | 2)
            // The column arithmetic stays in i64 far from overflow.
            && win.input[1] < (1 << 30)
            && win.kernel[1] + win.pad[1] < (1 << 20);
        if !fits || !path.supported() {
            return None;
        }
        match path {
            KernelPath::Avx512
                if std::is_x86_feature_detected!("avx512bw")
                    && std::is_x86_feature_detected!("avx512vl") =>
            {
                Some(KernelPath::Avx512)
            }
            KernelPath::Avx512 | KernelPath::Avx2 => Some(KernelPath::Avx2),
            _ => None,
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        let _ = (path, win);
        None
    }
}

/// The four source rows of quad row `gi` at output row `oy` (null where a row is padding
/// or k ≥ K: byte 128 everywhere) and their column offsets `kx − px`. Every pointer is the
/// start of a row of `plane` (C × H × W bytes).
#[cfg(target_arch = "x86_64")]
fn quad_rows(
    plane: &[u8],
    win: &Window,
    k: usize,
    gi: usize,
    oy: usize,
) -> ([*const u8; GROUP], [i64; GROUP]) {
    let [h, wd] = win.input;
    let [kh, kw] = win.kernel;
    let (py, px) = (win.pad[0] as i64, win.pad[1] as i64);
    let mut src = [std::ptr::null::<u8>(); GROUP];
    let mut dx = [0i64; GROUP];
    for j in 0..GROUP {
        let kk = gi * GROUP + j;
        if kk >= k {
            continue;
        }
        let (c, t) = (kk / (kh * kw), kk % (kh * kw));
        let (ky, kx) = (t / kw, t % kw);
        let iy = (oy * win.stride[0]) as i64 + ky as i64 - py;
        if (0..h as i64).contains(&iy) {
            // In bounds: c < C and iy < H (K = C · taps, checked by the caller).
            src[j] = plane[(c * h + iy as usize) * wd..].as_ptr();
            dx[j] = kx as i64 - px;
        }
    }
    (src, dx)
}

/// Whether [`unfold_pack`] runs for this window on this CPU (what the op checks before
/// quantizing a plane it would not use).
pub fn fused_unfold(win: &Window) -> bool {
    plane_loop(KernelPath::detect(), win).is_some()
}

/// Unfolds the output rows `rows` of one image, quantized by [`quantize_plane`] (C × H × W
/// bytes), straight into quads (see the module docs). Returns `Ok(false)` where it does
/// not run ([`fused_unfold`]), for the caller to take the two steps. Checks the lengths
/// before writing.
pub fn unfold_pack(
    w: &ConvQuantWeights,
    plane: &[u8],
    channels: usize,
    win: &Window,
    rows: std::ops::Range<usize>,
    quads: &mut [u32],
) -> Result<bool, ConvInt8Error> {
    unfold_pack_on(KernelPath::detect(), w, plane, channels, win, rows, quads)
}

/// [`unfold_pack`] on the loop of `path` (AVX-512 where the CPU has F/BW/VL, AVX2 for an
/// AVX2 or an AVX-512 path without them): every loop writes the same quads.
pub fn unfold_pack_on(
    path: KernelPath,
    w: &ConvQuantWeights,
    plane: &[u8],
    channels: usize,
    win: &Window,
    rows: std::ops::Range<usize>,
    quads: &mut [u32],
) -> Result<bool, ConvInt8Error> {
    let [h, wd] = win.input;
    let [oh, ow] = win.output;
    if channels.checked_mul(h * wd) != Some(plane.len())
        || channels.checked_mul(win.taps()) != Some(w.k)
        || rows.start > rows.end
        || rows.end > oh
        || w.groups().checked_mul(rows.len() * ow) != Some(quads.len())
        || win.stride.contains(&0)
    {
        return Err(ConvInt8Error("image, window, rows or quads do not agree"));
    }
    match plane_loop(path, win) {
        #[cfg(target_arch = "x86_64")]
        Some(KernelPath::Avx512) => {
            // SAFETY: AVX-512F/BW/VL present (`plane_loop`); shapes checked above.
            unsafe { avx512::unfold_pack(w, plane, win, rows, quads) };
            Ok(true)
        }
        #[cfg(target_arch = "x86_64")]
        Some(KernelPath::Avx2) => {
            // SAFETY: AVX2 present (`plane_loop`); shapes checked above.
            unsafe { avx2::unfold_pack(w, plane, win, rows, quads) };
            Ok(true)
        }
        _ => Ok(false),
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use super::*;
    use std::arch::x86_64::*;

    /// `plane[i] = q(x[i]) + 128`, 16 at a time (the last `len % 16` left to the caller),
    /// rounded as the parent's `pack` rounds.
    ///
    /// # Safety
    /// AVX-512F/BW present; `plane.len() == x.len()`.
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn quantize_plane(x: &[f32], s: f32, plane: &mut [u8]) {
        let full = x.len() / 16 * 16;
        // SAFETY: loads read x[i..i + 16] and stores write plane[i..i + 16], i + 16 ≤ full.
        unsafe {
            let sv = _mm512_set1_ps(s);
            let (lo, hi) = (_mm512_set1_ps(-128.0), _mm512_set1_ps(127.0));
            let off = _mm512_set1_epi32(128);
            let mut i = 0;
            while i < full {
                let f = _mm512_mul_ps(_mm512_loadu_ps(x.as_ptr().add(i)), sv);
                let nan = _mm512_cmp_ps_mask::<_CMP_UNORD_Q>(f, f);
                let f = _mm512_maskz_mov_ps(!nan, _mm512_min_ps(_mm512_max_ps(f, lo), hi));
                // q + 128 in [0, 255]: the truncating narrowing keeps the byte.
                let b = _mm512_cvtepi32_epi8(_mm512_add_epi32(_mm512_cvtps_epi32(f), off));
                _mm_storeu_si128(plane.as_mut_ptr().add(i) as *mut __m128i, b);
                i += 16;
            }
        }
    }

    /// See [`super::unfold_pack`]. For each quad row g and output row, the four k of the
    /// quad (channel, kernel row, kernel column) name a source row of the plane (or none:
    /// padding rows and k past K give byte 128) and a first column `ox·sx + kx − px`; 16
    /// output pixels at a time load their source bytes under a mask of the columns inside
    /// the image (masked-off lanes are neither read nor faulted, and take 128).
    ///
    /// # Safety
    /// AVX-512F/BW/VL present; plane is C × H × W, the window's column stride 1 or 2,
    /// quads G × (rows.len() · OW), K = C · taps.
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub(super) unsafe fn unfold_pack(
        w: &ConvQuantWeights,
        plane: &[u8],
        win: &Window,
        rows: std::ops::Range<usize>,
        quads: &mut [u32],
    ) {
        let wd = win.input[1];
        let ow = win.output[1];
        let sx = win.stride[1];
        let (k, g) = (w.k, w.groups());
        let n = rows.len() * ow;
        // SAFETY: every load is masked to the columns 0 ≤ col < W of a row that exists
        // (0 ≤ iy < H, c < C), so only bytes of the plane are read; every store writes
        // quads[gi·n + (oy − rows.start)·OW + ox0 ..] for the valid pixels of the chunk,
        // inside G × n.
        unsafe {
            let pad8 = _mm256_set1_epi8(-128);
            let pad32 = _mm512_set1_epi32(128);
            for gi in 0..g {
                for (r, oy) in rows.clone().enumerate() {
                    let (src, dx) = super::quad_rows(plane, win, k, gi, oy);
                    let dst = quads.as_mut_ptr().add(gi * n + r * ow);
                    for ox0 in (0..ow).step_by(16) {
                        let valid = (ow - ox0).min(16);
                        let mut v = _mm512_setzero_si512();
                        for j in 0..GROUP {
                            let b = if src[j].is_null() {
                                pad32
                            } else {
                                // Source columns base + i for lanes i of the chunk.
                                let base = (ox0 * sx) as i64 + dx[j];
                                let span = (valid * sx) as i64;
                                let bits: u32 = if base >= 0 && base + span <= wd as i64 {
                                    // Inside the image (every chunk but the edges).
                                    u32::MAX >> (32 - span)
                                } else {
                                    let first = (-base).clamp(0, span);
                                    let last = (wd as i64 - base).clamp(0, span);
                                    if last > first {
                                        (u32::MAX >> (32 - (last - first))) << first
                                    } else {
                                        0
                                    }
                                };
                                let p = src[j].wrapping_offset(base as isize) as *const i8;
                                let bytes = if sx == 1 {
                                    _mm256_castsi256_si128(_mm256_mask_loadu_epi8(pad8, bits, p))
                                } else {
                                    // 32 bytes, the even ones: the low bytes of 16 u16.
                                    _mm256_cvtepi16_epi8(_mm256_mask_loadu_epi8(pad8, bits, p))
                                };
                                _mm512_cvtepu8_epi32(bytes)
                            };
                            let b = _mm512_sllv_epi32(b, _mm512_set1_epi32(8 * j as i32));
                            v = _mm512_or_si512(v, b);
                        }
                        let m: __mmask16 = if valid == 16 {
                            0xffff
                        } else {
                            (1u16 << valid) - 1
                        };
                        _mm512_mask_storeu_epi32(dst.add(ox0) as *mut i32, m, v);
                    }
                }
            }
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::*;
    use std::arch::x86_64::*;

    /// `plane[i] = q(x[i]) + 128`, 32 at a time (the last `len % 32` left to the caller),
    /// rounded as the AVX-512 loop rounds: clamped in f32 (NaN to 0), `vcvtps2dq`, then
    /// narrowed by the saturating packs (exact: every value is in −128 … 127 by then) and
    /// shifted to u8 by flipping the top bit.
    ///
    /// # Safety
    /// AVX2 present; `plane.len() == x.len()`.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn quantize_plane(x: &[f32], s: f32, plane: &mut [u8]) {
        let full = x.len() / 32 * 32;
        // SAFETY: loads read x[i..i + 32] and stores write plane[i..i + 32], i + 32 ≤ full.
        unsafe {
            let sv = _mm256_set1_ps(s);
            let (lo, hi) = (_mm256_set1_ps(-128.0), _mm256_set1_ps(127.0));
            // packs interleave the 128-bit lanes: dword t of the packed bytes is lane
            // t / 4 … of input t % 4; this puts them back in order.
            let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
            let flip = _mm256_set1_epi8(-128);
            let mut i = 0;
            while i < full {
                let mut q = [_mm256_setzero_si256(); 4];
                for (t, q) in q.iter_mut().enumerate() {
                    let f = _mm256_mul_ps(_mm256_loadu_ps(x.as_ptr().add(i + 8 * t)), sv);
                    let nan = _mm256_cmp_ps::<_CMP_UNORD_Q>(f, f);
                    let f = _mm256_andnot_ps(nan, _mm256_min_ps(_mm256_max_ps(f, lo), hi));
                    *q = _mm256_cvtps_epi32(f);
                }
                let b = _mm256_packs_epi16(
                    _mm256_packs_epi32(q[0], q[1]),
                    _mm256_packs_epi32(q[2], q[3]),
                );
                let b = _mm256_xor_si256(_mm256_permutevar8x32_epi32(b, order), flip);
                _mm256_storeu_si256(plane.as_mut_ptr().add(i) as *mut __m256i, b);
                i += 32;
            }
        }
    }

    /// See the module docs: 8 output pixels at a time.
    ///
    /// # Safety
    /// AVX2 present; plane is C × H × W, the window's column stride 1 or 2, quads
    /// G × (rows.len() · OW), K = C · taps.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn unfold_pack(
        w: &ConvQuantWeights,
        plane: &[u8],
        win: &Window,
        rows: std::ops::Range<usize>,
        quads: &mut [u32],
    ) {
        let wd = win.input[1];
        let ow = win.output[1];
        let sx = win.stride[1];
        let (k, g) = (w.k, w.groups());
        let n = rows.len() * ow;
        // The chunk's source bytes: 8 (stride 1) or 16 of which the even ones (stride 2).
        let span = (8 * sx) as i64;
        // SAFETY: a vector load reads bytes base … base + span − 1 of a row that exists
        // (0 ≤ iy < H, c < C) only where 0 ≤ base and base + span ≤ W; the edge chunks read
        // single bytes at columns checked inside the row. Every store writes quads[gi·n +
        // (oy − rows.start)·OW + ox0 ..] for the chunk's valid pixels (masked), inside G × n.
        unsafe {
            let pad8 = _mm_set1_epi8(-128);
            let even = _mm_setr_epi8(0, 2, 4, 6, 8, 10, 12, 14, -1, -1, -1, -1, -1, -1, -1, -1);
            let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            for gi in 0..g {
                for (r, oy) in rows.clone().enumerate() {
                    let (src, dx) = super::quad_rows(plane, win, k, gi, oy);
                    let dst = quads.as_mut_ptr().add(gi * n + r * ow);
                    for ox0 in (0..ow).step_by(8) {
                        let valid = (ow - ox0).min(8);
                        // Each k's 8 bytes in the low half of a register.
                        let mut bytes = [pad8; GROUP];
                        for (j, b) in bytes.iter_mut().enumerate() {
                            if src[j].is_null() {
                                continue;
                            }
                            let base = (ox0 * sx) as i64 + dx[j];
                            *b = if base >= 0 && base + span <= wd as i64 {
                                // Inside the image (every chunk but the edges).
                                let p = src[j].add(base as usize);
                                if sx == 1 {
                                    _mm_loadl_epi64(p as *const __m128i)
                                } else {
                                    _mm_shuffle_epi8(_mm_loadu_si128(p as *const __m128i), even)
                                }
                            } else {
                                let mut one = [128u8; 16];
                                for (i, b) in one.iter_mut().enumerate().take(valid) {
                                    let col = base + (i * sx) as i64;
                                    if (0..wd as i64).contains(&col) {
                                        *b = *src[j].add(col as usize);
                                    }
                                }
                                _mm_loadu_si128(one.as_ptr() as *const __m128i)
                            };
                        }
                        // Interleaved: k0 k1 pairs, k2 k3 pairs, then the pairs of pairs —
                        // each pixel's four bytes in one u32, k0 lowest.
                        let lo = _mm_unpacklo_epi8(bytes[0], bytes[1]);
                        let hi = _mm_unpacklo_epi8(bytes[2], bytes[3]);
                        let v = _mm256_setr_m128i(
                            _mm_unpacklo_epi16(lo, hi),
                            _mm_unpackhi_epi16(lo, hi),
                        );
                        if valid == 8 {
                            _mm256_storeu_si256(dst.add(ox0) as *mut __m256i, v);
                        } else {
                            let m = _mm256_cmpgt_epi32(_mm256_set1_epi32(valid as i32), lane);
                            _mm256_maskstore_epi32(dst.add(ox0) as *mut i32, m, v);
                        }
                    }
                }
            }
        }
    }
}
