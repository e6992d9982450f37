//! Detecting a frozen camera: one that keeps delivering the same image.
//!
//! A camera whose driver or link has hung often goes on publishing its last buffer. Its
//! timestamps advance, its pixels do not. Real sensors never repeat a frame bit for bit
//! (noise changes every pixel), so a repeat of the image's content is the sign. The check
//! hashes a fixed grid of 64 × 64 pixels of each image (12 KiB of the 4.3 MB of a
//! 1600×900 frame: microseconds, no allocation) and counts consecutive repeats per camera.

use super::frame::CameraImage;
use crate::calib::MAX_CAMERAS;

/// Rows and columns of the sample grid.
const GRID: usize = 64;

/// FNV-1a over the grid's pixels (and the image size, so that a resized stream is new).
pub fn signature(img: &CameraImage<'_>) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |b: u8| {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    };
    for b in img
        .width
        .to_le_bytes()
        .into_iter()
        .chain(img.height.to_le_bytes())
    {
        eat(b);
    }
    let (w, hgt) = (img.width as usize, img.height as usize);
    if w == 0 || hgt == 0 {
        return h;
    }
    for i in 0..GRID {
        let y = i * (hgt - 1) / (GRID - 1);
        let row = &img.data[y * img.stride..y * img.stride + 3 * w];
        for j in 0..GRID {
            let x = j * (w - 1) / (GRID - 1);
            for &b in &row[3 * x..3 * x + 3] {
                eat(b);
            }
        }
    }
    h
}

/// Per camera: the last signature and how many frames in a row repeated it.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrozenTracker {
    last: [Option<u64>; MAX_CAMERAS],
    repeats: [u32; MAX_CAMERAS],
}

impl FrozenTracker {
    /// Records camera `cam`'s image signature; returns its repeats in a row so far.
    pub fn update(&mut self, cam: usize, sig: u64) -> u32 {
        if self.last[cam] == Some(sig) {
            self.repeats[cam] = self.repeats[cam].saturating_add(1);
        } else {
            self.last[cam] = Some(sig);
            self.repeats[cam] = 0;
        }
        self.repeats[cam]
    }

    /// Forgets camera `cam` (it was missing: a stream that comes back starts anew).
    pub fn reset(&mut self, cam: usize) {
        self.last[cam] = None;
        self.repeats[cam] = 0;
    }
}
