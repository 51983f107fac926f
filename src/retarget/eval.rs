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
    let mut headers = vec!["hand".to_string(), "frames".into()];
    headers.extend(FINGERS.iter().map(|f| format!("{f} mm")));
    headers.extend(["wrist mm", "viol", "max jump rad", "p99 jump rad", "iters"].map(String::from));
    let mut table = crate::table::Table::new(headers);
    let mm = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.1}", 1e3 * v));
    for r in reports {
        let mut cells = vec![r.hand.clone(), r.frames.to_string()];
        cells.extend(r.finger_error.iter().map(|e| mm(*e)));
        cells.extend([
            mm(r.wrist_error),
            r.limit_violations.to_string(),
            format!("{:.3}", r.max_joint_jump),
            format!("{:.3}", r.p99_joint_jump),
            format!("{:.1}", r.mean_iterations),
        ]);
        table.row(cells);
    }
    table.legend(
        "FINGER mm, wrist mm: keypoint error; viol: frames with a joint past its limits; max, p99 jump: \
         largest and 99th-percentile joint change between frames; iters: solver iterations per frame",
    );
    table.to_string()
}

/// A fast, varied human hand motion of `frames` frames at 30 fps, as a real hand moves: key
/// poses — open, fist, the thumb opposing each finger in turn (a pinch), and random poses over
/// the whole joint ranges — each reached in 0.13–0.4 s (smoothstep) and held 0.1–0.4 s, while the
/// wrist turns at up to about 2 rad/s and translates; seeded.
pub fn varied_motion(frames: usize, scale: f64, seed: u64) -> Result<Vec<[DVec3; 21]>> {
    let hand = HumanHand::new(&HandShape::default().scaled(scale), Side::Right)?;
    let mut rng = crate::rng::Rng::new(seed);
    let names = hand.model.actuated_names();
    let limits = hand.model.actuated_limits();
    let finger_indices: Vec<usize> = (0..names.len()).filter(|&i| !names[i].starts_with("wrist_")).collect();
    let index_of = |name: &str| names.iter().position(|n| *n == name);
    // A key pose: finger joint values by configuration index (the wrist is separate).
    let pose = |kind: usize, rng: &mut crate::rng::Rng| -> Vec<f64> {
        let mut q = vec![0.0; names.len()];
        hand.model.clamp(&mut q);
        let set = |q: &mut Vec<f64>, name: &str, fraction: f64| {
            if let Some(i) = index_of(name) {
                let (lo, hi) = limits[i];
                q[i] = lo + (hi - lo) * fraction;
            }
        };
        match kind {
            0 => {} // open
            1 => {
                // fist
                for finger in FINGERS {
                    for joint in ["mcp", "pip", "dip", "cmc", "ip"] {
                        set(&mut q, &format!("{finger}_{joint}"), 0.9);
                    }
                }
            }
            2..=5 => {
                // thumb opposing finger kind − 1 (index … little)
                let finger = FINGERS[kind - 1];
                set(&mut q, "thumb_abduction", 0.95);
                set(&mut q, "thumb_cmc", 0.75);
                set(&mut q, "thumb_mcp", 0.5);
                set(&mut q, "thumb_ip", 0.45);
                set(&mut q, &format!("{finger}_mcp"), 0.65 + 0.05 * kind as f64);
                set(&mut q, &format!("{finger}_pip"), 0.55);
                set(&mut q, &format!("{finger}_dip"), 0.35);
            }
            _ => {
                for &i in &finger_indices {
                    let (lo, hi) = limits[i];
                    q[i] = lo + (hi - lo) * rng.next_f64();
                }
            }
        }
        q
    };
    let smoothstep = |x: f64| x * x * (3.0 - 2.0 * x);
    let mut out = Vec::with_capacity(frames);
    let mut from = pose(0, &mut rng);
    let wrist_phases: Vec<(f64, f64)> =
        (0..6).map(|_| (rng.next_f64() * std::f64::consts::TAU, 1.2 + 1.8 * rng.next_f64())).collect();
    while out.len() < frames {
        let kind = (rng.next_f64() * 8.0) as usize;
        let to = pose(kind, &mut rng);
        let moving = (4.0 + 8.0 * rng.next_f64()) as usize;
        let holding = (3.0 + 9.0 * rng.next_f64()) as usize;
        for step in 0..moving + holding {
            if out.len() >= frames {
                break;
            }
            let s = smoothstep(((step + 1) as f64 / moving as f64).min(1.0));
            let t = out.len() as f64 / 30.0;
            let mut q: Vec<f64> = from.iter().zip(&to).map(|(a, b)| a + (b - a) * s).collect();
            for (k, name) in crate::robot::WRIST_JOINTS.iter().enumerate() {
                if let Some(i) = index_of(name) {
                    let (phase, period) = wrist_phases[k];
                    let wave = (std::f64::consts::TAU * t / period + phase).sin();
                    q[i] = match k {
                        0 => 0.1 * wave,
                        1 => 0.06 * wave,
                        2 => 0.4 + 0.05 * wave,
                        // amplitude 0.6 rad at periods of 1.2–3 s: up to about 3 rad/s
                        _ => 0.6 * wave,
                    };
                }
            }
            out.push(hand.keypoints(&q));
        }
        from = to;
    }
    Ok(out)
}

/// The three objectives on a bundled-style hand description: position (every mapped keypoint),
/// vector (wrist to every mapped fingertip and PIP / thumb IP) and DexPilot (wrist and
/// fingertips, thumb first), each with `options`.
pub fn objectives<'a>(hand: &'a Hand, options: &RetargetOptions) -> Result<Vec<(&'static str, Retargeter<'a>)>> {
    use super::Mode;
    let points: Vec<(usize, DVec3)> = hand.keypoints.iter().map(|k| (k.link, k.offset)).collect();
    let frame_of = |index: usize| hand.keypoints.iter().position(|k| k.index == index);
    let wrist = frame_of(0).ok_or_else(|| crate::error::Error::InvalidValue {
        what: format!("hand {:?}", hand.model.name),
        problem: "has no wrist keypoint (0) for vector and DexPilot retargeting".into(),
    })?;
    let tips: Vec<usize> = [4usize, 8, 12, 16, 20].into_iter().filter(|&t| frame_of(t).is_some()).collect();
    let middles: Vec<usize> = [3usize, 6, 10, 14, 18].into_iter().filter(|&t| frame_of(t).is_some()).collect();
    let pairs: Vec<(usize, usize, usize, usize)> =
        tips.iter().chain(&middles).filter_map(|&h| frame_of(h).map(|f| (wrist, f, 0, h))).collect();
    let pilot_frames: Vec<usize> = std::iter::once(0).chain(tips.iter().copied()).collect();
    let pilot_points: Vec<(usize, DVec3)> =
        pilot_frames.iter().filter_map(|&h| frame_of(h).map(|f| points[f])).collect();
    Ok(vec![
        ("position", Retargeter::for_hand(hand, options.clone())?),
        ("vector", Retargeter::with_mode(&hand.model, points.clone(), Mode::Vector { pairs }, options.clone())?),
        (
            "dexpilot",
            Retargeter::with_mode(&hand.model, pilot_points, Mode::DexPilot { human: pilot_frames }, options.clone())?,
        ),
    ])
}

/// The optimality gap of one objective on some sequences: per frame, the objective of the
/// warm-started sequence solution against the best of `starts` cold starts on the same frame
/// (the same DexPilot projection state), both without the temporal term, as an equivalent RMS
/// residual `sqrt(2 · cost / Σ weights)` in metres (the Huber loss is `d² / 2` below its
/// threshold, so this is the RMS keypoint or vector error there). Positive: the sequence is worse.
#[derive(Clone, Debug, Serialize)]
pub struct GapReport {
    /// Hand name.
    pub hand: String,
    /// Objective: `position`, `vector` or `dexpilot`.
    pub mode: String,
    /// Frames compared.
    pub frames: usize,
    /// Median gap, metres.
    pub median: f64,
    /// 95th percentile of the gap, metres.
    pub p95: f64,
    /// Frames where the sequence is more than 1 mm worse.
    pub worse_than_1mm: usize,
    /// Median equivalent RMS residual of the sequence solution, metres.
    pub median_residual: f64,
    /// Sequence frames solved per second (single thread).
    pub frames_per_second: f64,
    /// Every frame's gap, metres, sequences one after the other.
    #[serde(skip)]
    pub per_frame: Vec<f64>,
}

/// [`GapReport`] of `solver` on `sequences` (each solved from `q_rest`), `starts` cold starts
/// per frame.
pub fn optimality_gap(
    name: &str,
    solver: &Retargeter,
    sequences: &[Vec<[DVec3; 21]>],
    q_rest: &[f64],
    starts: u64,
) -> Result<GapReport> {
    use rayon::prelude::*;
    let equivalent = |solution: &super::Solution, targets: &[DVec3; 21], state: &super::PilotState| {
        let (cost, weights) = solver.objective(solution, targets, state);
        (2.0 * cost / weights).sqrt()
    };
    let mut seconds = 0.0;
    let mut solved = 0usize;
    let mut per_frame: Vec<(f64, f64)> = Vec::new();
    for frames in sequences {
        // The sequence as `solve_sequence` runs it, keeping each frame's projection state.
        let started = std::time::Instant::now();
        let mut states = Vec::with_capacity(frames.len());
        let mut solutions = Vec::with_capacity(frames.len());
        let mut state = super::PilotState::default();
        let mut previous: Option<Vec<f64>> = None;
        let mut memory = crate::robot::ik::SequenceMemory::default();
        for targets in frames {
            states.push(state.clone());
            let solution = solver.sequence_step(targets, previous.as_deref(), q_rest, &mut state, &mut memory)?;
            previous = Some(solution.q.clone());
            solutions.push(solution);
        }
        seconds += started.elapsed().as_secs_f64();
        solved += frames.len();
        let gaps: Vec<(f64, f64)> = (0..frames.len())
            .into_par_iter()
            .map(|f| -> Result<(f64, f64)> {
                let mut cold_state = states[f].clone();
                let cold = solver.solve_from_starts(&frames[f], q_rest, starts, &mut cold_state)?;
                let warm = equivalent(&solutions[f], &frames[f], &states[f]);
                Ok((warm - equivalent(&cold, &frames[f], &states[f]), warm))
            })
            .collect::<Result<_>>()?;
        per_frame.extend(gaps);
    }
    let in_order: Vec<f64> = per_frame.iter().map(|g| g.0).collect();
    let mut gaps = in_order.clone();
    let mut residuals: Vec<f64> = per_frame.iter().map(|g| g.1).collect();
    gaps.sort_by(f64::total_cmp);
    residuals.sort_by(f64::total_cmp);
    let at = |v: &[f64], q: f64| v.get(((v.len() as f64 - 1.0) * q).round() as usize).copied().unwrap_or(f64::NAN);
    Ok(GapReport {
        hand: solver.model().name.clone(),
        mode: name.to_string(),
        frames: gaps.len(),
        median: at(&gaps, 0.5),
        p95: at(&gaps, 0.95),
        worse_than_1mm: gaps.iter().filter(|&&g| g > 1e-3).count(),
        median_residual: at(&residuals, 0.5),
        frames_per_second: solved as f64 / seconds.max(1e-12),
        per_frame: in_order,
    })
}

/// The gap reports as a Markdown table (millimetres).
pub fn format_gaps(reports: &[GapReport]) -> String {
    let mut table = crate::table::Table::new([
        "hand",
        "objective",
        "frames",
        "median residual mm",
        "gap median mm",
        "gap p95 mm",
        "frames > 1 mm worse",
        "frames/s",
    ]);
    for r in reports {
        table.row([
            r.hand.clone(),
            r.mode.clone(),
            r.frames.to_string(),
            format!("{:.2}", 1e3 * r.median_residual),
            format!("{:.3}", 1e3 * r.median),
            format!("{:.3}", 1e3 * r.p95),
            r.worse_than_1mm.to_string(),
            format!("{:.0}", r.frames_per_second),
        ]);
    }
    table.legend("gap: the sequence's objective against the best of many cold starts on the same frame, as an equivalent RMS residual (positive: the sequence is worse)");
    table.to_string()
}

/// What `vm-engine eval retarget` measures: every bundled hand's [`report`] on 8 smooth synthetic
/// sequences (300 frames) and the true hand joints of the synthetic captures in `captures`, and,
/// with `gap_starts > 0`, every objective's [`optimality_gap`] on 4 fast, varied sequences (240
/// frames) from that many cold starts per frame. `scaling` and `temporal_weight` replace the
/// defaults (each hand's suggested scaling, the solver's weight). Returns the reports, the gaps
/// and each hand's scaling. Errors: a capture without truth, a solver error.
pub fn evaluate_bundled(
    captures: &[std::path::PathBuf],
    scaling: Option<f64>,
    temporal_weight: Option<f64>,
    gap_starts: u64,
) -> Result<(Vec<RetargetReport>, Vec<GapReport>, Vec<(String, f64)>)> {
    let mut sequences: Vec<Vec<Option<[DVec3; 21]>>> = (0..8)
        .map(|seed| synthetic_motion(300, 1.0, seed).map(|m| m.into_iter().map(Some).collect()))
        .collect::<Result<_>>()?;
    for dir in captures {
        sequences.push(crate::synth::CaptureTruth::read(dir)?.hand_joints);
    }
    let motion: Vec<Vec<[DVec3; 21]>> = if gap_starts > 0 {
        (0..4).map(|seed| varied_motion(240, 1.0, seed)).collect::<Result<_>>()?
    } else {
        Vec::new()
    };
    let (mut reports, mut gaps, mut scalings) = (Vec::new(), Vec::new(), Vec::new());
    for name in Hand::bundled_names() {
        let hand = Hand::find(name)?;
        let scale = match scaling {
            Some(s) => s,
            None => Retargeter::suggested_scaling(&hand)?,
        };
        scalings.push((name.to_string(), scale));
        let mut options = RetargetOptions { scaling_factor: scale, ..Default::default() };
        if let Some(w) = temporal_weight {
            options.temporal_weight = w;
        }
        reports.push(report(&hand, &sequences, &options)?);
        if gap_starts > 0 {
            let rest = hand.model.configuration(&Default::default())?;
            for (mode, solver) in objectives(&hand, &options)? {
                gaps.push(optimality_gap(mode, &solver, &motion, &rest, gap_starts)?);
            }
        }
    }
    Ok((reports, gaps, scalings))
}
