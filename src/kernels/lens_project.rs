//! LiDAR points into one camera, a block at a time: the per-frame half of anchor
//! extraction (every point of the sweep against every camera). The passes have no early
//! exit per point: every lane transforms its point, applies the camera's lens and computes
//! whether the result is an anchor candidate (depth range, the lens's domain, inside the
//! image), so the compiler maps each loop to the path's lanes (16 with AVX-512, 8 with
//! AVX2, 4 with NEON or SSE2) instead of branching per point and camera; a two-pass lens
//! skips whole runs of points outside its domain (`body`). The arithmetic is the scalar
//! formulas' operation for operation (no contraction; IEEE division and square root), so
//! every path gives the same bits — tested in `tests/anchors.rs`.

use super::cpu::KernelPath;
use crate::calib::{LensF32, LensModel};

/// Points per block.
pub(crate) const BLOCK: usize = 256;
/// Points per run that a split lens's passes skip when none of them is in its domain (two
/// AVX2 vectors, one AVX-512 vector, four NEON vectors).
const CHUNK: usize = 16;
// Indices within a block fit a byte (the caller compacts candidates into `u8`s).
const _: () = assert!(BLOCK <= 256);

/// One camera at the network's input size, in the form the kernel reads.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraProjection {
    /// Rows of R_ego→cam.
    pub r: [[f32; 3]; 3],
    /// The camera's position in the ego frame.
    pub t: [f32; 3],
    pub fx: f32,
    pub fy: f32,
    pub cx: f32,
    pub cy: f32,
    /// Image size (normalized coordinates are pixel / size).
    pub width: f32,
    pub height: f32,
    /// Depths outside `(min_depth, max_depth]` are no anchors.
    pub min_depth: f32,
    pub max_depth: f32,
    /// The anchor depth is the range along the ray (else z).
    pub range: bool,
    /// The lens of a camera that is not a pinhole.
    pub lens: Option<LensF32>,
    /// The anchor-selection grid (cells per row and rows): each candidate's cell is
    /// computed with it.
    pub cells_x: u32,
    pub cells_y: u32,
    /// For a lens narrower than a hemisphere: the cosine of a cone around every ray that
    /// lands in the image (points outside it are no candidates); 0 or below: no cone.
    pub view_cos: f32,
}

/// A block of ego-frame points (the first `len` entries are used).
#[derive(Debug, Clone)]
pub struct PointBlock {
    pub x: [f32; BLOCK],
    pub y: [f32; BLOCK],
    pub z: [f32; BLOCK],
    pub len: usize,
}

impl Default for PointBlock {
    fn default() -> Self {
        PointBlock {
            x: [0.0; BLOCK],
            y: [0.0; BLOCK],
            z: [0.0; BLOCK],
            len: 0,
        }
    }
}

/// Per point of a block: normalized image coordinates `(u, v)`, the anchor depth, its
/// selection cell (row-major), and whether the point is a candidate (the other values are
/// meaningless where not).
#[derive(Debug, Clone)]
pub struct Projected {
    pub u: [f32; BLOCK],
    pub v: [f32; BLOCK],
    pub depth: [f32; BLOCK],
    pub cell: [u32; BLOCK],
    /// 1 where a candidate, else 0 (bytes, so that the caller reads eight flags at once).
    pub ok: [u8; BLOCK],
    /// Scratch: the points' z in the camera frame, and a two-pass lens's values between
    /// its passes.
    pub cam_z: [f32; BLOCK],
    pub first_a: [f32; BLOCK],
    pub first_b: [f32; BLOCK],
}

impl Default for Projected {
    fn default() -> Self {
        Projected {
            u: [0.0; BLOCK],
            v: [0.0; BLOCK],
            depth: [0.0; BLOCK],
            cell: [0; BLOCK],
            ok: [0; BLOCK],
            cam_z: [0.0; BLOCK],
            first_a: [0.0; BLOCK],
            first_b: [0.0; BLOCK],
        }
    }
}

/// Projects the block's points into `cam` on `path` (a path this CPU does not run, or one
/// this target does not have, runs the portable body).
pub fn project_block(
    path: KernelPath,
    cam: &CameraProjection,
    pts: &PointBlock,
    out: &mut Projected,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if path == KernelPath::Avx512 && path.supported() {
            // SAFETY: the CPU supports AVX-512F (checked just above); the body is safe code.
            unsafe { project_avx512(cam, pts, out) };
            return;
        }
        if matches!(path, KernelPath::Avx2 | KernelPath::Avx512) && KernelPath::Avx2.supported() {
            // SAFETY: the CPU supports AVX2 (checked just above); the body is safe code.
            unsafe { project_avx2(cam, pts, out) };
            return;
        }
    }
    // aarch64: Advanced SIMD is the target's baseline, so the portable body is the NEON
    // path; elsewhere it gets the baseline's lanes.
    let _ = path;
    by_camera(cam, pts, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn project_avx512(cam: &CameraProjection, pts: &PointBlock, out: &mut Projected) {
    by_camera(cam, pts, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn project_avx2(cam: &CameraProjection, pts: &PointBlock, out: &mut Projected) {
    by_camera(cam, pts, out)
}

/// One loop per lens model and depth quantity (the choice made once per block, not per
/// lane).
#[inline(always)]
fn by_camera(cam: &CameraProjection, pts: &PointBlock, out: &mut Projected) {
    match (cam.lens, cam.range) {
        (None, false) => {
            body::<false, false>(cam, pts, out, pinhole(cam), no_second_half, no_domain)
        }
        (None, true) => body::<true, false>(cam, pts, out, pinhole(cam), no_second_half, no_domain),
        (Some(l), range) => {
            let (fx, fy) = (cam.fx, cam.fy);
            // The view cone: cos² compared with z²/‖p‖² (no square root).
            let cone = cam.view_cos > 0.0;
            let vc2 = cam.view_cos * cam.view_cos;
            let cone_test =
                move |x: f32, y: f32, z: f32| !(z <= 0.0 || z * z < vc2 * (x * x + y * y + z * z));
            let in_cone = move |x: f32, y: f32, z: f32| !cone || cone_test(x, y, z);
            macro_rules! lens {
                ($lane:expr) => {{
                    let f = move |x: f32, y: f32, z: f32| {
                        let (xd, yd, ok) = $lane(x, y, z);
                        (fx * xd, fy * yd, ok && in_cone(x, y, z))
                    };
                    if range {
                        body::<true, false>(cam, pts, out, f, no_second_half, no_domain)
                    } else {
                        body::<false, false>(cam, pts, out, f, no_second_half, no_domain)
                    }
                }};
            }
            match l.model() {
                LensModel::Pinhole => lens!(|x: f32, y: f32, z: f32| (x / z, y / z, z > 0.0)),
                LensModel::PlumbBob => lens!(|x, y, z| l.radial_lane::<false>(x, y, z)),
                LensModel::RationalPolynomial => lens!(|x, y, z| l.radial_lane::<true>(x, y, z)),
                LensModel::Equidistant => {
                    // Two passes: the angle, then the image point (see `body`), with the
                    // domain's and the cone's tests chosen here rather than per lane.
                    let first = move |x: f32, y: f32, z: f32| {
                        let (t, inv_r) = l.equidistant_angle(x, y, z);
                        (t, inv_r, true)
                    };
                    macro_rules! fisheye {
                        ($wide:literal, $cone:literal) => {{
                            let domain = move |x: f32, y: f32, z: f32| {
                                l.equidistant_domain_in::<$wide>(x, y, z)
                                    && (!$cone || cone_test(x, y, z))
                            };
                            let second = move |x: f32, y: f32, t: f32, inv_r: f32| {
                                let (xd, yd) = l.equidistant_image(x, y, t, inv_r);
                                (fx * xd, fy * yd)
                            };
                            if range {
                                body::<true, true>(cam, pts, out, first, second, domain)
                            } else {
                                body::<false, true>(cam, pts, out, first, second, domain)
                            }
                        }};
                    }
                    match (l.beyond_hemisphere(), cone) {
                        (true, false) => fisheye!(true, false),
                        (true, true) => fisheye!(true, true),
                        (false, false) => fisheye!(false, false),
                        (false, true) => fisheye!(false, true),
                    }
                }
            }
        }
    }
}

/// The second lens pass of a lens whose formula runs in one (unused).
#[inline(always)]
fn no_second_half(_: f32, _: f32, a: f32, b: f32) -> (f32, f32) {
    (a, b)
}

/// The domain test of a lens whose formula runs in one pass (unused: its lane says).
#[inline(always)]
fn no_domain(_: f32, _: f32, _: f32) -> bool {
    true
}

/// A pinhole's image-plane offsets `(fx·x/z, fy·y/z)` in front of the camera (z above
/// 1e-6: with range depth z may be below the minimum depth).
#[inline(always)]
fn pinhole(cam: &CameraProjection) -> impl Fn(f32, f32, f32) -> (f32, f32, bool) {
    let (fx, fy) = (cam.fx, cam.fy);
    move |x, y, z| (fx * x / z, fy * y / z, z > 1e-6)
}

/// The block loop: `lane(x, y, z)` gives the offsets from the principal point in pixels
/// and whether the lens images the point. With `SPLIT` (a lens in two passes), `domain(x,
/// y, z)` says whether the lens images the point, `lane` gives two intermediate values
/// `a`, `b` (its flag unused), and `second(x, y, a, b)` the offsets.
///
/// Passes over the block rather than one loop: the fisheye's chain per lane (square root,
/// division, two polynomials, the divisions by the image size) is ~200 cycles of latency
/// (estimated for Zen 3; measured there, not on AVX-512 or NEON hosts),
/// and one loop of it, its constants spilled, kept only about two vectors in flight. Each
/// pass is short enough for the core to overlap many iterations, and its values go through
/// the output arrays in L1. The operations and their order per lane are those of one
/// loop, so the bits are too.
///
/// A split lens's passes skip each run of [`CHUNK`] points of which none is in its domain
/// and depth range (a fisheye's rays behind it, about half of a sweep for a 195° lens:
/// LiDAR points come in firing order, so neighbours share a direction), and pass 3 skips
/// the same runs: their flags are zero from pass 1, their offsets, cells and normalized
/// coordinates are left as they are (read only where a flag is set).
#[inline(always)]
fn body<const RANGE: bool, const SPLIT: bool>(
    cam: &CameraProjection,
    pts: &PointBlock,
    out: &mut Projected,
    lane: impl Fn(f32, f32, f32) -> (f32, f32, bool),
    second: impl Fn(f32, f32, f32, f32) -> (f32, f32),
    domain: impl Fn(f32, f32, f32) -> bool,
) {
    let n = pts.len.min(BLOCK);
    let (r, t) = (&cam.r, &cam.t);
    let (zmin, zmax) = (cam.min_depth, cam.max_depth);
    let (xs, ys, zs) = (&pts.x[..n], &pts.y[..n], &pts.z[..n]);
    let Projected {
        u,
        v,
        depth,
        cell,
        ok,
        cam_z,
        first_a,
        first_b,
    } = out;
    let (us, vs, ds, cells, oks, czs) = (
        &mut u[..n],
        &mut v[..n],
        &mut depth[..n],
        &mut cell[..n],
        &mut ok[..n],
        &mut cam_z[..n],
    );
    // Pass 1: into the camera frame (x, y in `u`, `v` until the lens pass) and the depth;
    // for a split lens, whether the point is in its domain and depth range.
    for i in 0..n {
        let (dx, dy, dz) = (xs[i] - t[0], ys[i] - t[1], zs[i] - t[2]);
        let pz = r[2][0] * dx + r[2][1] * dy + r[2][2] * dz;
        let px = r[0][0] * dx + r[0][1] * dy + r[0][2] * dz;
        let py = r[1][0] * dx + r[1][1] * dy + r[1][2] * dz;
        let d = if RANGE {
            (px * px + py * py + pz * pz).sqrt()
        } else {
            pz
        };
        ds[i] = d;
        us[i] = px;
        vs[i] = py;
        czs[i] = pz;
        if SPLIT {
            oks[i] = (!(d <= zmin || d > zmax) & domain(px, py, pz)) as u8;
        }
    }
    if SPLIT {
        // Pass 2: per run of points with one in the domain, the lens's first half, then its
        // second (offsets in `u`, `v`). Runs of a constant length, so that each loop is
        // whole vectors.
        let (fa, fb) = (&mut first_a[..n], &mut first_b[..n]);
        let runs = n / CHUNK;
        for c in 0..runs + 1 {
            let (lo, hi) = (c * CHUNK, ((c + 1) * CHUNK).min(n));
            if no_flag(&oks[lo..hi]) {
                continue;
            }
            let (u, v, z) = (&mut us[lo..hi], &mut vs[lo..hi], &czs[lo..hi]);
            let (a, b) = (&mut fa[lo..hi], &mut fb[lo..hi]);
            for i in 0..hi - lo {
                (a[i], b[i], _) = lane(u[i], v[i], z[i]);
            }
            for i in 0..hi - lo {
                (u[i], v[i]) = second(u[i], v[i], a[i], b[i]);
            }
        }
    } else {
        // Pass 2: the lens (offsets from the principal point in `u`, `v`).
        for i in 0..n {
            let (ox, oy, imaged) = lane(us[i], vs[i], czs[i]);
            us[i] = ox;
            vs[i] = oy;
            oks[i] = imaged as u8;
        }
    }
    // Pass 3: normalized coordinates, the selection cell and whether it is a candidate.
    if SPLIT {
        // Only the runs pass 2 projected: the others' flags are all zero already, and stay
        // so (a fisheye's rays behind it are about half of a sweep).
        let runs = n / CHUNK;
        for c in 0..runs {
            let r = c * CHUNK..(c + 1) * CHUNK;
            if !no_flag(&oks[r.clone()]) {
                let (u, v, d) = (&mut us[r.clone()], &mut vs[r.clone()], &ds[r.clone()]);
                pixels(cam, u, v, d, &mut cells[r.clone()], &mut oks[r]);
            }
        }
        let r = runs * CHUNK..n;
        let (u, v, d) = (&mut us[r.clone()], &mut vs[r.clone()], &ds[r.clone()]);
        pixels(cam, u, v, d, &mut cells[r.clone()], &mut oks[r]);
    } else {
        pixels(cam, us, vs, ds, cells, oks);
    }
}

/// Pass 3 of [`body`] over one run of points (slices of one length): normalized
/// coordinates, the selection cell and whether the point is a candidate.
#[inline(always)]
fn pixels(
    cam: &CameraProjection,
    us: &mut [f32],
    vs: &mut [f32],
    ds: &[f32],
    cells: &mut [u32],
    oks: &mut [u8],
) {
    let n = us.len();
    let (vs, ds, cells, oks) = (&mut vs[..n], &ds[..n], &mut cells[..n], &mut oks[..n]);
    let (w, h) = (cam.width, cam.height);
    let (zmin, zmax) = (cam.min_depth, cam.max_depth);
    let (gx, gy) = (cam.cells_x.max(1), cam.cells_y.max(1));
    let (gxf, gyf) = (gx as f32, gy as f32);
    for i in 0..n {
        let un = (us[i] + cam.cx + 0.5) / w;
        let vn = (vs[i] + cam.cy + 0.5) / h;
        us[i] = un;
        vs[i] = vn;
        let d = ds[i];
        // The cell of (u, v) ∈ [0, 1)², clamped in floats (max/min return the number where
        // the other is NaN) so that every lane's conversion is in range: a checked or
        // saturating conversion is one scalar instruction sequence per lane on x86.
        let fx_cell = (un * gxf).max(0.0).min(gxf - 1.0);
        let fy_cell = (vn * gyf).max(0.0).min(gyf - 1.0);
        // SAFETY: both values are finite and in [0, cells − 1] (just above), which i32
        // represents: the conversion is defined (truncation, i.e. floor here).
        let (cx, cy) = unsafe {
            (
                fx_cell.to_int_unchecked::<i32>() as u32,
                fy_cell.to_int_unchecked::<i32>() as u32,
            )
        };
        cells[i] = cy * gx + cx;
        // Non-short-circuit `&` between the conditions: every lane evaluates all of them.
        oks[i] = (!(d <= zmin || d > zmax)
            & (oks[i] != 0)
            & (0.0..1.0).contains(&un)
            & (0.0..1.0).contains(&vn)) as u8;
    }
}

/// Whether a whole run of [`CHUNK`] flags is zero, read as one integer; a partial run (a
/// block's last) counts as flagged and runs.
#[inline(always)]
fn no_flag(flags: &[u8]) -> bool {
    <[u8; CHUNK]>::try_from(flags).is_ok_and(|f| u128::from_le_bytes(f) == 0)
}
