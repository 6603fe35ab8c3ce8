//! `swarm-sim` from the outside: a tiny run writes its outputs, and bad input gets a clear
//! error and a failure exit, never a panic.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn swarm_sim(args: &[&str]) -> (bool, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_swarm-sim"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn a_tiny_run_writes_a_report_and_says_where() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let (ok, stdout, stderr) = swarm_sim(&[
        "run",
        "--robots",
        "2",
        "--world",
        "room",
        "--seconds",
        "5",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(ok, "{stderr}");
    assert!(stdout.contains("2 robots, room, 5 s simulated"), "{stdout}");
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["scenario"]["robots"].as_u64(), Some(2));
    assert_eq!(report["agents"].as_array().map(Vec::len), Some(2));
    assert!(out.join("world.png").exists() && out.join("merged_r0.pgm").exists());
}

#[test]
fn bad_input_is_a_clear_error() {
    let cases: [(&[&str], &str); 5] = [
        (&["run", "--robots", "0"], "robots"),
        (
            &["run", "--world", "/nonexistent/map.yaml"],
            "/nonexistent/map.yaml",
        ),
        (&["run", "--loss", "1.5"], "--loss"),
        (&["run", "--partition", "soon"], "--partition"),
        (
            &["run", "--mesh", "zenoh", "--partition", "1:2"],
            "memory mesh",
        ),
    ];
    for (args, needle) in cases {
        let (ok, _, stderr) = swarm_sim(args);
        assert!(!ok, "{args:?} succeeded");
        assert!(stderr.contains("error"), "{args:?}: {stderr}");
        assert!(stderr.contains(needle), "{args:?}: {stderr}");
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}
