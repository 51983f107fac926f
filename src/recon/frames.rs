//! Reading a capture's frames into what reconstruction works on: depth, masks, the followed hand.

use std::path::Path;

use glam::DVec3;

use crate::capture::{self, HamerHand, HandFile, HandSource, Intrinsics, Manifest, MediapipeHand, frame_path};
use crate::error::{Error, Result};
use crate::io::{read_npy_f32, read_png};

/// The followed hand's perception output in one frame.
#[derive(Clone, Debug)]
pub enum HandObservation {
    /// HaMeR outputs.
    Hamer(HamerHand),
    /// MediaPipe landmarks.
    Mediapipe(MediapipeHand),
}

/// One frame of a capture.
#[derive(Clone, Debug)]
pub struct Frame {
    /// Metric depth, `height × width`, metres; NaN where invalid (0 and NaN in the file).
    pub depth: Vec<f32>,
    /// Object mask.
    pub object_mask: Vec<bool>,
    /// Hand mask, if the capture has one.
    pub hand_mask: Option<Vec<bool>>,
    /// Mask of the other known object (the target of a two-object task; when fitting the
    /// target, the grasped object): it may hide parts of this frame's object.
    pub other_mask: Option<Vec<bool>>,
    /// The followed hand, if detected.
    pub hand: Option<HandObservation>,
    /// What is missing or unusable in this frame (the frame is flagged, not dropped).
    pub flags: Vec<String>,
}

fn read_mask(path: &Path, width: usize, height: usize) -> Result<Vec<bool>> {
    let image = read_png(path)?;
    if (image.width as usize, image.height as usize) != (width, height) {
        return Err(Error::Format {
            path: path.to_path_buf(),
            message: format!("mask is {} x {}, expected {width} x {height}", image.width, image.height),
        });
    }
    Ok(image.data.chunks(image.channels as usize).map(|p| p.iter().take(3).any(|&c| c > 0)).collect())
}

impl Frame {
    /// Pixels where something known stands in front of or beside the object: the hand and the
    /// other object (`None`: neither mask exists).
    pub fn occluders(&self) -> Option<Vec<bool>> {
        match (&self.hand_mask, &self.other_mask) {
            (Some(a), Some(b)) => Some(a.iter().zip(b).map(|(a, b)| *a || *b).collect()),
            (a, b) => a.clone().or_else(|| b.clone()),
        }
    }

    /// Pixels with depth of the object's mask (or, with `other`, the other object's) that
    /// neither the hand nor the other one (the object) covers: how much of it is seen.
    pub fn seen(&self, other: bool) -> usize {
        let (mask, cover) = if other {
            match &self.other_mask {
                Some(mask) => (mask, Some(&self.object_mask)),
                None => return 0,
            }
        } else {
            (&self.object_mask, self.other_mask.as_ref())
        };
        (0..mask.len())
            .filter(|&at| {
                mask[at]
                    && cover.is_none_or(|c| !c[at])
                    && self.hand_mask.as_ref().is_none_or(|h| !h[at])
                    && self.depth[at].is_finite()
            })
            .count()
    }

    /// This frame seen for the other object: its mask becomes the object's, the object's the
    /// occluding other (fitting a static target with the object fitting machinery). `None`
    /// without an other mask.
    pub fn for_other(&self) -> Option<Frame> {
        Some(Frame {
            depth: self.depth.clone(),
            object_mask: self.other_mask.clone()?,
            hand_mask: self.hand_mask.clone(),
            other_mask: Some(self.object_mask.clone()),
            hand: None,
            flags: Vec::new(),
        })
    }
}

/// Reads frame `frame` of the capture in `dir`. A missing depth or mask file flags the frame
/// (depth all invalid, mask empty); a file of the wrong shape or content is an error naming it.
pub fn read_frame(dir: &Path, manifest: &Manifest, frame: usize) -> Result<Frame> {
    let (w, h) = (manifest.width as usize, manifest.height as usize);
    let mut flags = Vec::new();
    let depth_path = frame_path(dir, &manifest.files.depth, frame);
    let depth = if depth_path.exists() {
        let (shape, values) = read_npy_f32(&depth_path)?;
        if shape != [h, w] {
            return Err(Error::Format {
                path: depth_path,
                message: format!("depth shape {shape:?}, expected [{h}, {w}]"),
            });
        }
        values.into_iter().map(|v| if v.is_finite() && v > 0.0 { v } else { f32::NAN }).collect()
    } else {
        flags.push("depth missing".to_string());
        vec![f32::NAN; w * h]
    };
    let mask_path = frame_path(dir, &manifest.files.object_mask, frame);
    let object_mask = if mask_path.exists() {
        read_mask(&mask_path, w, h)?
    } else {
        flags.push("object mask missing".to_string());
        vec![false; w * h]
    };
    if !object_mask.iter().any(|&m| m) {
        flags.push("object mask empty".to_string());
    }
    let hand_mask = match &manifest.files.hand_mask {
        Some(pattern) => {
            let path = frame_path(dir, pattern, frame);
            if path.exists() { Some(read_mask(&path, w, h)?) } else { None }
        }
        None => None,
    };
    let hand_path = frame_path(dir, &manifest.files.hand, frame);
    let hand = if hand_path.exists() {
        let text = std::fs::read_to_string(&hand_path).map_err(|e| Error::io(&hand_path, e))?;
        let bad = |e: serde_json::Error| Error::Format { path: hand_path.clone(), message: e.to_string() };
        let right = manifest.hand.side == capture::Side::Right;
        match manifest.hand.source {
            HandSource::Hamer => serde_json::from_str::<HandFile<HamerHand>>(&text)
                .map_err(bad)?
                .hands
                .into_iter()
                .find(|hand| hand.is_right == right)
                .map(HandObservation::Hamer),
            HandSource::Mediapipe => serde_json::from_str::<HandFile<MediapipeHand>>(&text)
                .map_err(bad)?
                .hands
                .into_iter()
                .find(|hand| hand.side(manifest.hand.mediapipe_mirrored) == Some(manifest.hand.side))
                .map(HandObservation::Mediapipe),
        }
    } else {
        None
    };
    if hand.is_none() {
        flags.push("hand not detected".to_string());
    }
    let other_mask = match &manifest.files.target_mask {
        Some(pattern) => {
            let path = frame_path(dir, pattern, frame);
            if path.exists() {
                Some(read_mask(&path, w, h)?)
            } else {
                flags.push("target mask missing".to_string());
                Some(vec![false; w * h])
            }
        }
        None => None,
    };
    Ok(Frame { depth, object_mask, hand_mask, other_mask, hand, flags })
}

/// The camera-frame point of pixel centre `(i, j)` at depth `z`.
pub fn back_project(k: &Intrinsics, i: f64, j: f64, z: f64) -> DVec3 {
    DVec3::new((i - k.cx) / k.fx * z, (j - k.cy) / k.fy * z, z)
}

/// `mask` shrunk by `radius` pixels (a pixel stays if every pixel within the square does).
pub fn erode(mask: &[bool], width: usize, height: usize, radius: usize) -> Vec<bool> {
    morph(mask, width, height, radius, true)
}

/// `mask` grown by `radius` pixels.
pub fn dilate(mask: &[bool], width: usize, height: usize, radius: usize) -> Vec<bool> {
    morph(mask, width, height, radius, false)
}

fn morph(mask: &[bool], width: usize, height: usize, radius: usize, all: bool) -> Vec<bool> {
    // Separable: rows, then columns (a square structuring element). Erosion keeps a pixel if all
    // in the window are set; dilation sets it if any is.
    let window = |get: &dyn Fn(usize) -> bool, centre: usize, len: usize| {
        let (lo, hi) = (centre.saturating_sub(radius), (centre + radius).min(len - 1));
        if all { (lo..=hi).all(get) } else { (lo..=hi).any(get) }
    };
    let mut rows = vec![false; mask.len()];
    for j in 0..height {
        for i in 0..width {
            rows[j * width + i] = window(&|x| mask[j * width + x], i, width);
        }
    }
    let mut out = vec![false; mask.len()];
    for j in 0..height {
        for i in 0..width {
            out[j * width + i] = window(&|y| rows[y * width + i], j, height);
        }
    }
    out
}
