//! Pictures a person can open: grayscale frames as PNG, alone or tiled in a strip.

use std::io::Write;

use super::SimError;

/// Tiles `frames` (each `width × height`, grey levels in [0, 1]) left to right, `columns` per
/// row, with a 2-pixel white gutter, and encodes the result as an 8-bit grayscale PNG.
pub fn frames_png(
    frames: &[&[f32]],
    width: usize,
    height: usize,
    columns: usize,
    out: impl Write,
) -> Result<(), SimError> {
    const GUTTER: usize = 2;
    let columns = columns.clamp(1, frames.len().max(1));
    let rows = frames.len().div_ceil(columns).max(1);
    let (w, h) = (
        columns * (width + GUTTER) - GUTTER,
        rows * (height + GUTTER) - GUTTER,
    );
    let mut pixels = vec![255u8; w * h];
    for (k, frame) in frames.iter().enumerate() {
        let (ox, oy) = (
            (k % columns) * (width + GUTTER),
            (k / columns) * (height + GUTTER),
        );
        for row in 0..height {
            for col in 0..width {
                pixels[(oy + row) * w + ox + col] =
                    (frame[row * width + col].clamp(0.0, 1.0) * 255.0).round() as u8;
            }
        }
    }
    let mut encoder = png::Encoder::new(out, w as u32, h as u32);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Eight);
    let mut writer = encoder.write_header()?;
    writer.write_image_data(&pixels)?;
    Ok(writer.finish()?)
}
