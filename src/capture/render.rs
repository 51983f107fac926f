//! Pictures of a capture frame for people: depth as a colour map (or the RGB image), the object
//! and hand masks as tints, and the hand's 2-D keypoints with their skeleton.

use std::path::Path;

use super::{HamerHand, HandFile, HandSource, MediapipeHand, Side, frame_path, read_manifest};
use crate::error::{Error, Result};
use crate::io::{Image8, read_npy_f32, read_png};

/// Bones of the 21-keypoint skeleton (MediaPipe / OpenPose order).
pub const BONES: [(usize, usize); 20] = [
    (0, 1),
    (1, 2),
    (2, 3),
    (3, 4),
    (0, 5),
    (5, 6),
    (6, 7),
    (7, 8),
    (0, 9),
    (9, 10),
    (10, 11),
    (11, 12),
    (0, 13),
    (13, 14),
    (14, 15),
    (15, 16),
    (0, 17),
    (17, 18),
    (18, 19),
    (19, 20),
];

/// What the picture shows underneath the overlays.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Base {
    /// Metric depth as a colour map (near = warm), invalid pixels black.
    Depth,
    /// The RGB frame (falls back to depth when the capture has none).
    Rgb,
}

/// A colour map from blue (t = 0) through green to red (t = 1).
fn colour(t: f32) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0);
    let r = (1.5 - (4.0 * t - 3.0).abs()).clamp(0.0, 1.0);
    let g = (1.5 - (4.0 * t - 2.0).abs()).clamp(0.0, 1.0);
    let b = (1.5 - (4.0 * t - 1.0).abs()).clamp(0.0, 1.0);
    [(255.0 * r) as u8, (255.0 * g) as u8, (255.0 * b) as u8]
}

fn put(image: &mut Image8, x: i64, y: i64, rgb: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < image.width && (y as u32) < image.height {
        let k = 3 * (y as usize * image.width as usize + x as usize);
        image.data[k..k + 3].copy_from_slice(&rgb);
    }
}

fn line(image: &mut Image8, a: [f64; 2], b: [f64; 2], rgb: [u8; 3]) {
    let steps = ((b[0] - a[0]).abs().max((b[1] - a[1]).abs()).ceil() as usize).clamp(1, 10_000);
    for s in 0..=steps {
        let t = s as f64 / steps as f64;
        put(image, (a[0] + t * (b[0] - a[0])).floor() as i64, (a[1] + t * (b[1] - a[1])).floor() as i64, rgb);
    }
}

/// Renders `frame` of the capture in `dir` as an RGB image.
pub fn render_frame(dir: &Path, frame: usize, base: Base) -> Result<Image8> {
    let manifest = read_manifest(dir)?;
    if frame >= manifest.frames {
        return Err(Error::InvalidValue {
            what: format!("frame {frame}"),
            problem: format!("the capture has {} frames", manifest.frames),
        });
    }
    let (w, h) = (manifest.width, manifest.height);
    let mut image = Image8 { width: w, height: h, channels: 3, data: vec![0; (w * h * 3) as usize] };
    let rgb_path = manifest.files.rgb.as_ref().map(|p| frame_path(dir, p, frame)).filter(|p| p.exists());
    match (base, rgb_path) {
        (Base::Rgb, Some(path)) => {
            let rgb = read_png(&path)?;
            if (rgb.width, rgb.height) != (w, h) {
                return Err(Error::Format {
                    path,
                    message: format!("image is {} x {}, expected {w} x {h}", rgb.width, rgb.height),
                });
            }
            for (pixel, out) in rgb.data.chunks(rgb.channels as usize).zip(image.data.chunks_mut(3)) {
                if rgb.channels >= 3 {
                    out.copy_from_slice(&pixel[..3]);
                } else {
                    out.fill(pixel[0]);
                }
            }
        }
        _ => {
            let path = frame_path(dir, &manifest.files.depth, frame);
            let (shape, depth) = read_npy_f32(&path)?;
            if shape != [h as usize, w as usize] {
                return Err(Error::Format { path, message: format!("depth shape {shape:?}, expected [{h}, {w}]") });
            }
            let valid: Vec<f32> = depth.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
            let (near, far) = valid.iter().fold((f32::INFINITY, 0f32), |(a, b), &d| (a.min(d), b.max(d)));
            for (d, out) in depth.iter().zip(image.data.chunks_mut(3)) {
                if d.is_finite() && *d > 0.0 {
                    out.copy_from_slice(&colour(1.0 - (d - near) / (far - near).max(1e-6)));
                }
            }
        }
    }
    // Masks as tints: object green, hand blue.
    for (pattern, tint) in
        [(Some(&manifest.files.object_mask), [0u8, 255, 0]), (manifest.files.hand_mask.as_ref(), [0, 0, 255])]
    {
        let Some(path) = pattern.map(|p| frame_path(dir, p, frame)).filter(|p| p.exists()) else { continue };
        let mask = read_png(&path)?;
        if (mask.width, mask.height) != (w, h) {
            return Err(Error::Format {
                path,
                message: format!("mask is {} x {}, expected {w} x {h}", mask.width, mask.height),
            });
        }
        for (m, out) in mask.data.chunks(mask.channels as usize).zip(image.data.chunks_mut(3)) {
            if m.iter().take(3).any(|&c| c > 0) {
                for (o, t) in out.iter_mut().zip(tint) {
                    *o = ((u16::from(*o) + u16::from(t)) / 2) as u8;
                }
            }
        }
    }
    // The followed hand's keypoints, in pixels.
    let hand_path = frame_path(dir, &manifest.files.hand, frame);
    if hand_path.exists() {
        let text = std::fs::read_to_string(&hand_path).map_err(|e| Error::io(&hand_path, e))?;
        let parse_error = |e: serde_json::Error| Error::Format { path: hand_path.clone(), message: e.to_string() };
        let keypoints: Option<Vec<[f64; 2]>> = match manifest.hand.source {
            HandSource::Hamer => serde_json::from_str::<HandFile<HamerHand>>(&text)
                .map_err(parse_error)?
                .hands
                .into_iter()
                .find(|hand| hand.is_right == (manifest.hand.side == Side::Right))
                .map(|hand| hand.keypoints_pixels()),
            HandSource::Mediapipe => serde_json::from_str::<HandFile<MediapipeHand>>(&text)
                .map_err(parse_error)?
                .hands
                .into_iter()
                .find(|hand| hand.side(manifest.hand.mediapipe_mirrored) == Some(manifest.hand.side))
                .map(|hand| hand.image_landmarks.iter().map(|l| [l[0] * f64::from(w), l[1] * f64::from(h)]).collect()),
        };
        if let Some(points) = keypoints.filter(|p| p.len() == 21) {
            for (a, b) in BONES {
                line(&mut image, points[a], points[b], [255, 255, 255]);
            }
            for p in &points {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        put(&mut image, p[0].floor() as i64 + dx, p[1].floor() as i64 + dy, [255, 0, 0]);
                    }
                }
            }
        }
    }
    Ok(image)
}
