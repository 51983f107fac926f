//! Captions on pictures: text drawn with the bundled DejaVu Sans Mono
//! (`datasets/fonts/DejaVuSansMono.ttf`, Bitstream Vera licence beside it), compiled into the
//! binary so pictures look the same on every machine.
//!
//! Glyph outlines are rasterised by `ab_glyph` into coverage values (0…1 per pixel), which are
//! blended over the picture; there is no layout beyond one line, kerning-free (the font is
//! monospaced).

use std::sync::LazyLock;

use ab_glyph::{Font, FontRef, PxScale, ScaleFont, point};

use crate::io::Image8;

pub(super) static FONT_BYTES: &[u8] = include_bytes!("../../datasets/fonts/DejaVuSansMono.ttf");

/// The parsed font; `None` only if the bundled file were corrupt (then captions are left out
/// rather than failing a picture).
static FONT: LazyLock<Option<FontRef<'static>>> = LazyLock::new(|| FontRef::try_from_slice(FONT_BYTES).ok());

/// Width in pixels of `text` drawn at `height` pixels (the font's em height).
pub fn text_width(text: &str, height: f32) -> f32 {
    let Some(font) = FONT.as_ref() else { return 0.0 };
    let scaled = font.as_scaled(PxScale::from(height));
    text.chars().map(|c| scaled.h_advance(font.glyph_id(c))).sum()
}

/// Draws one line of `text` into the RGB `image` with its top-left corner at `(x, y)` pixels, its
/// em `height` pixels high, in `colour`; parts outside the image are clipped.
pub fn draw_text(image: &mut Image8, x: f32, y: f32, text: &str, height: f32, colour: [u8; 3]) {
    let Some(font) = FONT.as_ref() else { return };
    debug_assert_eq!(image.channels, 3);
    let scaled = font.as_scaled(PxScale::from(height));
    let baseline = y + scaled.ascent();
    let mut pen = x;
    for c in text.chars() {
        let id = font.glyph_id(c);
        let glyph = id.with_scale_and_position(PxScale::from(height), point(pen, baseline));
        pen += scaled.h_advance(id);
        let Some(outlined) = font.outline_glyph(glyph) else { continue }; // a space
        let bounds = outlined.px_bounds();
        outlined.draw(|gx, gy, coverage| {
            let (px, py) = (bounds.min.x as i64 + i64::from(gx), bounds.min.y as i64 + i64::from(gy));
            if px < 0 || py < 0 || px >= i64::from(image.width) || py >= i64::from(image.height) {
                return;
            }
            let k = 3 * (py as usize * image.width as usize + px as usize);
            let a = coverage.clamp(0.0, 1.0);
            for (channel, &ink) in image.data[k..k + 3].iter_mut().zip(&colour) {
                *channel = (f32::from(*channel) * (1.0 - a) + f32::from(ink) * a).round() as u8;
            }
        });
    }
}

/// Draws `text` on a light box (padding 3 px) so it reads over any background.
pub fn draw_label(image: &mut Image8, x: f32, y: f32, text: &str, height: f32) {
    let width = text_width(text, height);
    let (x0, y0) = ((x - 3.0).max(0.0) as u32, (y - 2.0).max(0.0) as u32);
    let x1 = ((x + width + 3.0) as u32).min(image.width);
    let y1 = ((y + height * 1.25 + 2.0) as u32).min(image.height);
    for py in y0..y1 {
        for px in x0..x1 {
            let k = 3 * (py as usize * image.width as usize + px as usize);
            for channel in &mut image.data[k..k + 3] {
                *channel = ((u16::from(*channel) + 3 * 255) / 4) as u8;
            }
        }
    }
    draw_text(image, x, y, text, height, [20, 20, 20]);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_is_drawn_where_asked_and_clipped_at_the_edges() {
        assert!(FONT.is_some(), "the bundled font parses");
        let mut image = Image8 { width: 120, height: 30, channels: 3, data: vec![255; 120 * 30 * 3] };
        draw_text(&mut image, 4.0, 4.0, "held 3.2 mm", 14.0, [0, 0, 0]);
        let dark = |x0: u32, x1: u32| {
            (0..image.height)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| image.data[3 * (y * image.width + x) as usize] < 128)
                .count()
        };
        let width = text_width("held 3.2 mm", 14.0);
        let advance = text_width("x", 14.0);
        assert!(
            (width - 11.0 * advance).abs() < 1e-3 && advance > 5.0 && advance < 10.0,
            "monospaced: {width}, {advance}"
        );
        assert!(dark(4, 4 + width as u32) > 60, "ink inside the text's box");
        assert_eq!(dark(4 + width as u32 + 2, 120), 0, "no ink after the text");
        // Off the picture: nothing drawn, nothing panics.
        draw_text(&mut image, 200.0, -40.0, "x", 14.0, [0, 0, 0]);
        draw_text(&mut image, -500.0, 10.0, "clipped", 14.0, [0, 0, 0]);
    }
}
