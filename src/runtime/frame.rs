//! What a caller hands the runtime per frame, and where depth comes back.

use crate::calib::Rig;
use crate::error::{Error, Result};

/// Byte order of an 8-bit, 3-channel image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum PixelFormat {
    Rgb8 = 0,
    Bgr8 = 1,
}

/// Whether a camera delivered an image this frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraState {
    Present,
    /// The camera failed, is unplugged or did not deliver in time: the frame goes on with
    /// the others. Its image is blank to the network (zeros after normalization), it gets
    /// no anchors, and its depth comes back NaN with confidence 0.
    Missing,
}

/// One camera's image at its native size, borrowed from the caller.
#[derive(Debug, Clone, Copy)]
pub struct CameraImage<'a> {
    pub data: &'a [u8],
    pub width: u32,
    pub height: u32,
    /// Bytes from one row to the next (≥ 3·width).
    pub stride: usize,
    pub format: PixelFormat,
    pub state: CameraState,
}

impl<'a> CameraImage<'a> {
    /// A tightly packed RGB image.
    pub fn rgb(data: &'a [u8], width: u32, height: u32) -> CameraImage<'a> {
        CameraImage {
            data,
            width,
            height,
            stride: width as usize * 3,
            format: PixelFormat::Rgb8,
            state: CameraState::Present,
        }
    }

    /// A camera without an image this frame: no bytes, zero size.
    pub fn missing() -> CameraImage<'static> {
        CameraImage {
            data: &[],
            width: 0,
            height: 0,
            stride: 0,
            format: PixelFormat::Rgb8,
            state: CameraState::Missing,
        }
    }

    pub fn is_missing(&self) -> bool {
        self.state == CameraState::Missing
    }

    /// Checks size, stride and buffer length against the camera it claims to be.
    pub fn validate(&self, camera: usize, name: &str, width: u32, height: u32) -> Result<()> {
        if self.is_missing() {
            // A missing camera carries nothing: bytes or a size would contradict its state.
            if !self.data.is_empty() || self.width != 0 || self.height != 0 {
                return Err(Error::Shape(format!(
                    "camera {camera} ({name}): marked missing but carries {} bytes of a {}x{} image",
                    self.data.len(),
                    self.width,
                    self.height
                )));
            }
            return Ok(());
        }
        if (self.width, self.height) != (width, height) {
            return Err(Error::Shape(format!(
                "camera {camera} ({name}): image is {}x{}, the rig says {width}x{height}",
                self.width, self.height
            )));
        }
        let row = width as usize * 3;
        if self.stride < row {
            return Err(Error::Shape(format!(
                "camera {camera} ({name}): stride {} is below 3·width = {row}",
                self.stride
            )));
        }
        let needed = self.stride * (height as usize - 1) + row;
        if self.data.len() < needed {
            return Err(Error::Capacity {
                what: "camera image bytes",
                needed,
                got: self.data.len(),
            });
        }
        Ok(())
    }
}

/// Views of tightly packed RGB images, one per camera of `rig` (rig order), the cameras
/// listed in `missing` marked missing — for tools and tests (it allocates the list).
pub fn rgb_views<'a>(images: &'a [Vec<u8>], rig: &Rig, missing: &[usize]) -> Vec<CameraImage<'a>> {
    images
        .iter()
        .zip(&rig.cameras)
        .enumerate()
        .map(|(i, (img, c))| {
            if missing.contains(&i) {
                CameraImage::missing()
            } else {
                CameraImage::rgb(img, c.width, c.height)
            }
        })
        .collect()
}

/// A frame: every camera of the rig (in rig order), the LiDAR sweep in the ego frame
/// (`lidar_stride` f32 per point: x, y, z, then optionally intensity and ring), the
/// capture time and, for a streaming network, the ego pose (world → ego; without one the
/// frame runs as a reset frame, [`super::StreamStatus::NoPose`]).
#[derive(Debug, Clone, Copy)]
pub struct FrameView<'a> {
    pub cameras: &'a [CameraImage<'a>],
    pub lidar: &'a [f32],
    pub lidar_stride: usize,
    pub timestamp_us: u64,
    pub ego_pose: Option<super::EgoPose>,
}

impl FrameView<'_> {
    pub fn validate(&self, rig: &Rig) -> Result<()> {
        if self.cameras.len() != rig.len() {
            return Err(Error::Shape(format!(
                "frame has {} camera images, the rig has {} cameras",
                self.cameras.len(),
                rig.len()
            )));
        }
        for (i, (img, cam)) in self.cameras.iter().zip(&rig.cameras).enumerate() {
            img.validate(i, &cam.name, cam.width, cam.height)?;
        }
        if self.cameras.iter().all(CameraImage::is_missing) {
            return Err(Error::NoCameras);
        }
        if self.lidar_stride < 3 {
            return Err(Error::Shape(format!(
                "LiDAR stride {} is below 3 floats (x, y, z)",
                self.lidar_stride
            )));
        }
        if !self.lidar.len().is_multiple_of(self.lidar_stride) {
            return Err(Error::Shape(format!(
                "LiDAR buffer of {} floats is not a whole number of {}-float points",
                self.lidar.len(),
                self.lidar_stride
            )));
        }
        Ok(())
    }
}

/// Caller-owned outputs. `depth` and `confidence` are [V, H, W] at the network size in rig
/// camera order; `native_depth`, when given, receives every camera's depth resampled
/// (bilinear) to its native size, cameras concatenated in rig order.
pub struct DepthOut<'a> {
    pub depth: &'a mut [f32],
    pub confidence: Option<&'a mut [f32]>,
    pub native_depth: Option<&'a mut [f32]>,
}
