//! A latency CDF as a PNG, without a plotting dependency: one curve per series (x = ms,
//! y = fraction of frames), axis ticks labelled with a tiny bitmap font, dashed lines at
//! p50 and p99 of the first series.

const W: usize = 900;
const H: usize = 420;
const L: usize = 60; // left margin
const B: usize = 40; // bottom margin
const T: usize = 20;
const R: usize = 20;

/// 3×5 glyphs for digits and '.', one u16 per glyph (row-major bits).
fn glyph(c: char) -> Option<u16> {
    Some(match c {
        '0' => 0b111_101_101_101_111,
        '1' => 0b010_110_010_010_111,
        '2' => 0b111_001_111_100_111,
        '3' => 0b111_001_111_001_111,
        '4' => 0b101_101_111_001_001,
        '5' => 0b111_100_111_001_111,
        '6' => 0b111_100_111_101_111,
        '7' => 0b111_001_010_010_010,
        '8' => 0b111_101_111_101_111,
        '9' => 0b111_101_111_001_111,
        '.' => 0b000_000_000_000_010,
        _ => return None,
    })
}

struct Canvas(Vec<u8>);

impl Canvas {
    fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        if x < W && y < H {
            self.0[(y * W + x) * 3..(y * W + x) * 3 + 3].copy_from_slice(&c);
        }
    }

    fn text(&mut self, x: usize, y: usize, s: &str, c: [u8; 3]) {
        for (k, ch) in s.chars().enumerate() {
            let Some(g) = glyph(ch) else { continue };
            for row in 0..5 {
                for col in 0..3 {
                    if g >> (14 - (row * 3 + col)) & 1 == 1 {
                        for dy in 0..2 {
                            for dx in 0..2 {
                                self.put(x + k * 8 + col * 2 + dx, y + row * 2 + dy, c);
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Writes a CDF plot of `series` (label, colour, latencies in ms) to `path`.
pub fn write_cdf(
    path: &std::path::Path,
    series: &[(&str, [u8; 3], Vec<f64>)],
) -> std::io::Result<()> {
    let mut c = Canvas(vec![255u8; W * H * 3]);
    let max = series
        .iter()
        .flat_map(|s| s.2.iter().copied())
        .fold(0f64, f64::max)
        .max(1e-3)
        * 1.05;
    let (pw, ph) = ((W - L - R) as f64, (H - T - B) as f64);
    let px = |ms: f64| L + ((ms / max) * pw) as usize;
    let py = |q: f64| T + ((1.0 - q) * ph) as usize;
    for x in L..W - R {
        c.put(x, H - B, [0, 0, 0]);
    }
    for y in T..=H - B {
        c.put(L, y, [0, 0, 0]);
    }
    for k in 0..=5 {
        let ms = max * k as f64 / 5.0;
        let x = px(ms);
        for y in H - B..H - B + 5 {
            c.put(x, y, [0, 0, 0]);
        }
        c.text(
            x.saturating_sub(12),
            H - B + 10,
            &format!("{ms:.1}"),
            [0, 0, 0],
        );
        let q = k as f64 / 5.0;
        let y = py(q);
        for x in L - 5..L {
            c.put(x, y, [0, 0, 0]);
        }
        c.text(8, y.saturating_sub(5), &format!("{q:.1}"), [0, 0, 0]);
    }
    for (si, (_, colour, data)) in series.iter().enumerate() {
        let mut v = data.clone();
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            continue;
        }
        let n = v.len() as f64;
        let mut last: Option<(usize, usize)> = None;
        for (i, ms) in v.iter().enumerate() {
            let p = (px(*ms), py((i + 1) as f64 / n));
            if let Some((x0, y0)) = last {
                // Steps: horizontal then vertical.
                for x in x0.min(p.0)..=x0.max(p.0) {
                    c.put(x, y0, *colour);
                    c.put(x, y0 + 1, *colour);
                }
                for y in y0.min(p.1)..=y0.max(p.1) {
                    c.put(p.0, y, *colour);
                    c.put(p.0 + 1, y, *colour);
                }
            }
            last = Some(p);
        }
        if si == 0 {
            for q in [0.5, 0.99] {
                let x = px(v[((n - 1.0) * q) as usize]);
                for y in (T..H - B).step_by(4) {
                    c.put(x, y, [120, 120, 120]);
                }
            }
        }
        // Legend swatch.
        for y in 0..8 {
            for x in 0..30 {
                c.put(W - R - 40 + x, T + 10 + si * 16 + y, *colour);
            }
        }
    }
    crate::image::write_png_rgb(path, W as u32, H as u32, &c.0)
}
