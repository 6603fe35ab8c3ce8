//! `swarm-agent config`: the precedence flag > environment > file > default, seen from outside.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::process::Command;

fn config(args: &[&str], env: &[(&str, &str)]) -> (bool, String, String) {
    let mut command = Command::new(env!("CARGO_BIN_EXE_swarm-agent"));
    command.arg("config").args(args);
    for (k, v) in env {
        command.env(k, v);
    }
    let out = command.output().unwrap();
    (
        out.status.success(),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn flag_beats_environment_beats_file_beats_default() {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("agent.toml");
    std::fs::write(
        &file,
        "swarm = \"from-file\"\nrobot_id = \"file-robot\"\n[rates]\npose_hz = 2.0\n",
    )
    .unwrap();
    let file = file.to_str().unwrap();
    let (ok, out, err) = config(
        &["--config", file, "--robot-id", "flag-robot"],
        &[
            ("SWARM_ROBOT_ID", "env-robot"),
            ("SWARM_SWARM", "env-swarm"),
        ],
    );
    assert!(ok, "{err}");
    let resolved: toml::Value = toml::from_str(&out).unwrap();
    assert_eq!(resolved["robot_id"].as_str(), Some("flag-robot"));
    assert_eq!(resolved["swarm"].as_str(), Some("env-swarm"));
    assert_eq!(resolved["rates"]["pose_hz"].as_float(), Some(2.0));
    assert_eq!(resolved["rates"]["merge_hz"].as_float(), Some(20.0));
}

#[test]
fn the_default_config_is_printed_and_bad_values_are_refused_with_their_key() {
    let (ok, out, _) = config(&["--print-default"], &[]);
    assert!(ok);
    assert!(out.contains("merge_hz = 20.0") && out.contains("# robot_id"));
    let (ok, _, err) = config(&[], &[("SWARM_MERGE_HZ", "-3")]);
    assert!(!ok);
    assert!(err.contains("rates.merge_hz"), "{err}");
    let (ok, _, err) = config(&["--robot-id", "Not Valid"], &[]);
    assert!(!ok);
    assert!(err.contains("robot_id"), "{err}");
}
