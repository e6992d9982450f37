//! The ROS 2 messages nexo reads from and writes to recordings, decoded from and encoded
//! to CDR field by field, and their `ros2msg` schemas (the text rosbag2 stores: the
//! message definition, then each dependency after a `MSG:` separator).

use super::cdr::{CdrError, CdrReader, CdrResult, CdrWriter};

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    pub sec: i32,
    pub nanosec: u32,
    pub frame_id: String,
}

impl Header {
    /// The stamp in nanoseconds since the epoch (0 for stamps before it).
    pub fn stamp_ns(&self) -> u64 {
        if self.sec < 0 {
            return 0;
        }
        self.sec as u64 * 1_000_000_000 + self.nanosec as u64
    }

    pub fn from_ns(ns: u64, frame_id: &str) -> Header {
        Header {
            sec: (ns / 1_000_000_000) as i32,
            nanosec: (ns % 1_000_000_000) as u32,
            frame_id: frame_id.into(),
        }
    }

    fn read(r: &mut CdrReader<'_>) -> CdrResult<Header> {
        let sec = r.i32("header.stamp.sec")?;
        let nanosec = r.u32("header.stamp.nanosec")?;
        if nanosec >= 1_000_000_000 {
            return Err(CdrError::Invalid(format!(
                "header.stamp.nanosec {nanosec} is not below 10^9"
            )));
        }
        let frame_id = r.string("header.frame_id")?.to_string();
        Ok(Header {
            sec,
            nanosec,
            frame_id,
        })
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
        w.string(&self.frame_id);
    }
}

/// The header stamp of any message that starts with a `std_msgs/Header`, without decoding
/// the rest.
pub fn peek_stamp(msg: &[u8]) -> CdrResult<u64> {
    let mut r = CdrReader::new(msg)?;
    let sec = r.i32("header.stamp.sec")?;
    let nanosec = r.u32("header.stamp.nanosec")?;
    Ok(Header {
        sec,
        nanosec,
        frame_id: String::new(),
    }
    .stamp_ns())
}

/// Decodes a 32FC1 image (ground-truth or predicted depth) into metres.
pub fn decode_image_f32(msg: &[u8]) -> Result<(Header, u32, u32, Vec<f32>), String> {
    let img = Image::decode(msg).map_err(|e| e.to_string())?;
    if img.encoding != "32FC1" {
        return Err(format!(
            "depth image encoding {:?}, expected 32FC1",
            img.encoding
        ));
    }
    let (w, h) = (img.width as usize, img.height as usize);
    let step = img.step as usize;
    if step < w * 4 || img.data.len() < step * h {
        return Err(format!(
            "{w}x{h} 32FC1 image: step {step} and {} bytes do not hold it",
            img.data.len()
        ));
    }
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let b = &img.data[y * step + x * 4..y * step + x * 4 + 4];
            let a = [b[0], b[1], b[2], b[3]];
            out.push(if img.is_bigendian != 0 {
                f32::from_be_bytes(a)
            } else {
                f32::from_le_bytes(a)
            });
        }
    }
    Ok((img.header, img.width, img.height, out))
}

/// `sensor_msgs/msg/Image`, its pixels borrowed from the message.
#[derive(Debug, Clone)]
pub struct Image<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub encoding: &'a str,
    pub is_bigendian: u8,
    pub step: u32,
    pub data: &'a [u8],
}

impl<'a> Image<'a> {
    pub fn decode(msg: &'a [u8]) -> CdrResult<Image<'a>> {
        let mut r = CdrReader::new(msg)?;
        Ok(Image {
            header: Header::read(&mut r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            encoding: r.string("encoding")?,
            is_bigendian: r.u8("is_bigendian")?,
            step: r.u32("step")?,
            data: r.bytes("data")?,
        })
    }
}

/// An Image's fields up to its pixels (`data` follows), little endian.
fn image_fields(
    header: &Header,
    width: u32,
    height: u32,
    encoding: &str,
    step: u32,
    bytes: usize,
) -> CdrWriter {
    let mut w = CdrWriter::with_capacity(bytes + 64 + header.frame_id.len());
    header.write(&mut w);
    w.u32(height);
    w.u32(width);
    w.string(encoding);
    w.u8(0);
    w.u32(step);
    w
}

/// Encodes a 32FC1 image (REP 118 depth: metres, NaN where invalid), little endian.
pub fn encode_image_f32(header: &Header, width: u32, height: u32, data: &[f32]) -> Vec<u8> {
    let mut w = image_fields(header, width, height, "32FC1", width * 4, data.len() * 4);
    w.f32_bytes(data);
    w.finish()
}

/// Encodes an 8-bit image (`rgb8`, `bgr8`, `mono8`).
pub fn encode_image_u8(
    header: &Header,
    width: u32,
    height: u32,
    encoding: &str,
    channels: u32,
    data: &[u8],
) -> Vec<u8> {
    let mut w = image_fields(
        header,
        width,
        height,
        encoding,
        width * channels,
        data.len(),
    );
    w.bytes(data);
    w.finish()
}

/// `sensor_msgs/msg/CompressedImage`.
#[derive(Debug, Clone)]
pub struct CompressedImage<'a> {
    pub header: Header,
    pub format: &'a str,
    pub data: &'a [u8],
}

impl<'a> CompressedImage<'a> {
    pub fn decode(msg: &'a [u8]) -> CdrResult<CompressedImage<'a>> {
        let mut r = CdrReader::new(msg)?;
        Ok(CompressedImage {
            header: Header::read(&mut r)?,
            format: r.string("format")?,
            data: r.bytes("data")?,
        })
    }

    pub fn encode(header: &Header, format: &str, data: &[u8]) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(data.len() + 64);
        header.write(&mut w);
        w.string(format);
        w.bytes(data);
        w.finish()
    }
}

/// `sensor_msgs/msg/CameraInfo` (binning and ROI are read and must be the identity:
/// nexo does not understand binned or cropped calibrations).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraInfo {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub distortion_model: String,
    pub d: Vec<f64>,
    pub k: [f64; 9],
    pub r: [f64; 9],
    pub p: [f64; 12],
    pub binning_x: u32,
    pub binning_y: u32,
    /// x_offset, y_offset, height, width, do_rectify.
    pub roi: (u32, u32, u32, u32, bool),
}

impl CameraInfo {
    /// The calibration of the same camera's images resized to `width`×`height` (K and P
    /// scaled with the pixel-centre convention of nexo's resize; D and R act on normalized
    /// coordinates and stay).
    pub fn resized(&self, width: u32, height: u32) -> CameraInfo {
        let sx = width as f64 / self.width.max(1) as f64;
        let sy = height as f64 / self.height.max(1) as f64;
        let mut out = self.clone();
        out.width = width;
        out.height = height;
        for (m, stride) in [(&mut out.k[..], 3), (&mut out.p[..], 4)] {
            m[0] *= sx;
            m[1] *= sx;
            m[2] = sx * (m[2] + 0.5) - 0.5;
            m[stride + 1] *= sy;
            m[stride + 2] = sy * (m[stride + 2] + 0.5) - 0.5;
        }
        // P's fourth column (Tx, Ty) is in pixels too.
        out.p[3] *= sx;
        out.p[7] *= sy;
        out
    }

    pub fn decode(msg: &[u8]) -> CdrResult<CameraInfo> {
        let mut r = CdrReader::new(msg)?;
        Ok(CameraInfo {
            header: Header::read(&mut r)?,
            height: r.u32("height")?,
            width: r.u32("width")?,
            distortion_model: r.string("distortion_model")?.to_string(),
            d: r.f64_seq("d")?,
            k: r.f64_array("k")?,
            r: r.f64_array("r")?,
            p: r.f64_array("p")?,
            binning_x: r.u32("binning_x")?,
            binning_y: r.u32("binning_y")?,
            roi: (
                r.u32("roi.x_offset")?,
                r.u32("roi.y_offset")?,
                r.u32("roi.height")?,
                r.u32("roi.width")?,
                r.bool("roi.do_rectify")?,
            ),
        })
    }

    pub fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::with_capacity(512);
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.distortion_model);
        w.f64_seq(&self.d);
        w.f64_array(&self.k);
        w.f64_array(&self.r);
        w.f64_array(&self.p);
        w.u32(self.binning_x);
        w.u32(self.binning_y);
        w.u32(self.roi.0);
        w.u32(self.roi.1);
        w.u32(self.roi.2);
        w.u32(self.roi.3);
        w.bool(self.roi.4);
        w.finish()
    }
}

/// One `sensor_msgs/msg/PointField`.
#[derive(Debug, Clone, PartialEq)]
pub struct PointField {
    pub name: String,
    pub offset: u32,
    pub datatype: u8,
    pub count: u32,
}

/// PointField datatypes and their sizes in bytes.
pub const POINT_FIELD_FLOAT32: u8 = 7;

pub fn point_field_size(datatype: u8) -> Option<u32> {
    match datatype {
        1 | 2 => Some(1),
        3 | 4 => Some(2),
        5..=7 => Some(4),
        8 => Some(8),
        _ => None,
    }
}

/// `sensor_msgs/msg/PointCloud2`, its points borrowed from the message.
#[derive(Debug, Clone)]
pub struct PointCloud2<'a> {
    pub header: Header,
    pub height: u32,
    pub width: u32,
    pub fields: Vec<PointField>,
    pub is_bigendian: bool,
    pub point_step: u32,
    pub row_step: u32,
    pub data: &'a [u8],
    pub is_dense: bool,
}

impl<'a> PointCloud2<'a> {
    pub fn decode(msg: &'a [u8]) -> CdrResult<PointCloud2<'a>> {
        let mut r = CdrReader::new(msg)?;
        let header = Header::read(&mut r)?;
        let height = r.u32("height")?;
        let width = r.u32("width")?;
        // Each field takes at least 4 + 1 + 4 + 1 + 4 bytes.
        let n = r.count("fields", 14)?;
        let mut fields = Vec::with_capacity(n);
        for _ in 0..n {
            fields.push(PointField {
                name: r.string("fields.name")?.to_string(),
                offset: r.u32("fields.offset")?,
                datatype: r.u8("fields.datatype")?,
                count: r.u32("fields.count")?,
            });
        }
        Ok(PointCloud2 {
            header,
            height,
            width,
            fields,
            is_bigendian: r.bool("is_bigendian")?,
            point_step: r.u32("point_step")?,
            row_step: r.u32("row_step")?,
            data: r.bytes("data")?,
            is_dense: r.bool("is_dense")?,
        })
    }

    /// Encodes an unorganized cloud of float32 fields, tightly packed.
    pub fn encode_f32(header: &Header, names: &[&str], points: &[f32]) -> Vec<u8> {
        let k = names.len();
        let n = points.len() / k.max(1);
        let mut w = CdrWriter::with_capacity(points.len() * 4 + 128);
        header.write(&mut w);
        w.u32(1);
        w.u32(n as u32);
        w.u32(k as u32);
        for (i, name) in names.iter().enumerate() {
            w.string(name);
            w.u32(i as u32 * 4);
            w.u8(POINT_FIELD_FLOAT32);
            w.u32(1);
        }
        w.bool(false);
        w.u32(k as u32 * 4);
        w.u32((n * k * 4) as u32);
        w.f32_bytes(&points[..n * k]);
        w.bool(true);
        w.finish()
    }
}

/// One `geometry_msgs/msg/TransformStamped`: the pose of `child` in `header.frame_id`.
#[derive(Debug, Clone, PartialEq)]
pub struct TransformStamped {
    pub header: Header,
    pub child_frame_id: String,
    pub translation: [f64; 3],
    /// x, y, z, w.
    pub rotation: [f64; 4],
}

/// `tf2_msgs/msg/TFMessage`.
pub fn decode_tf(msg: &[u8]) -> CdrResult<Vec<TransformStamped>> {
    let mut r = CdrReader::new(msg)?;
    // header (≥ 12 bytes) + child (≥ 4) + 7 float64.
    let n = r.count("transforms", 72)?;
    let mut out = Vec::with_capacity(n);
    for _ in 0..n {
        let header = Header::read(&mut r)?;
        let child_frame_id = r.string("child_frame_id")?.to_string();
        let translation = r.f64_array::<3>("transform.translation")?;
        let rotation = r.f64_array::<4>("transform.rotation")?;
        out.push(TransformStamped {
            header,
            child_frame_id,
            translation,
            rotation,
        });
    }
    Ok(out)
}

pub fn encode_tf(transforms: &[TransformStamped]) -> Vec<u8> {
    let mut w = CdrWriter::with_capacity(128 * transforms.len() + 8);
    w.u32(transforms.len() as u32);
    for t in transforms {
        t.header.write(&mut w);
        w.string(&t.child_frame_id);
        w.f64_array(&t.translation);
        w.f64_array(&t.rotation);
    }
    w.finish()
}

const SEP: &str =
    "================================================================================\n";

const HEADER_MSG: &str = "MSG: std_msgs/Header\n\
builtin_interfaces/Time stamp\n\
string frame_id\n";

const TIME_MSG: &str = "MSG: builtin_interfaces/Time\n\
int32 sec\n\
uint32 nanosec\n";

fn with_deps(main: &str, deps: &[&str]) -> String {
    let mut s = main.to_string();
    for d in deps {
        s.push_str(SEP);
        s.push_str(d);
    }
    s
}

/// The schema names and `ros2msg` texts nexo writes.
pub fn schema_text(name: &str) -> Option<String> {
    Some(match name {
        "sensor_msgs/msg/Image" => with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n\
             uint8 is_bigendian\nuint32 step\nuint8[] data\n",
            &[HEADER_MSG, TIME_MSG],
        ),
        "sensor_msgs/msg/CompressedImage" => with_deps(
            "std_msgs/Header header\nstring format\nuint8[] data\n",
            &[HEADER_MSG, TIME_MSG],
        ),
        "sensor_msgs/msg/CameraInfo" => with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n\
             float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n\
             uint32 binning_y\nRegionOfInterest roi\n",
            &[
                HEADER_MSG,
                TIME_MSG,
                "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\n\
                 uint32 height\nuint32 width\nbool do_rectify\n",
            ],
        ),
        "sensor_msgs/msg/PointCloud2" => with_deps(
            "std_msgs/Header header\nuint32 height\nuint32 width\nPointField[] fields\n\
             bool is_bigendian\nuint32 point_step\nuint32 row_step\nuint8[] data\n\
             bool is_dense\n",
            &[
                HEADER_MSG,
                TIME_MSG,
                "MSG: sensor_msgs/PointField\nuint8 INT8=1\nuint8 UINT8=2\nuint8 INT16=3\n\
                 uint8 UINT16=4\nuint8 INT32=5\nuint8 UINT32=6\nuint8 FLOAT32=7\n\
                 uint8 FLOAT64=8\nstring name\nuint32 offset\nuint8 datatype\nuint32 count\n",
            ],
        ),
        "tf2_msgs/msg/TFMessage" => with_deps(
            "geometry_msgs/TransformStamped[] transforms\n",
            &[
                "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\n\
                 string child_frame_id\nTransform transform\n",
                HEADER_MSG,
                TIME_MSG,
                "MSG: geometry_msgs/Transform\nVector3 translation\nQuaternion rotation\n",
                "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n",
                "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n",
            ],
        ),
        _ => return None,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn camera_info_and_tf_round_trip() {
        let info = CameraInfo {
            header: Header::from_ns(1_700_000_000_123_456_789, "cam_front_optical"),
            height: 900,
            width: 1600,
            distortion_model: "equidistant".into(),
            d: vec![0.1, -0.01, 0.001, 0.0],
            k: [800.0, 0.0, 800.0, 0.0, 800.0, 450.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                800.0, 0.0, 800.0, 0.0, 0.0, 800.0, 450.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            binning_x: 0,
            binning_y: 0,
            roi: (0, 0, 0, 0, false),
        };
        assert_eq!(CameraInfo::decode(&info.encode()).unwrap(), info);
        // Resized as nexo resizes cameras (pixel centres).
        let small = info.resized(288, 160);
        let cam = crate::calib::Camera {
            name: "c".into(),
            width: 1600,
            height: 900,
            fx: 800.0,
            fy: 800.0,
            cx: 800.0,
            cy: 450.0,
            rotation: nalgebra::Rotation3::identity(),
            translation: nalgebra::Vector3::zeros(),
            lens: crate::calib::Lens::PINHOLE,
        }
        .resized(288, 160);
        assert_eq!((small.width, small.height), (288, 160));
        for (a, b) in [
            (small.k[0], cam.fx),
            (small.k[2], cam.cx),
            (small.k[4], cam.fy),
            (small.k[5], cam.cy),
            (small.p[0], cam.fx),
            (small.p[2], cam.cx),
            (small.p[5], cam.fy),
            (small.p[6], cam.cy),
        ] {
            assert!((a - b).abs() < 1e-9, "{a} vs {b}");
        }
        assert_eq!(small.d, info.d);
        assert_eq!(info.header.stamp_ns(), 1_700_000_000_123_456_789);
        let t = TransformStamped {
            header: Header::from_ns(5, "base_link"),
            child_frame_id: "lidar_top".into(),
            translation: [1.0, 2.0, 3.0],
            rotation: [0.0, 0.0, 0.0, 1.0],
        };
        assert_eq!(
            decode_tf(&encode_tf(&[t.clone(), t.clone()])).unwrap(),
            vec![t.clone(), t]
        );
        let pts = [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0];
        let msg = PointCloud2::encode_f32(&Header::from_ns(1, "lidar"), &["x", "y", "z"], &pts);
        let pc = PointCloud2::decode(&msg).unwrap();
        assert_eq!((pc.width, pc.point_step, pc.fields.len()), (2, 12, 3));
        assert_eq!(pc.data.len(), 24);
        // Every prefix of a message is refused, never read past.
        for n in 0..msg.len() {
            assert!(PointCloud2::decode(&msg[..n]).is_err(), "prefix {n}");
        }
    }
}
