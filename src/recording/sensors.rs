//! Sensor messages into what the runtime takes: camera images as tightly packed RGB,
//! LiDAR sweeps as ego-frame points (x, y, z, intensity, ring).

use nalgebra::{Isometry3, Point3};

use super::msgs::{point_field_size, CompressedImage, Header, Image, PointCloud2};

/// Which message type a camera topic carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageKind {
    Raw,
    Compressed,
}

/// Decodes an `Image` (rgb8, bgr8, mono8) or a `CompressedImage` (jpeg, png) into `rgb`
/// (resized to fit); returns the header, width and height.
pub fn decode_image(
    kind: ImageKind,
    msg: &[u8],
    rgb: &mut Vec<u8>,
) -> Result<(Header, u32, u32), String> {
    match kind {
        ImageKind::Raw => {
            let img = Image::decode(msg).map_err(|e| e.to_string())?;
            let ch = match img.encoding {
                "rgb8" | "bgr8" => 3,
                "mono8" => 1,
                other => {
                    return Err(format!(
                        "image encoding {other:?} is not supported (rgb8, bgr8, mono8)"
                    ))
                }
            };
            let (w, h) = (img.width as usize, img.height as usize);
            if w == 0 || h == 0 {
                return Err(format!("image is {w}x{h}"));
            }
            let row = w * ch;
            let step = img.step as usize;
            let needed = step.checked_mul(h - 1).and_then(|v| v.checked_add(row));
            if step < row || needed.is_none_or(|n| img.data.len() < n) {
                return Err(format!(
                    "{}x{} {} image: step {} and {} data bytes do not hold it",
                    w,
                    h,
                    img.encoding,
                    step,
                    img.data.len()
                ));
            }
            rgb.clear();
            rgb.reserve(w * h * 3);
            for y in 0..h {
                let src = &img.data[y * step..y * step + row];
                match img.encoding {
                    "rgb8" => rgb.extend_from_slice(src),
                    "bgr8" => {
                        for p in src.chunks_exact(3) {
                            rgb.extend_from_slice(&[p[2], p[1], p[0]]);
                        }
                    }
                    _ => {
                        for &g in src {
                            rgb.extend_from_slice(&[g, g, g]);
                        }
                    }
                }
            }
            Ok((img.header, img.width, img.height))
        }
        ImageKind::Compressed => {
            let img = CompressedImage::decode(msg).map_err(|e| e.to_string())?;
            // image_transport writes e.g. "bgr8; jpeg compressed bgr8"; the pixels are what
            // the codec says, so the bytes' signature decides.
            let (w, h, px) = if img.data.starts_with(&[0xFF, 0xD8]) {
                crate::image::decode_jpeg_rgb(img.data)?
            } else if img.data.starts_with(b"\x89PNG") {
                crate::image::decode_png_rgb(img.data)?
            } else {
                return Err(format!(
                    "compressed image format {:?} is neither JPEG nor PNG",
                    img.format
                ));
            };
            *rgb = px;
            Ok((img.header, w, h))
        }
    }
}

/// Points per output row: x, y, z (ego frame, m), intensity, ring.
pub const POINT_STRIDE: usize = 5;

fn read_f32(b: &[u8], big: bool) -> f32 {
    let a = [b[0], b[1], b[2], b[3]];
    if big {
        f32::from_be_bytes(a)
    } else {
        f32::from_le_bytes(a)
    }
}

/// Appends the finite points of a PointCloud2 to `out`, in the sensor's frame (its
/// header's `frame_id`; [`to_base`] moves them). `x`, `y`, `z` must be float32;
/// `intensity` (any numeric type) is optional, and so is `ring`. Returns the header and
/// the points appended.
pub fn decode_points(msg: &[u8], out: &mut Vec<f32>) -> Result<(Header, usize), String> {
    let pc = PointCloud2::decode(msg).map_err(|e| e.to_string())?;
    let step = pc.point_step as usize;
    let field = |name: &str| pc.fields.iter().find(|f| f.name == name);
    let mut xyz = [0usize; 3];
    for (i, name) in ["x", "y", "z"].iter().enumerate() {
        let f = field(name).ok_or_else(|| format!("point cloud has no field {name:?}"))?;
        if f.datatype != super::msgs::POINT_FIELD_FLOAT32 || f.count != 1 {
            return Err(format!(
                "point field {name:?} is datatype {} × {} (float32 × 1 expected)",
                f.datatype, f.count
            ));
        }
        xyz[i] = f.offset as usize;
    }
    // Every field nexo reads must lie inside one point.
    let mut extra = Vec::new();
    for f in &pc.fields {
        let size = point_field_size(f.datatype)
            .ok_or_else(|| format!("point field {:?} has datatype {}", f.name, f.datatype))?;
        let end = f.offset as u64 + size as u64 * f.count.max(1) as u64;
        if end > step as u64 {
            return Err(format!(
                "point field {:?} ends at byte {end}, past point_step {step}",
                f.name
            ));
        }
        if (f.name == "intensity" || f.name == "ring") && f.count >= 1 {
            extra.push((f.name == "ring", f.offset as usize, f.datatype));
        }
    }
    let (w, h) = (pc.width as usize, pc.height as usize);
    let row = pc.row_step as usize;
    let needed = (row as u64) * (h as u64);
    if step == 0 || (row as u64) < (w as u64) * (step as u64) || (pc.data.len() as u64) < needed {
        return Err(format!(
            "point cloud {w}x{h}: point_step {step}, row_step {row} and {} data bytes do not hold it",
            pc.data.len()
        ));
    }
    let big = pc.is_bigendian;
    // Any PointField datatype as f32 (intensity and ring come in every width).
    let num = |b: &[u8], dt: u8| -> f32 {
        let size = point_field_size(dt).unwrap_or(8) as usize;
        let mut a = [0u8; 8];
        a[..size].copy_from_slice(&b[..size]);
        if big {
            a[..size].reverse();
        }
        let bits = u64::from_le_bytes(a);
        match dt {
            1 => bits as u8 as i8 as f32,
            2 => bits as u8 as f32,
            3 => bits as u16 as i16 as f32,
            4 => bits as u16 as f32,
            5 => bits as u32 as i32 as f32,
            6 => bits as u32 as f32,
            7 => f32::from_bits(bits as u32),
            _ => f64::from_bits(bits) as f32,
        }
    };
    let before = out.len();
    out.reserve(w * h * POINT_STRIDE);
    for y in 0..h {
        for x in 0..w {
            let p = &pc.data[y * row + x * step..y * row + (x + 1) * step];
            let v = [
                read_f32(&p[xyz[0]..], big),
                read_f32(&p[xyz[1]..], big),
                read_f32(&p[xyz[2]..], big),
            ];
            if !v.iter().all(|c| c.is_finite()) {
                continue;
            }
            let (mut intensity, mut ring) = (0.0, 0.0);
            for &(is_ring, off, dt) in &extra {
                let val = num(&p[off..], dt);
                if is_ring {
                    ring = val;
                } else {
                    intensity = val;
                }
            }
            out.extend_from_slice(&[v[0], v[1], v[2], intensity, ring]);
        }
    }
    Ok((pc.header, (out.len() - before) / POINT_STRIDE))
}

/// Moves points (rows of [`POINT_STRIDE`]) from the sensor frame into the base frame by
/// `pose` (sensor → base).
pub fn to_base(points: &mut [f32], pose: &Isometry3<f64>) {
    for p in points.chunks_exact_mut(POINT_STRIDE) {
        let q = pose * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        p[..3].copy_from_slice(&[q.x as f32, q.y as f32, q.z as f32]);
    }
}

#[cfg(test)]
mod tests {
    use super::super::msgs::{encode_image_u8, PointCloud2};
    use super::*;

    #[test]
    fn images_and_points_decode() {
        let h = Header::from_ns(3, "cam");
        let msg = encode_image_u8(&h, 2, 1, "bgr8", 3, &[1, 2, 3, 4, 5, 6]);
        let mut rgb = Vec::new();
        let (hd, w, ht) = decode_image(ImageKind::Raw, &msg, &mut rgb).unwrap();
        assert_eq!((hd.frame_id.as_str(), w, ht), ("cam", 2, 1));
        assert_eq!(rgb, [3, 2, 1, 6, 5, 4]);
        let msg = encode_image_u8(&h, 1, 1, "yuv422", 2, &[0, 0]);
        let e = decode_image(ImageKind::Raw, &msg, &mut rgb).unwrap_err();
        assert!(e.contains("yuv422"), "{e}");
        let msg = PointCloud2::encode_f32(
            &Header::from_ns(1, "lidar"),
            &["x", "y", "z", "intensity"],
            &[1.0, 2.0, 3.0, 9.0, f32::NAN, 0.0, 0.0, 1.0],
        );
        let mut pts = Vec::new();
        let pose = Isometry3::translation(0.0, 0.0, 2.0);
        let (_, n) = decode_points(&msg, &mut pts).unwrap();
        to_base(&mut pts, &pose);
        assert_eq!(n, 1);
        assert_eq!(pts, [1.0, 2.0, 5.0, 9.0, 0.0]);
    }

    #[test]
    fn big_endian_points_with_integer_intensity_and_ring() {
        use super::super::cdr::CdrWriter;
        // x y z float32, intensity uint16, ring int8, in 16-byte big-endian points.
        let mut w = CdrWriter::new();
        w.i32(0);
        w.u32(0);
        w.string("lidar");
        w.u32(1);
        w.u32(2);
        w.u32(5);
        for (name, off, dt) in [
            ("x", 0, 7),
            ("y", 4, 7),
            ("z", 8, 7),
            ("intensity", 12, 4),
            ("ring", 14, 1),
        ] {
            w.string(name);
            w.u32(off);
            w.u8(dt);
            w.u32(1);
        }
        w.bool(true);
        w.u32(16);
        w.u32(32);
        let mut data = Vec::new();
        for (x, i, r) in [(1.5f32, 300u16, -2i8), (f32::INFINITY, 1, 1)] {
            data.extend(x.to_be_bytes());
            data.extend(2.0f32.to_be_bytes());
            data.extend(3.0f32.to_be_bytes());
            data.extend(i.to_be_bytes());
            data.push(r as u8);
            data.push(0);
        }
        w.bytes(&data);
        w.bool(false);
        let mut pts = Vec::new();
        let (_, n) = decode_points(&w.finish(), &mut pts).unwrap();
        // The non-finite point is dropped.
        assert_eq!(n, 1);
        assert_eq!(pts, [1.5, 2.0, 3.0, 300.0, -2.0]);
    }
}
