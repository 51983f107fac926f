//! What the perception models would have produced from a rendered frame, errors included.
//!
//! * Depth (MoGe-2-like): a global scale error, a smooth distortion over the image, per-pixel
//!   noise, flying pixels between surfaces at depth edges, and holes (0 or NaN).
//! * Masks (SAM2-like): the visible object (the hand occludes it), boundary pixels flipped at
//!   random, and a one-pixel dilation or erosion now and then.
//! * Hands: 2-D keypoints with pixel noise; HaMeR's outputs with the weak-perspective camera of a
//!   hand of the wrong size (the depth ambiguity: a smaller hand nearer projects the same), or
//!   MediaPipe's landmarks with its mirrored handedness label; missed detections.

use glam::{DMat3, DQuat, DVec3};

use super::scene::Noise;
use crate::capture::{HamerHand, Intrinsics, MediapipeHand, Side};
use crate::rng::Rng;

/// Ids the renderer writes.
pub const OBJECT_ID: u32 = 1;
/// Hand id.
pub const HAND_ID: u32 = 2;
/// Table id.
pub const TABLE_ID: u32 = 3;
/// Room (floor and walls) id.
pub const ROOM_ID: u32 = 4;
/// Target object id (the static second object of a task).
pub const TARGET_ID: u32 = 5;

/// Per-scene perception biases, drawn once.
#[derive(Clone, Debug)]
pub struct Biases {
    /// Global depth scale.
    pub depth_scale: f64,
    /// Coarse relative distortion nodes (`WARP_ROWS × WARP_COLS`).
    pub depth_warp: Vec<f64>,
    /// Hand size the hand model assumes relative to the true hand (HaMeR / MediaPipe predict an
    /// average hand): all its 3-D joints and its weak-perspective depth scale by this.
    pub hand_size_ratio: f64,
}

const WARP_ROWS: usize = 4;
const WARP_COLS: usize = 5;

impl Biases {
    /// Draws the scene's biases.
    pub fn draw(noise: &Noise, hand_scale: f64, rng: &mut Rng) -> Biases {
        let depth_scale = noise.depth_scale.unwrap_or_else(|| 0.97 + 0.06 * rng.next_f64());
        let depth_warp = (0..WARP_ROWS * WARP_COLS).map(|_| noise.depth_warp * rng.normal()).collect();
        let predicted = 1.0 + 0.04 * rng.normal();
        Biases { depth_scale, depth_warp, hand_size_ratio: predicted / hand_scale }
    }

    fn warp(&self, u: f64, v: f64, width: u32, height: u32) -> f64 {
        let x = u / f64::from(width) * (WARP_COLS - 1) as f64;
        let y = v / f64::from(height) * (WARP_ROWS - 1) as f64;
        let (i, j) = ((x as usize).min(WARP_COLS - 2), (y as usize).min(WARP_ROWS - 2));
        let (a, b) = (x - i as f64, y - j as f64);
        let node = |i: usize, j: usize| self.depth_warp[j * WARP_COLS + i];
        (1.0 - b) * ((1.0 - a) * node(i, j) + a * node(i + 1, j))
            + b * ((1.0 - a) * node(i, j + 1) + a * node(i + 1, j + 1))
    }
}

/// The observed depth image from the true one (`height × width`, metres, 0 = nothing).
pub fn observe_depth(
    truth: &[f32],
    width: u32,
    height: u32,
    noise: &Noise,
    biases: &Biases,
    rng: &mut Rng,
) -> Vec<f32> {
    let (w, h) = (width as usize, height as usize);
    let mut depth = truth.to_vec();
    // Flying pixels: a pixel beside a depth jump takes a value between the two surfaces.
    for j in 0..h {
        for i in 0..w {
            let z = f64::from(truth[j * w + i]);
            for (di, dj) in [(1usize, 0usize), (0, 1)] {
                let (ni, nj) = (i + di, j + dj);
                if ni >= w || nj >= h {
                    continue;
                }
                let zn = f64::from(truth[nj * w + ni]);
                if (z - zn).abs() > 0.02 + 0.02 * z.min(zn) && rng.next_f64() < noise.depth_edges {
                    let t = 0.2 + 0.6 * rng.next_f64();
                    depth[j * w + i] = (z + t * (zn - z)) as f32;
                }
            }
        }
    }
    let frame_jitter = 1.0 + 0.002 * rng.normal();
    for j in 0..h {
        for i in 0..w {
            let z = f64::from(depth[j * w + i]);
            if z > 0.0 {
                let factor = biases.depth_scale
                    * frame_jitter
                    * (1.0 + biases.warp(i as f64 + 0.5, j as f64 + 0.5, width, height))
                    * (1.0 + noise.depth_noise * rng.normal());
                depth[j * w + i] = (z * factor) as f32;
            }
        }
    }
    // Holes: elliptical blobs of invalid pixels, half marked 0 and half NaN.
    let mean_area = std::f64::consts::PI * 36.0;
    let blobs = (noise.depth_holes * (w * h) as f64 / mean_area).round() as usize;
    for _ in 0..blobs {
        let (cx, cy) = (rng.next_f64() * w as f64, rng.next_f64() * h as f64);
        let (rx, ry) = (2.0 + 8.0 * rng.next_f64(), 2.0 + 8.0 * rng.next_f64());
        let value = if rng.next_f64() < 0.5 { 0.0 } else { f32::NAN };
        let (i0, i1) = ((cx - rx).max(0.0) as usize, ((cx + rx) as usize + 1).min(w));
        let (j0, j1) = ((cy - ry).max(0.0) as usize, ((cy + ry) as usize + 1).min(h));
        for j in j0..j1 {
            for i in i0..i1 {
                let (dx, dy) = ((i as f64 + 0.5 - cx) / rx, (j as f64 + 0.5 - cy) / ry);
                if dx * dx + dy * dy <= 1.0 {
                    depth[j * w + i] = value;
                }
            }
        }
    }
    depth
}

/// The observed mask (0 / 255 bytes) of instance `id`: boundary pixels flipped with probability
/// `noise.mask_boundary`, and a one-pixel dilation or erosion in a quarter of frames each.
pub fn observe_mask(ids: &[u32], width: u32, height: u32, id: u32, noise: &Noise, rng: &mut Rng) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    let inside: Vec<bool> = ids.iter().map(|&v| v == id).collect();
    let neighbours = |i: usize, j: usize| {
        [(i.wrapping_sub(1), j), (i + 1, j), (i, j.wrapping_sub(1)), (i, j + 1)]
            .into_iter()
            .filter(|&(a, b)| a < w && b < h)
    };
    let morph = rng.next_f64();
    let mut mask: Vec<bool> = (0..w * h)
        .map(|k| {
            let (i, j) = (k % w, k / w);
            if morph < 0.25 {
                inside[k] || neighbours(i, j).any(|(a, b)| inside[b * w + a])
            } else if morph < 0.5 {
                inside[k] && neighbours(i, j).all(|(a, b)| inside[b * w + a])
            } else {
                inside[k]
            }
        })
        .collect();
    let settled = mask.clone();
    for k in 0..w * h {
        let (i, j) = (k % w, k / w);
        if neighbours(i, j).any(|(a, b)| settled[b * w + a] != settled[k]) && rng.next_f64() < noise.mask_boundary {
            mask[k] = !settled[k];
        }
    }
    mask.into_iter().map(|m| if m { 255 } else { 0 }).collect()
}

/// A shaded RGB picture of the frame (colour per id, Lambert shading from the true depth's
/// normals, a little sensor noise): for people to look at; nothing downstream depends on it.
pub fn shade_rgb(
    depth: &[f32],
    ids: &[u32],
    width: u32,
    height: u32,
    k: &Intrinsics,
    object_colour: [u8; 3],
    rng: &mut Rng,
) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    let point = |i: usize, j: usize| {
        let z = f64::from(depth[j * w + i]);
        DVec3::new((i as f64 + 0.5 - k.cx) / k.fx * z, (j as f64 + 0.5 - k.cy) / k.fy * z, z)
    };
    let mut rgb = vec![0u8; w * h * 3];
    for j in 0..h {
        for i in 0..w {
            let id = ids[j * w + i];
            let base = match id {
                OBJECT_ID => object_colour,
                HAND_ID => [222, 170, 140],
                TABLE_ID => [150, 112, 80],
                ROOM_ID => [196, 198, 204],
                TARGET_ID => [96, 132, 186],
                _ => [0, 0, 0],
            };
            let (i2, j2) = ((i + 1).min(w - 1), (j + 1).min(h - 1));
            let p = point(i, j);
            let same = ids[j * w + i2] == id && ids[j2 * w + i] == id;
            let normal = if same && i2 != i && j2 != j {
                (point(i2, j) - p).cross(point(i, j2) - p).normalize_or_zero()
            } else {
                DVec3::NEG_Z
            };
            let light = (DVec3::new(0.3, -0.6, -1.0)).normalize();
            let shade = 0.35 + 0.65 * normal.dot(light).abs();
            for c in 0..3 {
                let value = f64::from(base[c]) * shade + 3.0 * rng.normal();
                rgb[(j * w + i) * 3 + c] = value.round().clamp(0.0, 255.0) as u8;
            }
        }
    }
    rgb
}

/// Projects a camera-frame point to pixels.
pub fn project(k: &Intrinsics, p: DVec3) -> [f64; 2] {
    [k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy]
}

/// The hand as the perception model sees it in one frame.
pub struct HandView<'a> {
    /// The 21 joints in the camera frame, metres.
    pub joints_cam: &'a [DVec3; 21],
    /// `cam_R_wrist`.
    pub cam_R_wrist: DQuat,
    /// Per finger joint (MANO order: index, middle, little, ring, thumb; 3 each) the rotation
    /// relative to the flat hand.
    pub finger_rotations: &'a [DMat3; 15],
    /// Which hand.
    pub side: Side,
    /// True hand scale (relative to the default hand).
    pub hand_scale: f64,
}

/// Where HaMeR puts its model origin, in the wrist frame of the default hand (MANO's origin is
/// not at the wrist either; readers must not assume `keypoints_3d[0] = 0`).
const HAMER_ORIGIN: DVec3 = DVec3::new(0.02, 0.0, 0.0);

fn mirror_x(m: DMat3) -> DMat3 {
    let flip = DMat3::from_diagonal(DVec3::new(-1.0, 1.0, 1.0));
    flip * m * flip
}

fn rows(m: DMat3) -> [[f64; 3]; 3] {
    let t = m.transpose();
    [t.x_axis.to_array(), t.y_axis.to_array(), t.z_axis.to_array()]
}

/// HaMeR's outputs for a hand: a hand `biases.hand_size_ratio` times the true size about the
/// camera centre (same projection, wrong depth), noisy 2-D keypoints in crop units around a box
/// of twice the keypoints' extent, `pred_cam` consistent with that box; left hands flipped as
/// HaMeR flips them.
pub fn hamer(view: &HandView, k: &Intrinsics, noise: &Noise, biases: &Biases, rng: &mut Rng) -> HamerHand {
    let r = biases.hand_size_ratio;
    let wrist_rotation = DMat3::from_quat(view.cam_R_wrist);
    let origin = view.joints_cam[0] + wrist_rotation * (HAMER_ORIGIN * view.hand_scale);
    let pixels: Vec<[f64; 2]> = view
        .joints_cam
        .iter()
        .map(|&p| {
            let [u, v] = project(k, p);
            [u + noise.keypoint_px * rng.normal(), v + noise.keypoint_px * rng.normal()]
        })
        .collect();
    let (lo, hi) = pixels.iter().fold(([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    });
    let box_center = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
    let box_size = 2.0 * (hi[0] - lo[0]).max(hi[1] - lo[1]).max(8.0);
    let flip = if view.side == Side::Right { 1.0 } else { -1.0 };
    let s = 2.0 * k.fx / (box_size * r * origin.z) * (1.0 + noise.hamer_scale_noise * rng.normal());
    let [ou, ov] = project(k, origin);
    let (ou, ov) = (ou + noise.keypoint_px * rng.normal(), ov + noise.keypoint_px * rng.normal());
    let pred_cam = [s, flip * (ou - box_center[0]) * 2.0 / (box_size * s), (ov - box_center[1]) * 2.0 / (box_size * s)];
    let jitter = |rng: &mut Rng| DVec3::new(rng.normal(), rng.normal(), rng.normal()) * noise.joints_3d;
    let keypoints_3d = view
        .joints_cam
        .iter()
        .map(|&p| {
            let q = (p - origin) * r + jitter(rng);
            [flip * q.x, q.y, q.z]
        })
        .collect();
    let keypoints_2d =
        pixels.iter().map(|p| [flip * (p[0] - box_center[0]) / box_size, (p[1] - box_center[1]) / box_size]).collect();
    let orient = if view.side == Side::Right { wrist_rotation } else { mirror_x(wrist_rotation) };
    let hand_pose =
        view.finger_rotations.iter().map(|&m| rows(if view.side == Side::Right { m } else { mirror_x(m) })).collect();
    let mut betas = vec![0.0; 10];
    betas[0] = (r * view.hand_scale - 1.0) / 0.04;
    HamerHand {
        is_right: view.side == Side::Right,
        global_orient: rows(orient),
        hand_pose,
        betas,
        pred_cam,
        box_center,
        box_size,
        keypoints_3d,
        keypoints_2d,
    }
}

/// MediaPipe's outputs for a hand: image landmarks (x, y normalised by the image size, z the depth
/// relative to the wrist on x's scale), world landmarks about the joints' centroid (metres, for
/// an average-size hand), and the handedness label as MediaPipe gives it (swapped when it assumes
/// a mirrored image).
pub fn mediapipe(
    view: &HandView,
    k: &Intrinsics,
    width: u32,
    height: u32,
    mirrored: bool,
    noise: &Noise,
    biases: &Biases,
    rng: &mut Rng,
) -> MediapipeHand {
    let r = biases.hand_size_ratio;
    let wrist_z = view.joints_cam[0].z;
    let image_landmarks = view
        .joints_cam
        .iter()
        .map(|&p| {
            let [u, v] = project(k, p);
            let z = (p.z - wrist_z) * k.fx / (wrist_z * f64::from(width));
            [
                (u + noise.keypoint_px * rng.normal()) / f64::from(width),
                (v + noise.keypoint_px * rng.normal()) / f64::from(height),
                z + 0.01 * rng.normal(),
            ]
        })
        .collect();
    let centroid = view.joints_cam.iter().copied().sum::<DVec3>() / 21.0;
    let world_landmarks = view
        .joints_cam
        .iter()
        .map(|&p| {
            ((p - centroid) * r + DVec3::new(rng.normal(), rng.normal(), rng.normal()) * noise.joints_3d).to_array()
        })
        .collect();
    let label_right = (view.side == Side::Right) != mirrored;
    MediapipeHand {
        handedness: if label_right { "Right" } else { "Left" }.into(),
        score: 0.85 + 0.14 * rng.next_f64(),
        image_landmarks,
        world_landmarks,
    }
}
