//! Minimal NumPy `.npy` (format 1.0) reader and writer for little-endian f32, f64 and u8
//! arrays: the exchange format with the Python model tools and with users' notebooks.

use std::io::{self, Read, Write};
use std::path::Path;

/// Element types nexo exchanges.
pub trait NpyElement: Copy + Default {
    const DESCR: &'static str;
    fn write_le(v: &[Self], w: &mut dyn Write) -> io::Result<()>;
    fn read_le(bytes: &[u8]) -> Vec<Self>;
    const SIZE: usize;
}

impl NpyElement for f32 {
    const DESCR: &'static str = "<f4";
    const SIZE: usize = 4;
    fn write_le(v: &[f32], w: &mut dyn Write) -> io::Result<()> {
        let mut buf = Vec::with_capacity(v.len() * 4);
        for x in v {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        w.write_all(&buf)
    }
    fn read_le(bytes: &[u8]) -> Vec<f32> {
        bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    }
}

impl NpyElement for f64 {
    const DESCR: &'static str = "<f8";
    const SIZE: usize = 8;
    fn write_le(v: &[f64], w: &mut dyn Write) -> io::Result<()> {
        let mut buf = Vec::with_capacity(v.len() * 8);
        for x in v {
            buf.extend_from_slice(&x.to_le_bytes());
        }
        w.write_all(&buf)
    }
    fn read_le(bytes: &[u8]) -> Vec<f64> {
        bytes
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
            .collect()
    }
}

impl NpyElement for u8 {
    const DESCR: &'static str = "|u1";
    const SIZE: usize = 1;
    fn write_le(v: &[u8], w: &mut dyn Write) -> io::Result<()> {
        w.write_all(v)
    }
    fn read_le(bytes: &[u8]) -> Vec<u8> {
        bytes.to_vec()
    }
}

fn header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_s = if shape.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut dict = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    // magic(6) + version(2) + len(2) + dict + '\n' padded to a multiple of 64.
    let total = 10 + dict.len() + 1;
    dict.push_str(&" ".repeat((64 - total % 64) % 64));
    dict.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    out
}

/// Writes `data` with `shape` (C order) to `w`.
pub fn write<T: NpyElement>(w: &mut dyn Write, shape: &[usize], data: &[T]) -> io::Result<()> {
    let n: usize = shape.iter().product();
    if n != data.len() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            "npy: shape does not match data length",
        ));
    }
    w.write_all(&header(T::DESCR, shape))?;
    T::write_le(data, w)
}

/// Writes an `.npy` file.
pub fn save<T: NpyElement>(path: &Path, shape: &[usize], data: &[T]) -> io::Result<()> {
    let mut f = io::BufWriter::new(std::fs::File::create(path)?);
    write(&mut f, shape, data)?;
    f.flush()
}

/// Reads an `.npy` byte buffer of element type `T`; returns (shape, data).
pub fn parse<T: NpyElement>(bytes: &[u8]) -> io::Result<(Vec<usize>, Vec<T>)> {
    let bad = |m: &str| io::Error::new(io::ErrorKind::InvalidData, format!("npy: {m}"));
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("not an .npy file"));
    }
    let (hlen, start): (usize, usize) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (
            u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
            12,
        ),
        _ => return Err(bad("unsupported version")),
    };
    let end = start
        .checked_add(hlen)
        .filter(|e| *e <= bytes.len())
        .ok_or_else(|| bad("truncated header"))?;
    let h = std::str::from_utf8(&bytes[start..end]).map_err(|_| bad("header is not text"))?;
    if !h.contains(&format!("'descr': '{}'", T::DESCR)) {
        return Err(bad(&format!("expected dtype {}, header {h:?}", T::DESCR)));
    }
    if h.contains("'fortran_order': True") {
        return Err(bad("fortran order is not supported"));
    }
    let s = h.find("'shape': (").ok_or_else(|| bad("no shape"))? + 10;
    let e = h[s..].find(')').ok_or_else(|| bad("bad shape"))? + s;
    let shape: Vec<usize> = h[s..e]
        .split(',')
        .map(str::trim)
        .filter(|t| !t.is_empty())
        .map(|t| t.parse().map_err(|_| bad("bad shape")))
        .collect::<Result<_, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, d| a.checked_mul(*d))
        .ok_or_else(|| bad("shape overflows"))?;
    let body = &bytes[end..];
    if body.len() != n * T::SIZE {
        return Err(bad(&format!(
            "data has {} bytes, shape needs {}",
            body.len(),
            n * T::SIZE
        )));
    }
    Ok((shape, T::read_le(body)))
}

/// Reads an `.npy` file of element type `T`.
pub fn load<T: NpyElement>(path: &Path) -> io::Result<(Vec<usize>, Vec<T>)> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)?.read_to_end(&mut bytes)?;
    parse(&bytes)
}
