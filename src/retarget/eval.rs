//! Retargeting quality and speed on synthetic human motion: per-finger keypoint errors, limit
//! violations and frame-to-frame jumps (`vm-engine eval retarget`), and the motion the benchmark
//! times.

use glam::DVec3;
use serde::Serialize;

use super::{RetargetOptions, Retargeter};
use crate::error::Result;
use crate::human::{FINGERS, HandShape, HumanHand, Side};
use crate::robot::Hand;

/// A smooth human hand motion of `frames` frames at 30 fps: the human hand model (scaled by
/// `scale`) with every finger joint following its own slow sinusoid inside its limits (periods of
/// 1.5–4 s) and the wrist drifting and turning, seeded.
pub fn synthetic_motion(frames: usize, scale: f64, seed: u64) -> Result<Vec<[DVec3; 21]>> {
    let hand = HumanHand::new(&HandShape::default().scaled(scale), Side::Right)?;
    let mut rng = crate::rng::Rng::new(seed);
    let limits = hand.model.actuated_limits();
    let names = hand.model.actuated_names();
    let phases: Vec<(f64, f64)> =
        names.iter().map(|_| (rng.next_f64() * std::f64::consts::TAU, 1.5 + 2.5 * rng.next_f64())).collect();
    Ok((0..frames)
        .map(|f| {
            let t = f as f64 / 30.0;
            let q: Vec<f64> = names
                .iter()
                .zip(&limits)
                .zip(&phases)
                .map(|((name, (lo, hi)), (phase, period))| {
                    let wave = (std::f64::consts::TAU * t / period + phase).sin();
                    match *name {
                        "wrist_tx" => 0.1 * wave,
                        "wrist_ty" => 0.05 * wave,
                        "wrist_tz" => 0.4 + 0.05 * wave,
                        n if n.starts_with("wrist_r") => 0.6 * wave,
                        _ => {
                            // Stay 5 % inside the limits: human joints rarely sit at them.
                            let (lo, hi) = (lo + 0.05 * (hi - lo), hi - 0.05 * (hi - lo));
                            lo + (hi - lo) * 0.5 * (1.0 + wave)
                        }
                    }
                })
                .collect();
            hand.keypoints(&q)
        })
        .collect())
}

/// Retargeting statistics of one hand over some sequences.
#[derive(Clone, Debug, Serialize)]
pub struct RetargetReport {
    /// Hand name.
    pub hand: String,
    /// Frames solved.
    pub frames: usize,
    /// Mean keypoint error per finger (thumb … little; `None` where the hand has none), metres.
    pub finger_error: [Option<f64>; 5],
    /// Mean wrist keypoint error, metres.
    pub wrist_error: Option<f64>,
    /// Joint values outside their limits (must be 0).
    pub limit_violations: usize,
    /// Largest frame-to-frame change of a finger joint, radians (or metres, prismatic).
    pub max_joint_jump: f64,
    /// 99th percentile of the per-frame largest finger-joint change.
    pub p99_joint_jump: f64,
    /// Mean iterations per frame.
    pub mean_iterations: f64,
}

/// Retargets `sequences` onto `hand` (position mode, its keypoint map) and reports.
pub fn report(
    hand: &Hand,
    sequences: &[Vec<Option<[DVec3; 21]>>],
    options: &RetargetOptions,
) -> Result<RetargetReport> {
    let solver = Retargeter::for_hand(hand, options.clone())?;
    let rest = hand.model.configuration(&Default::default())?;
    let solved = solver.solve_batch(sequences, &rest)?;
    let limits = hand.model.actuated_limits();
    let names = hand.model.actuated_names();
    let finger_joint: Vec<bool> = names.iter().map(|n| !n.starts_with("wrist_")).collect();
    let (mut sums, mut counts) = ([0.0; 6], [0usize; 6]);
    let (mut violations, mut frames, mut iterations) = (0, 0, 0usize);
    let mut jumps = Vec::new();
    for sequence in &solved {
        let mut last: Option<&Vec<f64>> = None;
        for solution in sequence.iter().flatten() {
            frames += 1;
            iterations += solution.iterations;
            for (k, &h) in solver.human_indices().iter().enumerate() {
                let group = if h == 0 { 5 } else { (h - 1) / 4 };
                sums[group] += solution.errors[k];
                counts[group] += 1;
            }
            violations += solution.q.iter().zip(&limits).filter(|(v, (lo, hi))| **v < *lo || **v > *hi).count();
            if let Some(previous) = last {
                let jump = solution
                    .q
                    .iter()
                    .zip(previous)
                    .zip(&finger_joint)
                    .filter(|(_, finger)| **finger)
                    .map(|((a, b), _)| (a - b).abs())
                    .fold(0.0, f64::max);
                jumps.push(jump);
            }
            last = Some(&solution.q);
        }
    }
    jumps.sort_by(f64::total_cmp);
    let mean = |g: usize| (counts[g] > 0).then(|| sums[g] / counts[g] as f64);
    Ok(RetargetReport {
        hand: hand.model.name.clone(),
        frames,
        finger_error: [mean(0), mean(1), mean(2), mean(3), mean(4)],
        wrist_error: mean(5),
        limit_violations: violations,
        max_joint_jump: jumps.last().copied().unwrap_or(0.0),
        p99_joint_jump: jumps.get(jumps.len() * 99 / 100).copied().unwrap_or(0.0),
        mean_iterations: iterations as f64 / frames.max(1) as f64,
    })
}

/// The reports as a table.
pub fn format_reports(reports: &[RetargetReport]) -> String {
    use std::fmt::Write;
    let mut out = format!("{:<14} {:>7}", "hand", "frames");
    for f in FINGERS {
        let _ = write!(out, " {:>9}", format!("{f} mm"));
    }
    let _ = writeln!(out, " {:>9} {:>6} {:>10} {:>10} {:>6}", "wrist mm", "viol", "max jump", "p99 jump", "iters");
    let mm = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}", 1e3 * v));
    for r in reports {
        let _ = write!(out, "{:<14} {:>7}", r.hand, r.frames);
        for e in r.finger_error {
            let _ = write!(out, " {:>9}", mm(e));
        }
        let _ = writeln!(
            out,
            " {:>9} {:>6} {:>10.3} {:>10.3} {:>6.1}",
            mm(r.wrist_error),
            r.limit_violations,
            r.max_joint_jump,
            r.p99_joint_jump,
            r.mean_iterations
        );
    }
    out
}
