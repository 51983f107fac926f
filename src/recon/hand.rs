//! Hand placement: the perception output's camera-frame joints, corrected in depth by metric
//! depth at the 2-D keypoints, then smoothed without lag.
//!
//! HaMeR's translation comes from a weak-perspective camera and is ambiguous in depth (a hand of
//! the wrong size at the wrong distance projects the same); MediaPipe's world landmarks have the
//! same ambiguity once placed by their image landmarks. Scaling the whole hand about the camera
//! centre by `λ` leaves every 2-D projection unchanged, so the correction is one number per frame:
//! `λ = median_j (z_obs,j + r_j) / z_j` over joints whose keypoint sees the hand in the depth map
//! (inside the hand mask where there is one), with `r_j` the skin thickness in front of joint `j`.

use glam::DVec3;

use super::frames::{Frame, HandObservation};
use crate::capture::{HamerHand, Intrinsics, MediapipeHand};

/// The hand in one frame, before and after correction.
#[derive(Clone, Debug)]
pub struct HandEstimate {
    /// Joints in the camera frame from the perception output alone, metres.
    pub joints_raw: [DVec3; 21],
    /// 2-D keypoints, pixels.
    pub keypoints: [[f64; 2]; 21],
    /// Depth correction factor (1 when uncorrected).
    pub lambda: f64,
    /// Joints whose depth sample was used.
    pub depth_joints: usize,
}

/// Skin in front of each joint centre along the view, metres (palm, then thumb and fingers from
/// the base outwards; tips are surface points already).
pub const SKIN: [f64; 21] = [
    0.013, 0.013, 0.011, 0.009, 0.006, 0.012, 0.009, 0.008, 0.006, 0.012, 0.009, 0.008, 0.006, 0.012, 0.009, 0.008,
    0.006, 0.011, 0.008, 0.007, 0.006,
];

/// Camera-frame joints of a HaMeR hand with the full-image translation of its weak-perspective
/// camera under intrinsics `k` (left hands un-flipped).
pub fn place_hamer(hand: &HamerHand, k: &Intrinsics) -> ([DVec3; 21], [[f64; 2]; 21]) {
    let flip = if hand.is_right { 1.0 } else { -1.0 };
    let [s, tx, ty] = hand.pred_cam;
    let b = hand.box_size;
    let translation = DVec3::new(
        2.0 * (hand.box_center[0] - k.cx) / (b * s) + flip * tx,
        2.0 * (hand.box_center[1] - k.cy) / (b * s) + ty,
        2.0 * k.fx / (b * s),
    );
    let joints = std::array::from_fn(|j| {
        let p = hand.keypoints_3d[j];
        DVec3::new(flip * p[0], p[1], p[2]) + translation
    });
    let pixels = hand.keypoints_pixels();
    (joints, std::array::from_fn(|j| pixels[j]))
}

/// Camera-frame joints of a MediaPipe hand: its world landmarks translated so that they project
/// onto its image landmarks (linear least squares in the translation).
pub fn place_mediapipe(hand: &MediapipeHand, k: &Intrinsics, width: u32, height: u32) -> ([DVec3; 21], [[f64; 2]; 21]) {
    let pixels: [[f64; 2]; 21] = std::array::from_fn(|j| {
        [hand.image_landmarks[j][0] * f64::from(width), hand.image_landmarks[j][1] * f64::from(height)]
    });
    // fx (X + Tx) = (u − cx)(Z + Tz) and fy (Y + Ty) = (v − cy)(Z + Tz), for every joint.
    let mut normal = glam::DMat3::ZERO;
    let mut rhs = DVec3::ZERO;
    for j in 0..21 {
        let w = DVec3::from_array(hand.world_landmarks[j]);
        let (du, dv) = (pixels[j][0] - k.cx, pixels[j][1] - k.cy);
        for (row, value) in
            [(DVec3::new(k.fx, 0.0, -du), du * w.z - k.fx * w.x), (DVec3::new(0.0, k.fy, -dv), dv * w.z - k.fy * w.y)]
        {
            normal += glam::DMat3::from_cols(row * row.x, row * row.y, row * row.z);
            rhs += row * value;
        }
    }
    let translation = normal.inverse() * rhs;
    (std::array::from_fn(|j| DVec3::from_array(hand.world_landmarks[j]) + translation), pixels)
}

/// Hand-surface depth near pixel `(u, v)`: the median of valid depths in a 7 × 7 window inside
/// the hand mask, or without a hand mask the 30th percentile (the hand is in front of what the
/// window also catches behind it); `None` with fewer than 6 samples.
pub fn sample_depth(frame: &Frame, width: usize, height: usize, u: f64, v: f64) -> Option<f64> {
    let (ci, cj) = (u.floor() as i64, v.floor() as i64);
    let mut samples = Vec::with_capacity(49);
    for j in cj - 3..=cj + 3 {
        for i in ci - 3..=ci + 3 {
            if i < 0 || j < 0 || i >= width as i64 || j >= height as i64 {
                continue;
            }
            let at = j as usize * width + i as usize;
            if frame.hand_mask.as_ref().is_some_and(|m| !m[at]) {
                continue;
            }
            let z = frame.depth[at];
            if z.is_finite() {
                samples.push(f64::from(z));
            }
        }
    }
    if samples.len() < 6 {
        return None;
    }
    samples.sort_by(f64::total_cmp);
    let rank = if frame.hand_mask.is_some() { samples.len() / 2 } else { samples.len() * 3 / 10 };
    Some(samples[rank])
}

/// The hand of `frame`, placed and corrected in depth. `None` if the frame has no hand.
pub fn estimate(frame: &Frame, k: &Intrinsics, width: u32, height: u32) -> Option<HandEstimate> {
    let (joints_raw, keypoints) = match frame.hand.as_ref()? {
        HandObservation::Hamer(h) => place_hamer(h, k),
        HandObservation::Mediapipe(m) => place_mediapipe(m, k, width, height),
    };
    let mut ratios: Vec<f64> = (0..21)
        .filter_map(|j| {
            let z = joints_raw[j].z;
            let observed = sample_depth(frame, width as usize, height as usize, keypoints[j][0], keypoints[j][1])?;
            let ratio = (observed + SKIN[j]) / z;
            // A sample far off is the object or the background behind a thin finger.
            (z > 0.0 && (0.6..1.6).contains(&ratio)).then_some(ratio)
        })
        .collect();
    ratios.sort_by(f64::total_cmp);
    let depth_joints = ratios.len();
    let lambda = if depth_joints >= 4 { ratios[depth_joints / 2] } else { f64::NAN };
    Some(HandEstimate { joints_raw, keypoints, lambda, depth_joints })
}

/// Zero-phase smoothing of a per-frame series with gaps (`NaN`): a centred median of 5 (outliers)
/// then a centred Gaussian of σ = 1 frame (windows shrink symmetrically at the ends), each over
/// the valid neighbours only; gaps of up to
/// `max_gap` frames between valid values are filled by linear interpolation.
pub fn smooth_series(values: &[f64], max_gap: usize) -> Vec<f64> {
    let n = values.len();
    let mut filled = values.to_vec();
    let valid: Vec<usize> = (0..n).filter(|&i| values[i].is_finite()).collect();
    for pair in valid.windows(2) {
        let (a, b) = (pair[0], pair[1]);
        if b - a > 1 && b - a <= max_gap + 1 {
            for i in a + 1..b {
                let t = (i - a) as f64 / (b - a) as f64;
                filled[i] = values[a] + t * (values[b] - values[a]);
            }
        }
    }
    let median: Vec<f64> = (0..n)
        .map(|i| {
            if !filled[i].is_finite() {
                return f64::NAN;
            }
            // Symmetric windows, shrinking at the ends of the series: no lag there either.
            let half = 2.min(i).min(n - 1 - i);
            let mut w: Vec<f64> = (i - half..=i + half).map(|k| filled[k]).filter(|v| v.is_finite()).collect();
            w.sort_by(f64::total_cmp);
            w[w.len() / 2]
        })
        .collect();
    (0..n)
        .map(|i| {
            if !median[i].is_finite() {
                return f64::NAN;
            }
            let (mut sum, mut weight) = (0.0, 0.0);
            let half = 3.min(i).min(n - 1 - i);
            for k in i - half..=i + half {
                if median[k].is_finite() {
                    let d = k as f64 - i as f64;
                    let w = (-0.5 * d * d).exp();
                    sum += w * median[k];
                    weight += w;
                }
            }
            sum / weight
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn smoothing_does_not_lag_fills_short_gaps_and_drops_outliers() {
        let ramp: Vec<f64> = (0..40).map(|i| 0.01 * i as f64).collect();
        let smooth = smooth_series(&ramp, 3);
        for i in 0..40 {
            assert!((smooth[i] - ramp[i]).abs() < 1e-9, "a centred filter follows a ramp without lag: {i}");
        }
        let mut gappy = ramp.clone();
        gappy[10] = f64::NAN;
        gappy[11] = f64::NAN;
        gappy[20] = 5.0;
        for i in 30..36 {
            gappy[i] = f64::NAN;
        }
        let smooth = smooth_series(&gappy, 3);
        assert!((smooth[10] - 0.10).abs() < 1e-3 && (smooth[20] - 0.20).abs() < 0.02, "{:?}", &smooth[8..22]);
        assert!(smooth[32].is_nan(), "a long gap stays a gap");
    }
}
