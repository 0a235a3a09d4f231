//! A minimal line-plot writer (PNG): stacked panels of per-frame series, each series in
//! its own colour, on a white background with axes. No text: the caller prints what the
//! colours mean.

use std::path::Path;

use anyhow::{Context, Result};

/// One panel: series of (colour, values), with its y range from 0 to the maximum.
pub struct Panel {
    /// (RGB colour, per-frame values).
    pub series: Vec<([u8; 3], Vec<f64>)>,
}

/// Writes panels stacked vertically into a PNG.
pub fn write_png(path: &Path, panels: &[Panel], width: usize, panel_height: usize) -> Result<()> {
    let height = panel_height * panels.len().max(1);
    let mut img = vec![255u8; width * height * 3];
    let put = |img: &mut Vec<u8>, x: i64, y: i64, c: [u8; 3]| {
        if x >= 0 && y >= 0 && (x as usize) < width && (y as usize) < height {
            let o = (y as usize * width + x as usize) * 3;
            img[o..o + 3].copy_from_slice(&c);
        }
    };
    let (ml, mr, mt, mb) = (40i64, 10i64, 10i64, 20i64);
    for (p, panel) in panels.iter().enumerate() {
        let top = (p * panel_height) as i64;
        let (x0, x1) = (ml, width as i64 - mr);
        let (y0, y1) = (top + mt, top + panel_height as i64 - mb);
        for x in x0..=x1 {
            put(&mut img, x, y1, [0, 0, 0]);
        }
        for y in y0..=y1 {
            put(&mut img, x0, y, [0, 0, 0]);
        }
        let n = panel.series.iter().map(|s| s.1.len()).max().unwrap_or(0);
        let vmax = panel
            .series
            .iter()
            .flat_map(|s| s.1.iter().copied())
            .filter(|v| v.is_finite())
            .fold(0.0f64, f64::max)
            .max(1e-9);
        // Light grid at quarters.
        for q in 1..4 {
            let y = y1 - (y1 - y0) * q / 4;
            for x in (x0..=x1).step_by(4) {
                put(&mut img, x, y, [200, 200, 200]);
            }
        }
        for (colour, values) in &panel.series {
            let point = |i: usize| {
                let x = x0 + ((x1 - x0) as f64 * i as f64 / (n.max(2) - 1) as f64) as i64;
                let v = values[i].clamp(0.0, vmax);
                let y = y1 - ((y1 - y0) as f64 * v / vmax) as i64;
                (x, y)
            };
            for i in 1..values.len() {
                let ((xa, ya), (xb, yb)) = (point(i - 1), point(i));
                let steps = (xb - xa).abs().max((yb - ya).abs()).max(1);
                for s in 0..=steps {
                    let x = xa + (xb - xa) * s / steps;
                    let y = ya + (yb - ya) * s / steps;
                    put(&mut img, x, y, *colour);
                    put(&mut img, x, y + 1, *colour);
                }
            }
        }
    }
    let mut bytes = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut bytes, width as u32, height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().context("png header")?;
        w.write_image_data(&img).context("png data")?;
    }
    toch_formats::write_atomic(path, &bytes)?;
    Ok(())
}
