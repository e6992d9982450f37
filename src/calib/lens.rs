//! Lens models: how a camera bends rays before the pinhole intrinsics, as ROS and OpenCV
//! name them. Everything here works in *normalized* image coordinates (pixel = f·x + c), so
//! resizing an image keeps the coefficients.
//!
//! * `none`: the pinhole (a ray (x, y, z), z > 0, lands at (x/z, y/z)).
//! * `plumb_bob` (k1 k2 p1 p2 k3) and `rational_polynomial` (k1 k2 p1 p2 k3 k4 k5 k6), ROS
//!   and OpenCV order: with (x, y) = (X/Z, Y/Z) and r² = x² + y²,
//!   `x' = x·(1 + k1r² + k2r⁴ + k3r⁶)/(1 + k4r² + k5r⁴ + k6r⁶) + 2p1xy + p2(r² + 2x²)` and
//!   `y' = y·(…)/(…) + p1(r² + 2y²) + 2p2xy`.
//! * `equidistant` (k1..k4, OpenCV fisheye / Kannala–Brandt): θ the angle from the optical
//!   axis, `θd = θ(1 + k1θ² + k2θ⁴ + k3θ⁶ + k4θ⁸)`, the point lands at θd along the ray's
//!   azimuth — rays beyond 90° are valid.
//!
//! Each model is valid where its radial map is increasing: from the axis out to the first
//! turning point of `r ↦ r·radial(r)` (perspective models) or of `θ ↦ θd` (fisheye), found
//! once when the lens is built. A ray or pixel beyond it has no image (`None`), never a
//! garbage position. Unprojection inverts the map by Newton's method to 1e-12 (bisection
//! when a step leaves the bracket).

use nalgebra::Vector3;

/// The lens models nexo understands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum LensModel {
    Pinhole,
    PlumbBob,
    RationalPolynomial,
    Equidistant,
}

impl LensModel {
    /// Every model, in the order of their C values (`nexo_distortion_model`).
    pub const ALL: [LensModel; 4] = [
        LensModel::Pinhole,
        LensModel::PlumbBob,
        LensModel::RationalPolynomial,
        LensModel::Equidistant,
    ];

    /// The ROS `distortion_model` name (`none` for the pinhole).
    pub fn name(self) -> &'static str {
        match self {
            LensModel::Pinhole => "none",
            LensModel::PlumbBob => "plumb_bob",
            LensModel::RationalPolynomial => "rational_polynomial",
            LensModel::Equidistant => "equidistant",
        }
    }

    /// The model of a ROS / rig-file name (`""` and `none` are the pinhole).
    pub fn from_name(name: &str) -> Option<LensModel> {
        match name {
            "" | "none" => Some(LensModel::Pinhole),
            "plumb_bob" => Some(LensModel::PlumbBob),
            "rational_polynomial" => Some(LensModel::RationalPolynomial),
            "equidistant" => Some(LensModel::Equidistant),
            _ => None,
        }
    }

    /// Coefficients the model takes (ROS D order).
    pub fn coefficients(self) -> usize {
        match self {
            LensModel::Pinhole => 0,
            LensModel::PlumbBob => 5,
            LensModel::RationalPolynomial => 8,
            LensModel::Equidistant => 4,
        }
    }

    /// Whether the model's depth output is range along the ray (fisheyes, whose pixels past
    /// 90° have no positive z) rather than z-depth (REP 118).
    pub fn depth_is_range(self) -> bool {
        self == LensModel::Equidistant
    }
}

/// Why coefficients were refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LensError {
    #[error("{model} takes {expected} coefficients, got {got}")]
    Count {
        model: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("coefficient {index} is not finite ({value})")]
    NonFinite { index: usize, value: f64 },
    #[error("the radial map is not increasing near the axis")]
    NotMonotone,
}

/// A lens: its model, coefficients (ROS order, zero-padded to 8) and the bound of its
/// valid domain.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lens {
    model: LensModel,
    k: [f64; 8],
    /// Where the radial map stops increasing: an undistorted radius (perspective models,
    /// `f64::INFINITY` for the pinhole) or an angle from the axis (fisheye).
    limit: f64,
    /// The distorted radius there (normalized units).
    limit_d: f64,
}

/// How far out the perspective models are searched for a turning point (r = 20: 87° off
/// the axis).
const MAX_RADIUS: f64 = 20.0;

impl Lens {
    /// The pinhole.
    pub const PINHOLE: Lens = Lens {
        model: LensModel::Pinhole,
        k: [0.0; 8],
        limit: f64::INFINITY,
        limit_d: f64::INFINITY,
    };

    /// A lens of `model` with `coefficients` in ROS order (exactly as many as the model
    /// takes, finite), its valid domain found.
    pub fn new(model: LensModel, coefficients: &[f64]) -> Result<Lens, LensError> {
        if coefficients.len() != model.coefficients() {
            return Err(LensError::Count {
                model: model.name(),
                expected: model.coefficients(),
                got: coefficients.len(),
            });
        }
        if let Some((index, &value)) = coefficients
            .iter()
            .enumerate()
            .find(|(_, v)| !v.is_finite())
        {
            return Err(LensError::NonFinite { index, value });
        }
        let mut k = [0.0; 8];
        k[..coefficients.len()].copy_from_slice(coefficients);
        let mut lens = Lens {
            model,
            k,
            limit: f64::INFINITY,
            limit_d: f64::INFINITY,
        };
        if model == LensModel::Pinhole {
            return Ok(lens);
        }
        let (end, step) = match model {
            LensModel::Equidistant => (std::f64::consts::PI, 1e-4),
            _ => (MAX_RADIUS, 1e-4),
        };
        // The first turning point of the radial map on a fine grid (or where a rational
        // model's denominator reaches 0), refined by bisection on the derivative's sign.
        let ok = |t: f64| lens.radial_derivative(t) > 0.0 && lens.denominator(t * t) > 1e-9;
        let mut prev = 0.0;
        let mut limit = end;
        let mut t = step;
        while t <= end {
            if !ok(t) {
                let (mut lo, mut hi) = (prev, t);
                for _ in 0..60 {
                    let mid = 0.5 * (lo + hi);
                    if ok(mid) {
                        lo = mid;
                    } else {
                        hi = mid;
                    }
                }
                limit = lo;
                break;
            }
            prev = t;
            t += step;
        }
        if limit < 1e-3 {
            return Err(LensError::NotMonotone);
        }
        lens.limit = limit;
        lens.limit_d = lens.radial(limit);
        Ok(lens)
    }

    pub fn model(&self) -> LensModel {
        self.model
    }

    /// The coefficients in ROS order (as many as the model takes).
    pub fn coefficients(&self) -> &[f64] {
        &self.k[..self.model.coefficients()]
    }

    /// Largest angle from the optical axis a ray may have to reach the image plane through
    /// this lens (radians): below π/2 for the perspective models, up to π for a fisheye.
    pub fn max_angle(&self) -> f64 {
        match self.model {
            LensModel::Equidistant => self.limit,
            _ => self.limit.atan(),
        }
    }

    /// The largest distorted radius (normalized) that still has a ray.
    pub fn max_distorted_radius(&self) -> f64 {
        self.limit_d
    }

    /// The radial map: distorted radius of undistorted radius `t` (perspective) or of
    /// angle `t` (fisheye).
    fn radial(&self, t: f64) -> f64 {
        let k = &self.k;
        match self.model {
            LensModel::Pinhole => t,
            LensModel::PlumbBob | LensModel::RationalPolynomial => t * self.radial_factor(t * t),
            LensModel::Equidistant => {
                let t2 = t * t;
                t * (1.0 + t2 * (k[0] + t2 * (k[1] + t2 * (k[2] + t2 * k[3]))))
            }
        }
    }

    /// d radial / dt (central difference: the map is a smooth polynomial or ratio).
    fn radial_derivative(&self, t: f64) -> f64 {
        let h = 1e-6 * t.max(1e-3);
        (self.radial(t + h) - self.radial(t - h)) / (2.0 * h)
    }

    /// (1 + k1r² + k2r⁴ + k3r⁶)/(1 + k4r² + k5r⁴ + k6r⁶) at r² = `r2`.
    fn radial_factor(&self, r2: f64) -> f64 {
        let k = &self.k;
        let num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]));
        num / self.denominator(r2)
    }

    /// The rational model's denominator 1 + k4r² + k5r⁴ + k6r⁶ (1 for the others).
    fn denominator(&self, r2: f64) -> f64 {
        let k = &self.k;
        match self.model {
            LensModel::RationalPolynomial => 1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7])),
            _ => 1.0,
        }
    }

    /// Undistorted normalized (x, y) → distorted normalized (x', y') of the perspective
    /// models.
    fn distort_xy(&self, x: f64, y: f64) -> (f64, f64) {
        let k = &self.k;
        let r2 = x * x + y * y;
        let f = self.radial_factor(r2);
        let (p1, p2) = (k[2], k[3]);
        (
            x * f + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * f + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// A camera-frame direction (any length) → distorted normalized image coordinates;
    /// `None` when the ray does not reach the image through this lens (behind a
    /// perspective camera, or past the valid domain).
    pub fn project(&self, d: &Vector3<f64>) -> Option<(f64, f64)> {
        match self.model {
            LensModel::Pinhole => (d.z > 0.0).then(|| (d.x / d.z, d.y / d.z)),
            LensModel::PlumbBob | LensModel::RationalPolynomial => {
                if d.z <= 0.0 {
                    return None;
                }
                let (x, y) = (d.x / d.z, d.y / d.z);
                if (x * x + y * y).sqrt() >= self.limit {
                    return None;
                }
                Some(self.distort_xy(x, y))
            }
            LensModel::Equidistant => {
                let rxy = (d.x * d.x + d.y * d.y).sqrt();
                let theta = rxy.atan2(d.z);
                if theta >= self.limit {
                    return None;
                }
                if rxy == 0.0 {
                    return Some((0.0, 0.0));
                }
                let s = self.radial(theta) / rxy;
                Some((d.x * s, d.y * s))
            }
        }
    }

    /// The lens in f32 for the per-frame paths (see [`LensF32`]).
    pub fn to_f32(&self) -> LensF32 {
        let mut k = [0f32; 8];
        for (d, s) in k.iter_mut().zip(self.k.iter()) {
            *d = *s as f32;
        }
        LensF32 {
            model: self.model,
            k,
            limit: self.limit as f32,
            limit_cos: self.limit.cos() as f32,
        }
    }

    /// Distorted normalized image coordinates → the unit camera-frame ray; `None` outside
    /// the valid domain.
    pub fn unproject(&self, xd: f64, yd: f64) -> Option<Vector3<f64>> {
        if !(xd.is_finite() && yd.is_finite()) {
            return None;
        }
        match self.model {
            LensModel::Pinhole => Some(Vector3::new(xd, yd, 1.0).normalize()),
            LensModel::PlumbBob | LensModel::RationalPolynomial => {
                let (x, y) = self.undistort_xy(xd, yd)?;
                Some(Vector3::new(x, y, 1.0).normalize())
            }
            LensModel::Equidistant => {
                let td = (xd * xd + yd * yd).sqrt();
                if td >= self.limit_d {
                    return None;
                }
                if td == 0.0 {
                    return Some(Vector3::z());
                }
                let theta = self.invert_radial(td)?;
                let s = theta.sin() / td;
                Some(Vector3::new(xd * s, yd * s, theta.cos()))
            }
        }
    }

    /// The unit ray of distorted normalized (xd, yd), with points past the valid domain
    /// pulled radially onto its edge first: a ray for every pixel (the outer corners of a
    /// fisheye image look along the edge of its field of view), continuous across the edge.
    pub fn unproject_clamped(&self, xd: f64, yd: f64) -> Vector3<f64> {
        if let Some(r) = self.unproject(xd, yd) {
            return r;
        }
        let rd = (xd * xd + yd * yd).sqrt();
        let s = if rd > 0.0 && rd.is_finite() {
            self.limit_d * (1.0 - 1e-9) / rd
        } else {
            0.0
        };
        self.unproject(xd * s, yd * s).unwrap_or_else(Vector3::z)
    }

    /// The angle (fisheye) or radius (perspective, radial part only) whose image radius is
    /// `td`, inside the increasing part of the map.
    fn invert_radial(&self, td: f64) -> Option<f64> {
        if td >= self.limit_d {
            return None;
        }
        let (mut lo, mut hi) = (0.0, self.limit);
        let mut t = td.min(self.limit * 0.5);
        for _ in 0..100 {
            let f = self.radial(t) - td;
            if f.abs() <= 1e-15 * (1.0 + td) {
                return Some(t);
            }
            if f > 0.0 {
                hi = t;
            } else {
                lo = t;
            }
            let d = self.radial_derivative(t);
            let next = t - f / d;
            let converged = (next - t).abs() <= 1e-14 * (1.0 + t);
            t = if next > lo && next < hi && d > 0.0 {
                next
            } else {
                0.5 * (lo + hi)
            };
            if converged {
                return Some(t);
            }
        }
        Some(t)
    }

    /// Inverts the perspective distortion (radial and tangential) by Newton's method on
    /// the 2-D map, started from the radial-only inverse.
    fn undistort_xy(&self, xd: f64, yd: f64) -> Option<(f64, f64)> {
        let rd = (xd * xd + yd * yd).sqrt();
        // Started from the radial-only inverse (clamped inside the radial bound: with the
        // tangential terms a point of the domain may lie slightly past it).
        let (mut x, mut y) = if rd > 0.0 {
            let r = self.invert_radial(rd.min(self.limit_d * (1.0 - 1e-12)))?;
            (xd * r / rd, yd * r / rd)
        } else {
            (0.0, 0.0)
        };
        for _ in 0..50 {
            let (fx, fy) = self.distort_xy(x, y);
            let (ex, ey) = (fx - xd, fy - yd);
            if ex.abs().max(ey.abs()) <= 1e-15 * (1.0 + rd) {
                break;
            }
            // Numerical Jacobian of the smooth map.
            let h = 1e-7 * (1.0 + x.abs().max(y.abs()));
            let (ax, ay) = self.distort_xy(x + h, y);
            let (bx, by) = self.distort_xy(x, y + h);
            let (j00, j10, j01, j11) = ((ax - fx) / h, (ay - fy) / h, (bx - fx) / h, (by - fy) / h);
            let det = j00 * j11 - j01 * j10;
            if det.abs() < 1e-300 {
                return None;
            }
            let dx = (j11 * ex - j01 * ey) / det;
            let dy = (j00 * ey - j10 * ex) / det;
            x -= dx;
            y -= dy;
            if dx.abs().max(dy.abs()) <= 1e-15 * (1.0 + x.abs().max(y.abs())) {
                break;
            }
        }
        if !(x.is_finite() && y.is_finite()) || (x * x + y * y).sqrt() >= self.limit {
            return None;
        }
        let (fx, fy) = self.distort_xy(x, y);
        ((fx - xd).abs().max((fy - yd).abs()) <= 1e-9 * (1.0 + rd)).then_some((x, y))
    }
}

/// [`Lens::project`] in f32 for the per-frame paths (anchor projection of every LiDAR
/// point into every camera), where f32's 1e-7 relative is far below a pixel: the same
/// formulas with the coefficients and the domain's bounds converted once, the domain
/// tested without a square root or an arctangent where possible.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LensF32 {
    model: LensModel,
    k: [f32; 8],
    /// As [`Lens`]'s `limit`: radius² bound in normalized units or the angle bound.
    limit: f32,
    /// cos of the angle bound (equidistant).
    limit_cos: f32,
}

impl LensF32 {
    /// The model.
    pub fn model(&self) -> LensModel {
        self.model
    }

    /// Camera-frame point → distorted normalized image coordinates; `None` outside the
    /// valid domain.
    #[inline]
    pub fn project(&self, x: f32, y: f32, z: f32) -> Option<(f32, f32)> {
        let (xd, yd, ok) = match self.model {
            LensModel::Pinhole => (x / z, y / z, z > 0.0),
            LensModel::PlumbBob => self.radial_lane::<false>(x, y, z),
            LensModel::RationalPolynomial => self.radial_lane::<true>(x, y, z),
            LensModel::Equidistant => self.equidistant_lane(x, y, z),
        };
        ok.then_some((xd, yd))
    }

    /// [`LensF32::project`] for radial–tangential models (`RATIONAL`: with the rational
    /// denominator), without a branch: the coordinates and whether they are in the domain
    /// (the coordinates are meaningless where not). Branch-free so that a loop over points
    /// maps to SIMD lanes (`kernels::lens_project`); the same operations as a scalar
    /// evaluation, so every lane width gives the same bits.
    #[inline(always)]
    pub fn radial_lane<const RATIONAL: bool>(&self, x: f32, y: f32, z: f32) -> (f32, f32, bool) {
        let k = &self.k;
        let iz = 1.0 / z;
        let (xn, yn) = (x * iz, y * iz);
        let r2 = xn * xn + yn * yn;
        let ok = z > 0.0 && r2 < self.limit * self.limit;
        let num = 1.0 + r2 * (k[0] + r2 * (k[1] + r2 * k[4]));
        let f = if RATIONAL {
            num / (1.0 + r2 * (k[5] + r2 * (k[6] + r2 * k[7])))
        } else {
            num
        };
        let (p1, p2) = (k[2], k[3]);
        (
            xn * f + 2.0 * p1 * xn * yn + p2 * (r2 + 2.0 * xn * xn),
            yn * f + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xn * yn,
            ok,
        )
    }

    /// [`LensF32::project`] for the equidistant fisheye, without a branch (see
    /// [`LensF32::radial_lane`]): [`LensF32::equidistant_angle`] then
    /// [`LensF32::equidistant_image`].
    #[inline(always)]
    pub fn equidistant_lane(&self, x: f32, y: f32, z: f32) -> (f32, f32, bool) {
        let (t, inv_r) = self.equidistant_angle(x, y, z);
        let (xd, yd) = self.equidistant_image(x, y, t, inv_r);
        (xd, yd, self.equidistant_domain(x, y, z))
    }

    /// Whether the ray's angle θ from the optical axis is inside the lens's domain: θ < limit
    /// compared through cosines (no square root, no arctangent).
    #[inline(always)]
    pub fn equidistant_domain(&self, x: f32, y: f32, z: f32) -> bool {
        if self.beyond_hemisphere() {
            self.equidistant_domain_in::<true>(x, y, z)
        } else {
            self.equidistant_domain_in::<false>(x, y, z)
        }
    }

    /// Whether the domain reaches past 90° from the axis (an equidistant lens wider than
    /// 180°).
    pub fn beyond_hemisphere(&self) -> bool {
        self.limit_cos < 0.0
    }

    /// [`LensF32::equidistant_domain`] with [`LensF32::beyond_hemisphere`] given (`WIDE`),
    /// so that a loop over points has no select between the two tests.
    #[inline(always)]
    pub fn equidistant_domain_in<const WIDE: bool>(&self, x: f32, y: f32, z: f32) -> bool {
        let n2 = (x * x + y * y) + z * z;
        let c = self.limit_cos;
        if WIDE {
            !(z < 0.0 && z * z > c * c * n2)
        } else {
            !(z <= 0.0 || z * z < c * c * n2)
        }
    }

    /// The first half of [`LensF32::equidistant_lane`]: the ray's angle θ from the optical
    /// axis and 1/√(x² + y²). In parts so that the anchor kernel can run them as passes over
    /// a block (`kernels::lens_project`): the whole chain in one loop is too long for the
    /// core to overlap iterations.
    #[inline(always)]
    pub fn equidistant_angle(&self, x: f32, y: f32, z: f32) -> (f32, f32) {
        let rxy = (x * x + y * y).sqrt();
        // One division for the two quotients the formula needs, min/max of (rxy, |z|) for
        // the angle and 1/rxy for the scale (the divider is what the anchor stage waits on
        // with fisheyes): a few ulps, far below the angle polynomial's 2e-6 rad.
        let (near_axis, num, den) = octant(rxy, z);
        let inv = 1.0 / (den * rxy);
        let t = angle_from_quotient(num * rxy * inv, near_axis, z);
        (t, den * inv)
    }

    /// The second half of [`LensF32::equidistant_lane`]: θ_d = θ(1 + k1θ² + … + k4θ⁸) along
    /// the ray's direction in the image plane.
    #[inline(always)]
    pub fn equidistant_image(&self, x: f32, y: f32, t: f32, inv_r: f32) -> (f32, f32) {
        let k = &self.k;
        let t2 = t * t;
        // Estrin's scheme rather than Horner's: five dependent operations after t² instead
        // of eight, on the path every LiDAR point takes through every fisheye.
        let t4 = t2 * t2;
        let td = t * ((1.0 + k[0] * t2) + t4 * ((k[1] + k[2] * t2) + t4 * k[3]));
        let s = td * inv_r;
        // On the axis (x = y = 0) the image point is the centre (s would be 0/0). The same
        // sum as the first half's, so the same zero (DAZ or not).
        let on_axis = x * x + y * y == 0.0;
        (
            if on_axis { 0.0 } else { x * s },
            if on_axis { 0.0 } else { y * s },
        )
    }
}

/// atan2(r, z) for r ≥ 0 (the angle of a ray from the optical axis, in [0, π]) without
/// libm: an odd minimax polynomial for atan on [0, 1] after folding the octant, within
/// 2e-6 rad of the exact angle (tested) — a thousandth of a pixel for any fisheye focal
/// length, at a fraction of `atan2f`'s cost on the path that runs for every LiDAR point
/// and camera. (The anchor path computes the quotient its own way: see
/// [`LensF32::equidistant_lane`].)
#[cfg(test)]
fn angle_from_axis(r: f32, z: f32) -> f32 {
    let (near_axis, num, den) = octant(r, z);
    angle_from_quotient(num / den, near_axis, z)
}

/// The octant fold of [`angle_from_axis`]: whether the ray is within 45° of the axis line,
/// and min(r, |z|), max(r, |z|). Selects rather than branches (SIMD lanes; see
/// [`LensF32::radial_lane`]).
#[inline(always)]
fn octant(r: f32, z: f32) -> (bool, f32, f32) {
    let az = z.abs();
    let near_axis = r <= az;
    (
        near_axis,
        if near_axis { r } else { az },
        if near_axis { az } else { r },
    )
}

/// [`angle_from_axis`] from the folded quotient q = min/max ∈ [0, 1].
#[inline(always)]
fn angle_from_quotient(q: f32, near_axis: bool, z: f32) -> f32 {
    use std::f32::consts::{FRAC_PI_2, PI};
    let q2 = q * q;
    // Estrin's scheme (pairs in q², then q⁴ and q⁸): four dependent operations after q²
    // where Horner's has ten, on the path that the anchor stage's latency follows.
    let q4 = q2 * q2;
    let q8 = q4 * q4;
    let a = q
        * ((0.999_977_3 + q2 * -0.332_623_5)
            + q4 * (0.193_543_5 + q2 * -0.116_432_9)
            + q8 * (0.052_653_3 + q2 * -0.011_721_2));
    // a = atan(min/max) ∈ [0, π/4]; unfold to the angle of (z, r) from +z.
    let a = if near_axis { a } else { FRAC_PI_2 - a };
    if z >= 0.0 {
        a
    } else {
        PI - a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The f32 lenses of the per-frame path against the f64 models: the same domain away
    /// from its bound, and coordinates within 1e-5 (normalized units, relative beyond 1)
    /// over directions all around the camera, for every model.
    #[test]
    fn f32_projection_matches_the_f64_model() {
        let lenses = [
            Lens::new(LensModel::PlumbBob, &[-0.12, 0.03, 0.0004, -0.0003, -0.002]).unwrap(),
            Lens::new(
                LensModel::RationalPolynomial,
                &[0.3, -0.05, 0.0002, 0.0001, 0.001, 0.35, -0.03, 0.002],
            )
            .unwrap(),
            Lens::new(LensModel::Equidistant, &[0.02, -0.004, 0.0006, -0.00005]).unwrap(),
            Lens::new(LensModel::Equidistant, &[-0.03, 0.002, 0.0, 0.0]).unwrap(),
        ];
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        for lens in lenses {
            let l32 = lens.to_f32();
            let (mut compared, mut worst) = (0, 0f64);
            for _ in 0..100_000 {
                // A direction on the sphere at a distance of 0.5–80 m.
                let (zc, az) = (2.0 * uniform() - 1.0, std::f64::consts::TAU * uniform());
                let rc = (1.0 - zc * zc).sqrt();
                let dist = 0.5 + 79.5 * uniform();
                let d = Vector3::new(rc * az.cos(), rc * az.sin(), zc) * dist;
                let want = lens.project(&d);
                let got = l32.project(d.x as f32, d.y as f32, d.z as f32);
                // The domain's bound, in the model's own measure: agreement is asked for
                // away from it (f32 rounding decides right on it).
                let theta = d.x.hypot(d.y).atan2(d.z);
                let edge = match lens.model() {
                    LensModel::Equidistant => (theta - lens.limit).abs() < 1e-4,
                    _ => {
                        d.z > 0.0
                            && (d.x.hypot(d.y) / d.z - lens.limit).abs() < 1e-4 * (1.0 + lens.limit)
                    }
                };
                match (want, got) {
                    (Some((x, y)), Some((xf, yf))) => {
                        let e = ((xf as f64 - x).abs() / (1.0 + x.abs()))
                            .max((yf as f64 - y).abs() / (1.0 + y.abs()));
                        worst = worst.max(e);
                        compared += 1;
                    }
                    (None, None) => {}
                    _ => assert!(
                        edge,
                        "{:?}: domains differ at {d:?}: {want:?} vs {got:?}",
                        lens.model()
                    ),
                }
            }
            assert!(
                compared > 10_000,
                "{:?}: only {compared} points compared",
                lens.model()
            );
            assert!(worst <= 1e-5, "{:?}: worst {worst:e}", lens.model());
        }
    }

    /// The polynomial angle against f64's atan2 over every direction of a half plane,
    /// including the octant boundaries and rays behind the camera.
    #[test]
    fn angle_from_axis_within_2e6_rad() {
        let mut worst = 0f64;
        let n = 200_000;
        for i in 0..=n {
            let t = std::f64::consts::PI * i as f64 / n as f64;
            for scale in [1e-3f64, 1.0, 37.0] {
                let (r, z) = ((t.sin() * scale) as f32, (t.cos() * scale) as f32);
                if r <= 0.0 {
                    continue;
                }
                let exact = (r as f64).atan2(z as f64);
                worst = worst.max((angle_from_axis(r, z) as f64 - exact).abs());
            }
        }
        assert!(worst <= 2e-6, "worst {worst:e} rad");
    }
}
