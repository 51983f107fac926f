//! The two CPU hot loops the `vm-engine bench` targets measure, single-threaded and with fixed
//! work, for profiling rather than reporting: ContactOpt refinements of the `contactopt` bench
//! problem (800 human-hand points against a 2048-sample ball) and `videomanip` trials of the
//! `sim_videomanip` bench grasps (LEAP, YCB mustard bottle).
//!
//! Wall time on a shared 2-core VM varies by a third from run to run, so compare work instead:
//! the printed checksum must stay the same, and instruction counts are exact,
//!
//! ```text
//! cargo bench --bench hot_loops --no-run
//! bin=$(ls target/release/deps/hot_loops-* | grep -v '\.d$')
//! valgrind --tool=cachegrind --cache-sim=no $bin contactopt 2
//! valgrind --tool=cachegrind --cache-sim=no $bin contactopt 4
//! ```
//!
//! (the difference of two runs is the work of the extra repetitions, without the setup).
//! Arguments: `contactopt|sim [repetitions]`. The sim grasps (24, seed 7) are generated once and
//! cached in the system temporary directory; delete the file to regenerate them.

#![allow(non_snake_case)]

use std::time::Instant;

use vm_engine::contactopt::{ContactOptOptions, ContactProblem};
use vm_engine::sim::{Protocol, SimHand, generate, grasps::GraspSet, objects::load_object, simulate};

fn main() -> vm_engine::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let repetitions: usize = args.get(1).and_then(|a| a.parse().ok()).unwrap_or(3).max(1);
    match args.first().map(String::as_str) {
        Some("contactopt") | None => contactopt(repetitions),
        Some("sim") => sim(repetitions),
        Some(other) => {
            eprintln!("hot_loops: unknown loop {other:?} (contactopt or sim)");
            std::process::exit(2)
        }
    }
}

/// `repetitions` refinements (2 restarts × 250 iterations) of the `contactopt` bench problem.
fn contactopt(repetitions: usize) -> vm_engine::Result<()> {
    vm_engine::bench::with_contactopt_problem(|problem, q0, _| contactopt_on(problem, q0, repetitions))
}

fn contactopt_on(problem: &ContactProblem, q0: &[f64], repetitions: usize) -> vm_engine::Result<()> {
    let options = ContactOptOptions { restarts: 2, ..Default::default() };
    // Evaluations per refinement: every iteration of every restart, the restarts' final losses
    // and the measures before and after.
    let evaluations = (options.restarts * options.iterations + options.restarts + 2) as f64;
    let (mut best, mut loss) = (f64::INFINITY, 0.0);
    for _ in 0..repetitions {
        let started = Instant::now();
        loss = vm_engine::contactopt::optimize(problem, q0, &options, 3)?.after.loss;
        best = best.min(started.elapsed().as_secs_f64());
    }
    println!("contactopt: best {:.1} us per evaluation; checksum {loss:.15}", 1e6 * best / evaluations);
    Ok(())
}

/// `repetitions` runs of the 24 cached bench grasps under `videomanip`, one after the other.
fn sim(repetitions: usize) -> vm_engine::Result<()> {
    let hand = vm_engine::robot::Hand::bundled(
        "leap",
        &vm_engine::robot::LoadOptions { floating_wrist: true, ..Default::default() },
    )?;
    let ycb = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/assets/objects/ycb/YcbMustardBottle");
    let spec = if ycb.is_dir() { ycb.display().to_string() } else { "mustard_bottle".to_string() };
    let object = load_object(&spec)?;
    let sim_hand = SimHand::new(&hand.model, &hand.closing, vm_engine::sim::CONTACT_POINTS)?;
    let cache = std::env::temp_dir().join("vm-engine-hot-loops-grasps.json");
    let set = match GraspSet::read(&cache) {
        Ok(set) => set,
        Err(_) => {
            let closed = hand.model.configuration(&hand.closing)?;
            let set = generate::grasp_set(&sim_hand, "leap", &closed, &[("mustard".into(), &object)], 24, 7)?;
            set.write(&cache)?;
            set
        }
    };
    let trials = set.trials(&hand.model, &cache)?;
    let protocol = Protocol::videomanip();
    let (mut best, mut checksum) = (f64::INFINITY, 0.0);
    for _ in 0..repetitions {
        let started = Instant::now();
        checksum = 0.0;
        for trial in &trials {
            checksum += simulate(&sim_hand, &object, trial, &protocol, false)?.displacement;
        }
        best = best.min(started.elapsed().as_secs_f64());
    }
    println!(
        "sim: {} trials ({spec}), best {:.1} trials/s on one thread; checksum {checksum:.15}",
        trials.len(),
        trials.len() as f64 / best
    );
    Ok(())
}
