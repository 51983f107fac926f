use super::*;
use crate::human::{HandShape, Side};
use crate::rng::Rng;
use crate::robot::LoadOptions;

fn random_configuration(model: &RobotModel, rng: &mut Rng) -> Vec<f64> {
    model
        .actuated_limits()
        .iter()
        .zip(model.actuated_names())
        .map(|((lo, hi), name)| match name {
            "wrist_tx" | "wrist_ty" => rng.uniform(-0.2, 0.2) as f64,
            "wrist_tz" => rng.uniform(0.3, 0.6) as f64,
            n if n.starts_with("wrist_r") => rng.uniform(-1.5, 1.5) as f64,
            _ => lo + (hi - lo) * rng.next_f64(),
        })
        .collect()
}

fn targets_of(retargeter: &PositionRetargeter, q: &[f64]) -> [DVec3; 21] {
    let (positions, _) = retargeter.model().points_jacobian(q, &retargeter.points);
    let mut targets = [DVec3::ZERO; 21];
    for (p, &h) in positions.iter().zip(&retargeter.human) {
        targets[h] = *p;
    }
    targets
}

#[test]
fn own_keypoints_at_random_configurations_are_reached_within_a_millimetre() {
    let options = LoadOptions { floating_wrist: true, ..Default::default() };
    let leap = Hand::bundled("leap", &options).unwrap();
    let inspire = Hand::bundled("inspire", &options).unwrap();
    let human = HumanHand::new(&HandShape::default(), Side::Right).unwrap();
    let solvers = [
        PositionRetargeter::for_hand(&leap, RetargetOptions::default()).unwrap(),
        PositionRetargeter::for_hand(&inspire, RetargetOptions::default()).unwrap(),
        PositionRetargeter::for_human(&human, RetargetOptions::default()).unwrap(),
    ];
    let mut rng = Rng::new(5);
    for solver in &solvers {
        let model = solver.model();
        let rest = model.configuration(&Default::default()).unwrap();
        let limits = model.actuated_limits();
        let mut worst: f64 = 0.0;
        for _ in 0..20 {
            let truth = random_configuration(model, &mut rng);
            let targets = targets_of(solver, &truth);
            // A cold start, as for a first frame.
            let solution = solver.solve_first(&targets, &rest).unwrap();
            worst = worst.max(solution.errors.iter().cloned().fold(0.0, f64::max));
            for (v, (lo, hi)) in solution.q.iter().zip(&limits) {
                assert!(*v >= *lo && *v <= *hi, "limit violated: {v} not in {lo}..{hi}");
            }
        }
        assert!(worst <= 1e-3, "{}: worst keypoint error {worst}", model.name);
    }
}

#[test]
fn sequences_are_warm_started_and_bad_targets_are_refused() {
    let leap = Hand::bundled("leap", &LoadOptions { floating_wrist: true, ..Default::default() }).unwrap();
    let solver = PositionRetargeter::for_hand(&leap, RetargetOptions::default()).unwrap();
    let rest = leap.model.configuration(&Default::default()).unwrap();
    let mut rng = Rng::new(9);
    let (a, b) = (random_configuration(&leap.model, &mut rng), random_configuration(&leap.model, &mut rng));
    // A smooth motion between two fixed-wrist configurations.
    let frames: Vec<Option<[DVec3; 21]>> = (0..30)
        .map(|f| {
            let t = f as f64 / 29.0;
            let q: Vec<f64> =
                a.iter().zip(&b).enumerate().map(|(i, (x, y))| if i < 6 { a[i] } else { x + t * (y - x) }).collect();
            (f != 12).then(|| targets_of(&solver, &q))
        })
        .collect();
    let solutions = solver.solve_sequence(&frames, &rest).unwrap();
    assert!(solutions[12].is_none());
    let solved: Vec<&Solution> = solutions.iter().flatten().collect();
    assert!(
        solved.iter().skip(1).all(|s| s.iterations < 15),
        "{:?}",
        solved.iter().map(|s| s.iterations).collect::<Vec<_>>()
    );
    let mut bad = frames[0].unwrap();
    bad[8] = DVec3::new(f64::NAN, 0.0, 0.0);
    let err = solver.solve(&bad, &rest, None).unwrap_err().to_string();
    assert!(err.contains("human keypoint 8") && err.contains("not finite"), "{err}");
    assert!(solver.solve(&frames[0].unwrap(), &rest[..3], None).is_err());
}
