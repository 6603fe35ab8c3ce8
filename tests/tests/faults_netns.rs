//! The short fault profile: three real `swarm-agent run` processes, each in its own network
//! namespace on a bridge, through a 50 ms delay, 10 % loss, a 1 Mbit/s limit, a cut link, a
//! partition, a SIGKILL with restart, and 30 % loss with 30 % duplication and reordering; after each the swarm must converge again (every agent
//! places every peer within 0.15 m and 2 degrees of the truth and holds its newest map) within
//! the stated bound, with no panic, and end with merged maps that match the truth's merge.
//!
//! Needs root (namespaces, nftables, tc, iptables). Without the rights it skips with the reason;
//! with `CI=true` a missing right fails instead (CI runs as root).

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use tests::faults::agents::Paths;
use tests::faults::netns::missing_rights;
use tests::faults::plan::{Profile, plan};
use tests::faults::run::{ConnectMode, Options, markdown, run};

/// `swarm-agent`, built beside this package's binary by `cargo test --workspace` (another
/// package's binaries have no `CARGO_BIN_EXE_` here), or `SWARM_AGENT_BIN`.
fn agent_bin() -> PathBuf {
    if let Some(path) = std::env::var_os("SWARM_AGENT_BIN") {
        return PathBuf::from(path);
    }
    Path::new(env!("CARGO_BIN_EXE_swarm-faults")).with_file_name("swarm-agent")
}

#[test]
fn real_agents_in_namespaces_converge_after_every_fault_kind() {
    if let Some(why) = missing_rights() {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "CI=true, and the namespaced fault test cannot run: {why}"
        );
        eprintln!("SKIPPED real_agents_in_namespaces_converge_after_every_fault_kind: {why}");
        return;
    }
    let agent_bin = agent_bin();
    assert!(
        agent_bin.exists(),
        "{} is missing: run the workspace's tests (cargo test --workspace), which build it, \
         or set SWARM_AGENT_BIN",
        agent_bin.display()
    );
    let out = tempfile::tempdir().unwrap();
    let options = Options {
        paths: Paths {
            agent_bin,
            harness_bin: PathBuf::from(env!("CARGO_BIN_EXE_swarm-faults")),
            run_dir: out.path().join("run"),
        },
        case_dir: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/cases/trio_freiburg"),
        plan: plan(Profile::Short, 3, 1),
        prefix: format!("swft{}", std::process::id()),
        // One connection per pair: with every robot naming every other, a partition can leave
        // a pair deaf to each other (docs/faults.md); that finding is run by hand.
        connect: ConnectMode::Lower,
        seed: 1,
        verbose: true,
    };
    let report = run(options).unwrap();
    let md = markdown(&report);
    println!("{md}");
    assert!(report.passed(), "{md}");
    assert_eq!(report.stages.len(), 7, "{md}");
    for stage in std::iter::once(&report.baseline).chain(&report.stages) {
        assert!(stage.converged_after_s.is_some(), "{md}");
        // Every robot spoke on its link in every stage: the faults were on real traffic.
        assert!(
            stage.bytes.iter().all(|c| c.tx_bytes > 0 && c.rx_bytes > 0),
            "{md}"
        );
    }
    assert!(report.panics.is_empty(), "{md}");
    // The faults were really there: a round trip took two delays at least (one each way), and
    // the loss rules dropped packets.
    let delay = &report.stages[0];
    let [_, with_delay] = delay
        .round_trip_ms
        .expect("the delay stage measures a round trip");
    assert!(with_delay >= 100.0, "{md}");
    let [sent, dropped, _] = report.stages[1]
        .packets_sent_dropped_duplicated
        .expect("the loss stage counts packets");
    assert!(sent > 0 && dropped > 0, "{md}");
    assert_eq!(report.merged_cells.len(), 3, "{md}");
}
