//! Ego-Ray Positional Encoding tables (paper eq. 1–4).
//!
//! For a network input of W×H pixels cut into P×P patches, patch (r, c) has its centre at
//! `u = c·P + (P−1)/2`, `v = r·P + (P−1)/2` (input pixels, OpenCV pixel-centre convention).
//! Its ego-frame ray is `R_cam→ego · K'⁻¹[u, v, 1]ᵀ`, normalized, where K' is the camera's
//! intrinsic matrix rescaled to W×H; then `θ = atan2(r_y, r_x)` (azimuth, 0 = forward,
//! + = left, wraps at ±π behind the car) and `φ = atan2(r_z, √(r_x² + r_y²))` (elevation).
//!
//! # Fourier features γ(θ, φ) — the shared definition
//! With the octave frequencies `ω_k = 2^k`, k = 0..[`FOURIER_OCTAVES`]:
//! ```text
//! γ = [ sin(ω_k θ) for k ] ++ [ cos(ω_k θ) for k ] ++ [ sin(ω_k φ) for k ] ++ [ cos(ω_k φ) for k ]
//! ```
//! giving [`FOURIER_DIM`] = 4·L features. Integer frequencies keep γ continuous across the
//! θ = ±π seam behind the car. The highest frequency (32) stays below the Nyquist limit of
//! the patch grid (~4° between patch centres at the shipped size). The features are
//! computed in f64 and stored as f32. `python/nexo_model/erpe.py` implements the same
//! definition; both sides are checked against `tests/data/fourier_vectors.json`.
//!
//! The table depends only on calibration: the runtime computes it once per rig, never per
//! frame.

use crate::calib::Rig;

/// Number of octaves L of the Fourier features.
pub const FOURIER_OCTAVES: usize = 6;
/// Feature width F = 4·L.
pub const FOURIER_DIM: usize = 4 * FOURIER_OCTAVES;

/// Frequency of octave k.
#[inline]
pub fn fourier_frequency(k: usize) -> f64 {
    (1u64 << k) as f64
}

/// Writes γ(θ, φ) into `out[..FOURIER_DIM]`.
#[inline]
pub fn fourier_features(theta: f64, phi: f64, out: &mut [f32]) {
    const L: usize = FOURIER_OCTAVES;
    let out = &mut out[..FOURIER_DIM];
    for k in 0..L {
        let w = fourier_frequency(k);
        let (st, ct) = (w * theta).sin_cos();
        let (sp, cp) = (w * phi).sin_cos();
        out[k] = st as f32;
        out[L + k] = ct as f32;
        out[2 * L + k] = sp as f32;
        out[3 * L + k] = cp as f32;
    }
}

/// Patch layout of the network input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PatchGrid {
    pub width: u32,
    pub height: u32,
    pub patch: u32,
}

/// Why a patch grid is not usable.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("input size {width}x{height} is not a positive multiple of patch {patch}")]
pub struct GridError {
    pub width: u32,
    pub height: u32,
    pub patch: u32,
}

impl PatchGrid {
    pub fn new(width: u32, height: u32, patch: u32) -> Result<PatchGrid, GridError> {
        if patch == 0
            || width == 0
            || height == 0
            || !width.is_multiple_of(patch)
            || !height.is_multiple_of(patch)
        {
            return Err(GridError {
                width,
                height,
                patch,
            });
        }
        Ok(PatchGrid {
            width,
            height,
            patch,
        })
    }

    pub fn cols(&self) -> usize {
        (self.width / self.patch) as usize
    }

    pub fn rows(&self) -> usize {
        (self.height / self.patch) as usize
    }

    /// Patches per camera, N.
    pub fn len(&self) -> usize {
        self.rows() * self.cols()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Centre of patch `i` (row-major) in input pixels.
    #[inline]
    pub fn centre(&self, i: usize) -> (f64, f64) {
        let p = self.patch as f64;
        let (r, c) = (i / self.cols(), i % self.cols());
        (
            c as f64 * p + (p - 1.0) / 2.0,
            r as f64 * p + (p - 1.0) / 2.0,
        )
    }
}

/// (θ, φ) of an ego-frame direction.
#[inline]
pub fn spherical(r: &nalgebra::Vector3<f64>) -> (f64, f64) {
    (r.y.atan2(r.x), r.z.atan2((r.x * r.x + r.y * r.y).sqrt()))
}

/// Writes the (θ, φ) table [V, N, 2] for `rig` (native calibration) at `grid`.
pub fn write_angles(rig: &Rig, grid: &PatchGrid, out: &mut [f32]) {
    let n = grid.len();
    assert_eq!(
        out.len(),
        rig.len() * n * 2,
        "angle table has the wrong size"
    );
    for (v, cam) in rig.cameras.iter().enumerate() {
        let cam = cam.resized(grid.width, grid.height);
        for i in 0..n {
            let (u, vv) = grid.centre(i);
            let (theta, phi) = spherical(&cam.ray_ego(u, vv));
            out[(v * n + i) * 2] = theta as f32;
            out[(v * n + i) * 2 + 1] = phi as f32;
        }
    }
}

/// The unit ego-frame ray of every patch centre [V·N] for `rig` at `grid` (the rays the
/// angles are taken of).
pub fn rays(rig: &Rig, grid: &PatchGrid) -> Vec<[f64; 3]> {
    let n = grid.len();
    let mut out = Vec::with_capacity(rig.len() * n);
    for cam in &rig.cameras {
        let cam = cam.resized(grid.width, grid.height);
        for i in 0..n {
            let (u, v) = grid.centre(i);
            let r = cam.ray_ego(u, v);
            let r = r / r.norm().max(f64::MIN_POSITIVE);
            out.push([r.x, r.y, r.z]);
        }
    }
    out
}

/// The (θ, φ) table [V, N, 2] as a new vector.
pub fn angles(rig: &Rig, grid: &PatchGrid) -> Vec<f32> {
    let mut out = vec![0.0; rig.len() * grid.len() * 2];
    write_angles(rig, grid, &mut out);
    out
}

/// Writes the Fourier feature table [V, N, F] for `rig` at `grid` — the input of the
/// model's `MLP_ray` (`models/erpe_mlp.onnx`).
pub fn write_features(rig: &Rig, grid: &PatchGrid, out: &mut [f32]) {
    let n = grid.len();
    assert_eq!(
        out.len(),
        rig.len() * n * FOURIER_DIM,
        "feature table has the wrong size"
    );
    for (v, cam) in rig.cameras.iter().enumerate() {
        let cam = cam.resized(grid.width, grid.height);
        for i in 0..n {
            let (u, vv) = grid.centre(i);
            let (theta, phi) = spherical(&cam.ray_ego(u, vv));
            let o = (v * n + i) * FOURIER_DIM;
            fourier_features(theta, phi, &mut out[o..o + FOURIER_DIM]);
        }
    }
}

/// The Fourier feature table [V, N, F] as a new vector.
pub fn features(rig: &Rig, grid: &PatchGrid) -> Vec<f32> {
    let mut out = vec![0.0; rig.len() * grid.len() * FOURIER_DIM];
    write_features(rig, grid, &mut out);
    out
}
