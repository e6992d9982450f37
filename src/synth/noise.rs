//! Procedural value noise for the synthetic world's textures.

/// Stateless integer hash → [0, 1), for procedural textures.
#[inline]
pub fn hash01(x: i64, y: i64, z: i64, seed: u64) -> f32 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9)
        ^ seed;
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    h ^= h >> 33;
    (h >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// Smooth 2-D value noise in [0, 1).
pub fn value_noise(x: f32, y: f32, seed: u64) -> f32 {
    let (xf, yf) = (x.floor(), y.floor());
    let (ix, iy) = (xf as i64, yf as i64);
    let (fx, fy) = (x - xf, y - yf);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (sx, sy) = (s(fx), s(fy));
    let a = hash01(ix, iy, 0, seed);
    let b = hash01(ix + 1, iy, 0, seed);
    let c = hash01(ix, iy + 1, 0, seed);
    let d = hash01(ix + 1, iy + 1, 0, seed);
    let top = a + (b - a) * sx;
    let bot = c + (d - c) * sx;
    top + (bot - top) * sy
}

/// Two octaves of value noise, in [0, 1).
pub fn fbm(x: f32, y: f32, seed: u64) -> f32 {
    0.65 * value_noise(x, y, seed)
        + 0.35 * value_noise(2.03 * x + 17.0, 2.03 * y - 5.0, seed ^ 0xABCD)
}
