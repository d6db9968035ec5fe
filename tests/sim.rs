//! Integration tests: the simulator's command lines (`actor simulate`, `actor bench-sim`); its
//! library is tested in the `sim` crate itself (`sim/src/tests.rs`).

use std::process::Command;

use crate::util;

#[test]
fn cli_bench_sim_runs_as_written_on_the_default_preset() {
    let out = Command::new(util::bin("actor"))
        .args(["bench-sim", "--poses", "2", "--rounds", "1", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let rows: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(!rows.as_array().unwrap().is_empty(), "{rows}");
}

#[test]
fn cli_simulate_json_and_bad_scenario() {
    let out = Command::new(util::bin("actor"))
        .args(["simulate", "--policy", "random", "--episodes", "2", "--seed", "1", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in ["mean_return", "std_return", "mean_final_target_points", "mean_final_coverage", "steps_per_second"] {
        assert!(v[k].is_number(), "{k} missing in {v}");
    }
    assert_eq!(v["episodes"], 2);
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "name = \"b\"\nsize = [4, 4]\nwals = []\n").unwrap();
    let out = Command::new(util::bin("actor"))
        .args(["simulate", "--scenario", bad.to_str().unwrap(), "--episodes", "1"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml") && err.contains("wals"), "{err}");
    // PLY and PNG outputs.
    let out = Command::new(util::bin("actor"))
        .args(["simulate", "--policy", "greedy", "--episodes", "1", "--save-ply"])
        .arg(dir.path())
        .arg("--save-png")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let ply = std::fs::read_to_string(dir.path().join("episode-0000.ply")).unwrap();
    assert!(ply.starts_with("ply\n") && ply.contains("end_header"));
    let png = std::fs::read(dir.path().join("episode-0000.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
}
