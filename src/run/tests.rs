use std::path::{Path, PathBuf};

use super::config::{DEFAULT_TOML, RunConfig, set_key};
use super::stages::{Runner, StageStatus};
use super::sweep::{Shard, Sweep};
use crate::error::Error;

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("vm-engine-run-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn the_documented_default_config_is_the_default() {
    let parsed = RunConfig::from_value(toml::from_str(DEFAULT_TOML).unwrap(), Path::new("default.toml")).unwrap();
    assert_eq!(parsed, RunConfig::default());
    // Every key of the struct is documented: the file, written out again, has every section.
    let written = toml::to_string(&RunConfig::default()).unwrap();
    let documented: toml::Table = toml::from_str(DEFAULT_TOML).unwrap();
    let all: toml::Table = toml::from_str(&written).unwrap();
    for (section, value) in &all {
        let doc = documented.get(section).unwrap_or_else(|| panic!("section {section} undocumented"));
        if let Some(table) = value.as_table() {
            for key in table.keys() {
                assert!(doc.get(key).is_some(), "{section}.{key} is not in datasets/run/default.toml");
            }
        }
    }
}

#[test]
fn config_errors_name_the_file_and_the_key() {
    let dir = temp_dir("config");
    let path = dir.join("bad.toml");
    std::fs::write(&path, "[policy]\nstep = 3\n").unwrap();
    let e = RunConfig::read(&path).unwrap_err().to_string();
    assert!(e.contains("bad.toml") && e.contains("step"), "{e}");
    std::fs::write(&path, "[dro]\nschedule = \"linear\"\n").unwrap();
    let e = RunConfig::read(&path).unwrap_err().to_string();
    assert!(e.contains("dro.schedule") && e.contains("constant or cosine"), "{e}");
    std::fs::write(&path, "[tasks]\ndemos = \"many\"\n").unwrap();
    assert!(RunConfig::read(&path).unwrap_err().to_string().contains("demos"));
    // A partial config takes the defaults for the rest; relative captures are the file's.
    std::fs::write(&path, "[policy]\nsteps = 7\n[grasps]\ncaptures = [\"cap\"]\n").unwrap();
    let config = RunConfig::read(&path).unwrap();
    assert_eq!(config.policy.steps, 7);
    assert_eq!(config.policy.batch, RunConfig::default().policy.batch);
    assert_eq!(config.grasps.captures, vec![dir.join("cap")]);
    let mut value = RunConfig::default().to_value().unwrap();
    assert!(set_key(&mut value, "policy.stepz", toml::Value::Integer(1)).is_err());
    assert!(set_key(&mut value, "nosection.steps", toml::Value::Integer(1)).is_err());
    set_key(&mut value, "policy.steps", toml::Value::Integer(9)).unwrap();
    assert_eq!(RunConfig::from_value(value, Path::new("x")).unwrap().policy.steps, 9);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_stage_is_kept_while_its_key_holds_and_a_failure_blocks_only_its_dependants() {
    let dir = temp_dir("stages");
    let calls = std::cell::Cell::new(0);
    let run = |settings: u32, fail_b: bool| {
        let mut runner = Runner::new(&dir).unwrap();
        let a: Option<u32> = runner.stage("a", &[], &settings, |folder| {
            calls.set(calls.get() + 1);
            assert!(folder.ends_with("a") && folder.is_dir());
            Ok(settings * 2)
        });
        let b: Option<u32> = runner.stage("b", &["a"], &(), |_| {
            if fail_b { Err(Error::Empty { what: "b's input".into() }) } else { Ok(a.unwrap() + 1) }
        });
        let c: Option<u32> = runner.stage("c", &["b"], &(), |_| Ok(b.unwrap() + 1));
        let d: Option<u32> = runner.stage("d", &[], &(), |_| Ok(5));
        (a, b, c, d, runner.stages.iter().map(|s| s.status).collect::<Vec<_>>())
    };
    use StageStatus::{Blocked, Failed, Kept, Ran};
    assert_eq!(run(1, false), (Some(2), Some(3), Some(4), Some(5), vec![Ran, Ran, Ran, Ran]));
    assert_eq!(calls.get(), 1);
    assert_eq!(run(1, false), (Some(2), Some(3), Some(4), Some(5), vec![Kept, Kept, Kept, Kept]));
    assert_eq!(calls.get(), 1, "an unchanged stage is not run again");
    // New settings of a: a and everything after it run again.
    assert_eq!(run(2, false), (Some(4), Some(5), Some(6), Some(5), vec![Ran, Ran, Ran, Kept]));
    assert_eq!(calls.get(), 2);
    // b fails: c is blocked, d (independent) still runs; a failed stage leaves no record.
    std::fs::remove_file(dir.join("stages/b.json")).unwrap();
    std::fs::remove_file(dir.join("stages/d.json")).unwrap();
    assert_eq!(run(2, true), (Some(4), None, None, Some(5), vec![Kept, Failed, Blocked, Ran]));
    assert!(!dir.join("stages/b.json").exists());
    let runner_stages = {
        let mut runner = Runner::new(&dir).unwrap();
        let _: Option<u32> = runner.stage("b", &["a"], &(), |_| Err(Error::Empty { what: "b's input".into() }));
        runner.stages
    };
    // Without a, b is blocked and says by what.
    assert_eq!(runner_stages[0].status, Blocked);
    assert!(runner_stages[0].message.as_ref().unwrap().contains("stage a"));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_stage_takes_a_shared_folders_result_of_the_same_key() {
    let (first, second) = (temp_dir("shared-1"), temp_dir("shared-2"));
    let mut runner = Runner::new(&first).unwrap();
    let _: Option<u32> = runner.stage("a", &[], &7, |_| Ok(70));
    let mut runner = Runner::new(&second).unwrap();
    runner.shared = vec![first.clone()];
    let kept: Option<u32> = runner.stage("a", &[], &7, |_| panic!("the shared result is taken"));
    assert_eq!((kept, runner.stages[0].status), (Some(70), StageStatus::Kept));
    assert!(second.join("stages/a.json").exists(), "the record is copied into the point's own folder");
    let other: Option<u32> = runner.stage("a", &[], &8, |_| Ok(80));
    assert_eq!(other, Some(80), "other settings: computed");
    let _ = (std::fs::remove_dir_all(&first), std::fs::remove_dir_all(&second));
}

#[test]
fn sweep_points_cover_the_grid_and_shards_split_it() {
    let dir = temp_dir("sweep");
    let path = dir.join("sweep.toml");
    std::fs::write(
        &path,
        "[set]\n\"grasps.enabled\" = false\n[grid]\n\"policy.steps\" = [1, 2, 3]\n\"tasks.demos\" = [10, 20]\n",
    )
    .unwrap();
    let sweep = Sweep::read(&path).unwrap();
    assert_eq!(sweep.points(), 6);
    let configs: Vec<(u64, usize)> =
        (0..6).map(|p| sweep.config(p).map(|c| (c.policy.steps, c.tasks.demos)).unwrap()).collect();
    assert_eq!(configs, vec![(1, 10), (1, 20), (2, 10), (2, 20), (3, 10), (3, 20)]);
    assert!(!sweep.config(3).unwrap().grasps.enabled);
    assert_eq!(sweep.point(3).values, vec![("policy.steps".into(), "2".into()), ("tasks.demos".into(), "20".into())]);
    let mut all: Vec<usize> = (0..4).flat_map(|i| sweep.shard_points(Some(Shard { index: i, count: 4 }))).collect();
    all.sort_unstable();
    assert_eq!(all, (0..6).collect::<Vec<_>>(), "every point in exactly one shard");
    assert_eq!(sweep.shard_points(None).len(), 6);
    for bad in ["3/3", "1", "a/2", "0/0"] {
        assert!(bad.parse::<Shard>().is_err(), "{bad}");
    }
    assert_eq!("2/3".parse::<Shard>().unwrap(), Shard { index: 2, count: 3 });
    for (text, needle) in [
        ("[grid]\n\"policy.stepz\" = [1]\n", "policy.stepz"),
        ("[grid]\n\"policy.steps\" = []\n", "non-empty"),
        ("[grid]\n\"policy.steps\" = [0]\n", "policy.steps"),
        ("grid2 = 1\n", "unknown key"),
    ] {
        std::fs::write(&path, text).unwrap();
        let e = Sweep::read(&path).unwrap_err().to_string();
        assert!(e.contains("sweep.toml") && e.contains(needle), "{text}: {e}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
