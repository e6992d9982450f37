use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use super::lens::Lens;
use super::CalibError;

/// Compile-time maximum number of cameras in a rig. Fixed-capacity buffers in the runtime
/// (anchors, per-camera statistics, the C ABI's frame description) are sized by it.
pub const MAX_CAMERAS: usize = 12;
/// Longest accepted camera name, in bytes (the C ABI carries names in fixed arrays).
pub const MAX_NAME_LEN: usize = 63;

/// One camera of a rig: OpenCV intrinsics, a lens model ([`Lens`]: pinhole, radial–
/// tangential or fisheye) and the camera→ego extrinsic.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub name: String,
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Rotation camera → ego.
    pub rotation: Rotation3<f64>,
    /// Camera centre in the ego frame, metres.
    pub translation: Vector3<f64>,
    /// How rays bend before the intrinsics ([`Lens::PINHOLE`] for rectified images).
    pub lens: Lens,
}

impl Camera {
    /// Intrinsic matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// Rotation camera → ego as a unit quaternion.
    pub fn quaternion(&self) -> UnitQuaternion<f64> {
        UnitQuaternion::from_rotation_matrix(&self.rotation)
    }

    /// Ego-frame point → camera frame.
    #[inline]
    pub fn ego_to_cam(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation
            .inverse_transform_vector(&(p - self.translation))
    }

    /// Camera-frame point → ego frame.
    #[inline]
    pub fn cam_to_ego(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p + self.translation
    }

    /// Projects a camera-frame point through the lens to pixel coordinates; `None` when it
    /// has no image (behind a perspective camera, or outside the lens's valid domain).
    #[inline]
    pub fn project_cam(&self, p: &Vector3<f64>) -> Option<(f64, f64)> {
        let (x, y) = self.lens.project(p)?;
        Some((self.fx * x + self.cx, self.fy * y + self.cy))
    }

    /// The camera-frame point of pixel (u, v) at `depth` in this camera's depth quantity
    /// (z-depth, or range along the ray for a fisheye: [`Camera::depth_is_range`]); `None`
    /// for a pixel without a ray.
    #[inline]
    pub fn point_at(&self, u: f64, v: f64, depth: f64) -> Option<Vector3<f64>> {
        let r = self.ray_cam(u, v)?;
        if self.depth_is_range() {
            Some(r * depth)
        } else if r.z > 0.0 {
            Some(r * (depth / r.z))
        } else {
            None
        }
    }

    /// This camera's depth of a camera-frame point: z, or the range ‖p‖ for a fisheye.
    #[inline]
    pub fn depth_of(&self, p: &Vector3<f64>) -> f64 {
        if self.depth_is_range() {
            p.norm()
        } else {
            p.z
        }
    }

    /// Whether this camera's depth is range along the ray (fisheye lenses, whose pixels
    /// past 90° have no positive z) rather than z-depth (pinhole and radial–tangential,
    /// REP 118).
    #[inline]
    pub fn depth_is_range(&self) -> bool {
        self.lens.model().depth_is_range()
    }

    /// Unit viewing ray of pixel (u, v) in the camera frame, through the lens; `None` for a
    /// pixel outside the lens's valid domain (a fisheye's black corners).
    #[inline]
    pub fn ray_cam(&self, u: f64, v: f64) -> Option<Vector3<f64>> {
        self.lens
            .unproject((u - self.cx) / self.fx, (v - self.cy) / self.fy)
    }

    /// [`Camera::ray_cam`] with pixels outside the valid domain pulled radially onto its
    /// edge: a ray for every pixel.
    #[inline]
    pub fn ray_cam_clamped(&self, u: f64, v: f64) -> Vector3<f64> {
        self.lens
            .unproject_clamped((u - self.cx) / self.fx, (v - self.cy) / self.fy)
    }

    /// Unit viewing ray of pixel (u, v) in the ego frame (R_cam→ego · the camera ray; pixels
    /// outside the lens's domain clamped onto its edge, see [`Camera::ray_cam_clamped`]).
    #[inline]
    pub fn ray_ego(&self, u: f64, v: f64) -> Vector3<f64> {
        self.rotation * self.ray_cam_clamped(u, v)
    }

    /// Whether pixel coordinates lie inside the image (OpenCV convention: pixel centres are
    /// integers, the image covers [-0.5, W-0.5) × [-0.5, H-0.5)).
    #[inline]
    pub fn contains(&self, u: f64, v: f64) -> bool {
        u >= -0.5 && v >= -0.5 && u < self.width as f64 - 0.5 && v < self.height as f64 - 0.5
    }

    /// The same camera with images resized to `width × height`:
    /// `fx' = sx·fx`, `cx' = sx·(cx + 0.5) − 0.5` (likewise y), which keeps pixel *areas*
    /// aligned under the pixel-centre convention.
    pub fn resized(&self, width: u32, height: u32) -> Camera {
        let sx = width as f64 / self.width as f64;
        let sy = height as f64 / self.height as f64;
        Camera {
            name: self.name.clone(),
            width,
            height,
            fx: sx * self.fx,
            fy: sy * self.fy,
            cx: sx * (self.cx + 0.5) - 0.5,
            cy: sy * (self.cy + 0.5) - 0.5,
            rotation: self.rotation,
            translation: self.translation,
            lens: self.lens,
        }
    }

    /// Azimuth of the optical axis in the ego frame (radians, 0 = forward, + = left).
    pub fn yaw(&self) -> f64 {
        let z = self.rotation * Vector3::z();
        z.y.atan2(z.x)
    }

    /// Elevation of the optical axis in the ego frame (radians, + = up).
    pub fn pitch(&self) -> f64 {
        let z = self.rotation * Vector3::z();
        z.z.atan2((z.x * z.x + z.y * z.y).sqrt())
    }

    /// Horizontal field of view in radians: the angle between the rays of the left and
    /// right image borders at the principal row (through the lens; a fisheye's may exceed
    /// 180°).
    pub fn hfov(&self) -> f64 {
        let w = self.width as f64;
        let edge = |u: f64| {
            let r = self.ray_cam_clamped(u, self.cy);
            r.x.abs().atan2(r.z)
        };
        edge(-0.5) + edge(w - 0.5)
    }

    /// Checks the intrinsics (finite, positive focal lengths, non-zero size, principal point
    /// not far outside the image). The rotation is validated when it is built from a file.
    pub fn validate(&self) -> Result<(), CalibError> {
        let cam = || self.name.clone();
        if self.width == 0 {
            return Err(CalibError::ZeroSize {
                camera: cam(),
                field: "width",
            });
        }
        if self.height == 0 {
            return Err(CalibError::ZeroSize {
                camera: cam(),
                field: "height",
            });
        }
        for (field, value) in [
            ("fx", self.fx),
            ("fy", self.fy),
            ("cx", self.cx),
            ("cy", self.cy),
        ] {
            if !value.is_finite() {
                return Err(CalibError::NonFinite {
                    camera: cam(),
                    field,
                    value,
                });
            }
        }
        for (i, value) in self.translation.iter().enumerate() {
            if !value.is_finite() {
                let field = ["translation[0]", "translation[1]", "translation[2]"][i];
                return Err(CalibError::NonFinite {
                    camera: cam(),
                    field,
                    value: *value,
                });
            }
        }
        for (field, value) in [("fx", self.fx), ("fy", self.fy)] {
            if value <= 0.0 {
                return Err(CalibError::NonPositive {
                    camera: cam(),
                    field,
                    value,
                });
            }
        }
        // "Far outside": more than half an image beyond either border.
        for (field, value, size) in [("cx", self.cx, self.width), ("cy", self.cy, self.height)] {
            let s = size as f64;
            if value < -0.5 * s || value > 1.5 * s {
                return Err(CalibError::PrincipalPoint {
                    camera: cam(),
                    field,
                    value,
                    size,
                });
            }
        }
        validate_rotation_matrix(&self.name, self.rotation.matrix())?;
        // The lens must be valid over the circle inscribed in the image around the principal
        // point (pixels past it, a fisheye's corners, are outside its field of view).
        let inscribed = [
            (self.cx + 0.5) / self.fx,
            (self.width as f64 - 0.5 - self.cx) / self.fx,
            (self.cy + 0.5) / self.fy,
            (self.height as f64 - 0.5 - self.cy) / self.fy,
        ]
        .into_iter()
        .fold(f64::INFINITY, f64::min)
        .max(0.0);
        if inscribed >= self.lens.max_distorted_radius() {
            return Err(CalibError::LensDomain {
                camera: cam(),
                model: self.lens.model().name(),
                radius: inscribed,
                limit: self.lens.max_distorted_radius(),
            });
        }
        Ok(())
    }
}

/// Checks that `r` is a proper rotation: ‖RᵀR − I‖_F ≤ 1e-4 and det(R) = +1 (within 1e-4).
pub(crate) fn validate_rotation_matrix(camera: &str, r: &Matrix3<f64>) -> Result<(), CalibError> {
    if let Some(v) = r.iter().find(|v| !v.is_finite()) {
        return Err(CalibError::NonFinite {
            camera: camera.into(),
            field: "rotation",
            value: *v,
        });
    }
    let error = (r.transpose() * r - Matrix3::identity()).norm();
    if error > 1e-4 {
        return Err(CalibError::NotOrthonormal {
            camera: camera.into(),
            error,
        });
    }
    let det = r.determinant();
    if (det - 1.0).abs() > 1e-4 {
        return Err(CalibError::Determinant {
            camera: camera.into(),
            det,
        });
    }
    Ok(())
}

/// Builds a rotation from a quaternion given as w, x, y, z (nuScenes order). Norms within
/// 1e-3 of 1 are renormalized; q and −q give the same rotation.
pub(crate) fn rotation_from_wxyz(camera: &str, q: [f64; 4]) -> Result<Rotation3<f64>, CalibError> {
    if let Some(v) = q.iter().find(|v| !v.is_finite()) {
        return Err(CalibError::NonFinite {
            camera: camera.into(),
            field: "rotation",
            value: *v,
        });
    }
    let quat = nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]);
    let norm = quat.norm();
    if (norm - 1.0).abs() > 1e-3 {
        return Err(CalibError::QuaternionNorm {
            camera: camera.into(),
            norm,
        });
    }
    Ok(UnitQuaternion::from_quaternion(quat).to_rotation_matrix())
}

/// Builds a rotation from 9 row-major numbers, validating orthonormality and handedness.
pub(crate) fn rotation_from_rows(camera: &str, m: &[f64]) -> Result<Rotation3<f64>, CalibError> {
    if m.len() != 9 {
        return Err(CalibError::Arity {
            camera: camera.into(),
            field: "rotation_matrix",
            expected: 9,
            got: m.len(),
        });
    }
    let r = Matrix3::from_row_slice(m);
    validate_rotation_matrix(camera, &r)?;
    // Re-orthonormalize the tiny residual so downstream inverse() == transpose().
    Ok(Rotation3::from_matrix(&r))
}

/// A validated set of cameras.
#[derive(Debug, Clone, PartialEq)]
pub struct Rig {
    pub cameras: Vec<Camera>,
}

impl Rig {
    /// Validates every camera and the rig as a whole.
    pub fn new(cameras: Vec<Camera>) -> Result<Rig, CalibError> {
        let rig = Rig { cameras };
        rig.validate()?;
        Ok(rig)
    }

    pub fn validate(&self) -> Result<(), CalibError> {
        if self.cameras.is_empty() {
            return Err(CalibError::NoCameras);
        }
        if self.cameras.len() > MAX_CAMERAS {
            return Err(CalibError::TooManyCameras {
                count: self.cameras.len(),
                max: MAX_CAMERAS,
            });
        }
        for (index, cam) in self.cameras.iter().enumerate() {
            if cam.name.is_empty() || cam.name.len() > MAX_NAME_LEN {
                return Err(CalibError::BadName {
                    index,
                    name: cam.name.clone(),
                    max: MAX_NAME_LEN,
                });
            }
            if self.cameras[..index].iter().any(|c| c.name == cam.name) {
                return Err(CalibError::DuplicateName {
                    camera: cam.name.clone(),
                });
            }
            cam.validate()?;
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.cameras.len()
    }

    pub fn is_empty(&self) -> bool {
        self.cameras.is_empty()
    }

    /// Every camera resized to the same network input size.
    pub fn resized(&self, width: u32, height: u32) -> Rig {
        Rig {
            cameras: self
                .cameras
                .iter()
                .map(|c| c.resized(width, height))
                .collect(),
        }
    }

    /// Adjacent camera pairs (i, j) around the vehicle: cameras sorted by yaw, each joined
    /// to the next in the ring. One pair for two cameras, none for one.
    pub fn adjacent_pairs(&self) -> Vec<(usize, usize)> {
        let mut order: Vec<usize> = (0..self.cameras.len()).collect();
        order.sort_by(|&a, &b| self.cameras[a].yaw().total_cmp(&self.cameras[b].yaw()));
        match order.len() {
            0 | 1 => Vec::new(),
            2 => vec![(order[0], order[1])],
            n => (0..n).map(|i| (order[i], order[(i + 1) % n])).collect(),
        }
    }

    /// Whether two rigs have the same camera count and native image sizes (the runtime's
    /// tensors are shaped by those; intrinsics and extrinsics may differ).
    pub fn same_layout(&self, other: &Rig) -> bool {
        self.cameras.len() == other.cameras.len()
            && self
                .cameras
                .iter()
                .zip(&other.cameras)
                .all(|(a, b)| a.width == b.width && a.height == b.height)
    }
}
