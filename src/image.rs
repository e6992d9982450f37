//! PNG reading/writing and depth colour maps for the CLI's visual outputs.

use std::io::BufWriter;
use std::path::Path;

/// Writes an RGB u8 image.
pub fn write_png_rgb(path: &Path, width: u32, height: u32, rgb: &[u8]) -> std::io::Result<()> {
    let file = std::fs::File::create(path)?;
    let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(std::io::Error::other)?;
    w.write_image_data(rgb).map_err(std::io::Error::other)?;
    w.finish().map_err(std::io::Error::other)
}

/// Reads a PNG file as RGB u8 (grey and RGBA are converted); returns (width, height,
/// pixels).
pub fn read_png_rgb(path: &Path) -> std::io::Result<(u32, u32, Vec<u8>)> {
    let bytes = std::fs::read(path)?;
    decode_png_rgb(&bytes).map_err(std::io::Error::other)
}

/// The largest image side decoded from memory (camera images; a header that claims more
/// is refused before anything is allocated for it).
pub const MAX_DECODED_SIDE: u32 = 8192;

fn check_side(what: &str, w: u32, h: u32) -> Result<(), String> {
    if w == 0 || h == 0 || w > MAX_DECODED_SIDE || h > MAX_DECODED_SIDE {
        return Err(format!(
            "{what}: the header says {w}x{h} (sides must be in 1..={MAX_DECODED_SIDE})"
        ));
    }
    Ok(())
}

/// Decodes a PNG in memory as RGB u8 (grey and RGBA converted, 16-bit stripped).
pub fn decode_png_rgb(bytes: &[u8]) -> Result<(u32, u32, Vec<u8>), String> {
    let mut dec = png::Decoder::new(std::io::Cursor::new(bytes));
    dec.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
    let mut reader = dec.read_info().map_err(|e| format!("PNG: {e}"))?;
    let (w, h) = (reader.info().width, reader.info().height);
    check_side("PNG", w, h)?;
    let size = reader
        .output_buffer_size()
        .ok_or_else(|| "PNG: image too large".to_string())?;
    let mut buf = vec![0; size];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("PNG: {e}"))?;
    buf.truncate(info.buffer_size());
    let (w, h) = (info.width, info.height);
    let rgb = match info.color_type {
        png::ColorType::Rgb => buf,
        png::ColorType::Rgba => buf
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect(),
        png::ColorType::Grayscale => buf.iter().flat_map(|&g| [g, g, g]).collect(),
        png::ColorType::GrayscaleAlpha => buf
            .chunks_exact(2)
            .flat_map(|p| [p[0], p[0], p[0]])
            .collect(),
        png::ColorType::Indexed => return Err("PNG: palette not expanded".into()),
    };
    Ok((w, h, rgb))
}

/// Encodes RGB u8 as PNG in memory.
pub fn encode_png_rgb(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>, String> {
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, width, height);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    enc.set_compression(png::Compression::Fast);
    let mut w = enc.write_header().map_err(|e| format!("PNG: {e}"))?;
    w.write_image_data(rgb).map_err(|e| format!("PNG: {e}"))?;
    w.finish().map_err(|e| format!("PNG: {e}"))?;
    Ok(out)
}

/// Decodes a JPEG in memory into tightly packed RGB.
pub fn decode_jpeg_rgb(bytes: &[u8]) -> Result<(u32, u32, Vec<u8>), String> {
    use zune_jpeg::zune_core::bytestream::ZCursor;
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let opts = DecoderOptions::default()
        .jpeg_set_out_colorspace(ColorSpace::RGB)
        .set_max_width(MAX_DECODED_SIDE as usize)
        .set_max_height(MAX_DECODED_SIDE as usize);
    let mut dec = zune_jpeg::JpegDecoder::new_with_options(ZCursor::new(bytes), opts);
    dec.decode_headers().map_err(|e| format!("JPEG: {e:?}"))?;
    let (hw, hh) = dec.dimensions().ok_or("JPEG: no image header")?;
    check_side("JPEG", hw as u32, hh as u32)?;
    let px = dec.decode().map_err(|e| format!("JPEG: {e:?}"))?;
    let info = dec.info().ok_or("JPEG: no image header")?;
    let (w, h) = (info.width as u32, info.height as u32);
    if px.len() != (w as usize) * (h as usize) * 3 {
        return Err(format!("JPEG: decoded {} bytes for {w}x{h} RGB", px.len()));
    }
    Ok((w, h, px))
}

/// Encodes RGB u8 as a baseline JPEG of `quality` (1–100) in memory.
pub fn encode_jpeg_rgb(
    width: u32,
    height: u32,
    rgb: &[u8],
    quality: u8,
) -> Result<Vec<u8>, String> {
    let (w, h) = (
        u16::try_from(width).map_err(|_| "JPEG: width above 65535")?,
        u16::try_from(height).map_err(|_| "JPEG: height above 65535")?,
    );
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, quality)
        .encode(rgb, w, h, jpeg_encoder::ColorType::Rgb)
        .map_err(|e| format!("JPEG: {e}"))?;
    Ok(out)
}

/// Turbo colour map (Google, polynomial approximation), t ∈ [0, 1].
pub fn turbo(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) as f64;
    let r = 0.13572138
        + t * (4.61539260
            + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
    let g = 0.09140261
        + t * (2.19418839
            + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
    let b = 0.10667330
        + t * (12.64194608
            + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
    let c = |v: f64| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
    [c(r), c(g), c(b)]
}

/// Colour-maps metric depth on a log scale from 1 m (red) to `max_depth` (blue), so that
/// near and far structure are both readable; 0 or non-finite → black.
pub fn colorize_depth(depth: &[f32], max_depth: f32) -> Vec<u8> {
    let span = max_depth.max(1.01).ln();
    depth
        .iter()
        .flat_map(|&d| {
            if d > 0.0 && d.is_finite() {
                let t = d.max(1.0).ln() / span;
                turbo(1.0 - t.clamp(0.0, 1.0))
            } else {
                [0, 0, 0]
            }
        })
        .collect()
}

/// Colour-maps an error map in [0, max] (0 → dark blue, max → red).
pub fn colorize_error(err: &[f32], max: f32) -> Vec<u8> {
    err.iter()
        .flat_map(|&e| {
            if e.is_finite() {
                turbo(e / max)
            } else {
                [0, 0, 0]
            }
        })
        .collect()
}

/// Tiles equally sized RGB images into a grid of `cols` columns.
pub fn tile(images: &[&[u8]], width: u32, height: u32, cols: usize) -> (u32, u32, Vec<u8>) {
    let cols = cols.max(1);
    let rows = images.len().div_ceil(cols);
    let (w, h) = (width as usize, height as usize);
    let (tw, th) = (w * cols, h * rows);
    let mut out = vec![0u8; tw * th * 3];
    for (k, img) in images.iter().enumerate() {
        let (r, c) = (k / cols, k % cols);
        for y in 0..h {
            let dst = ((r * h + y) * tw + c * w) * 3;
            out[dst..dst + w * 3].copy_from_slice(&img[y * w * 3..(y + 1) * w * 3]);
        }
    }
    (tw as u32, th as u32, out)
}
