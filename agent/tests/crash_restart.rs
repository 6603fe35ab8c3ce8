//! Crash safety of `swarm-agent run` as a process: two agents on Zenoh over loopback with the
//! real maps of `fixtures/cases/trio_freiburg`; one of them (r1, whose map changes all the
//! time, so that its state file is written every 100 ms) is killed with SIGKILL at seeded
//! random moments, once just as its state file's temporary file appears (mid-write), and
//! restarted. Each time it must restore a complete state (never a torn one), keep its map
//! epoch, show r0 placed in its very first status.json (before any estimate: the placement
//! is the restored one), have the first estimate verify it again where the truth says, and
//! its messages must be news to r0, whose view of it keeps updating. Last, a state file cut in
//! half is refused with a log line and the agent starts a new map epoch.
//!
//! The time from restart to merging again is printed, not asserted.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use agent::mapfile::{MapMode, SaveOptions, save_map};
use agent::status::{PeerJson, StatusJson, XyTheta};
use engine::geometry::se2;
use rand::{Rng, SeedableRng};
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::{assert_close, map_of_robot, map_path_of_robot};

/// Seed of the kill moments.
const SEED: u64 = 21;
/// Kills as a state write's temporary file appears (first), then at random moments.
const MID_WRITE_KILLS: usize = 2;
const RANDOM_KILLS: usize = 2;
/// Longest wait for anything the test waits for; a failure, not a figure.
const PATIENCE: Duration = Duration::from_secs(45);

/// A `swarm-agent run` child; its stderr lines are collected on a thread.
struct Agent {
    child: Child,
    log: Arc<Mutex<Vec<String>>>,
}

impl Agent {
    fn log_has(&self, needle: &str) -> bool {
        self.log.lock().unwrap().iter().any(|l| l.contains(needle))
    }

    /// The first log line holding `needle`.
    fn first_line(&self, needle: &str) -> Option<String> {
        self.log
            .lock()
            .unwrap()
            .iter()
            .find(|l| l.contains(needle))
            .cloned()
    }

    fn log_text(&self) -> String {
        self.log.lock().unwrap().join("\n")
    }
}

/// The loopback locator an agent's log reported.
fn locator(log: &Mutex<Vec<String>>) -> Option<String> {
    let log = log.lock().unwrap();
    log.iter().find_map(|line| {
        let at = line.find("tcp/127.0.0.1:")?;
        Some(
            line[at..]
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || "/.:".contains(*c))
                .collect(),
        )
    })
}

impl Drop for Agent {
    fn drop(&mut self) {
        // A failed test must not leave agents behind.
        self.child.kill().ok();
        self.child.wait().ok();
    }
}

struct Spawn<'a> {
    robot: &'a str,
    swarm: &'a str,
    map: &'a Path,
    out: PathBuf,
    state: Option<PathBuf>,
    connect: Option<&'a str>,
}

fn spawn(s: &Spawn<'_>) -> Agent {
    let mut command = Command::new(env!("CARGO_BIN_EXE_swarm-agent"));
    command
        .args(["run", "--robot-id", s.robot, "--swarm", s.swarm])
        .arg("--map")
        .arg(s.map)
        .args(["--no-multicast", "--listen", "tcp/127.0.0.1:0"])
        .arg("--output")
        .arg(&s.out)
        .args([
            "--output-interval-ms",
            "200",
            "--map-check-interval-ms",
            "50",
        ])
        // Each estimate's line says how many pairs it re-verified rather than searched.
        .env("RUST_LOG", "info,agent::node::placements=debug")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    match &s.state {
        Some(dir) => command
            .arg("--state-dir")
            .arg(dir)
            .args(["--state-interval-ms", "100"]),
        None => command.args(["--state", "false"]),
    };
    if let Some(hub) = s.connect {
        command.args(["--connect", hub]);
    }
    let mut child = command.spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let log = Arc::new(Mutex::new(Vec::new()));
    let sink = Arc::clone(&log);
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            sink.lock().unwrap().push(line);
        }
    });
    Agent { child, log }
}

fn read_status(path: &Path) -> Option<StatusJson> {
    serde_json::from_str(&std::fs::read_to_string(path).ok()?).ok()
}

fn peer<'a>(status: &'a StatusJson, id: &str) -> Option<&'a PeerJson> {
    status.peers.iter().find(|p| p.id == id)
}

/// Waits until `f` gives something, checking that `agent` still runs.
fn wait_for<T>(agent: &mut Agent, what: &str, f: impl FnMut() -> Option<T>) -> T {
    poll_until(agent, what, Duration::from_millis(5), f)
}

/// The same, looking every `every` (zero: spinning, for what lasts a few milliseconds).
fn poll_until<T>(
    agent: &mut Agent,
    what: &str,
    every: Duration,
    mut f: impl FnMut() -> Option<T>,
) -> T {
    let start = Instant::now();
    loop {
        if let Some(t) = f() {
            return t;
        }
        if let Some(exit) = agent.child.try_wait().unwrap() {
            panic!("{what}: the agent exited ({exit}):\n{}", agent.log_text());
        }
        assert!(
            start.elapsed() < PATIENCE,
            "{what}: not within {PATIENCE:?}:\n{}",
            agent.log_text()
        );
        if every.is_zero() {
            std::thread::yield_now();
        } else {
            std::thread::sleep(every);
        }
    }
}

fn temporaries(dir: &Path) -> Vec<PathBuf> {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .filter_map(Result::ok)
                .filter(|e| e.file_name().to_string_lossy().starts_with(".swarm-tmp-"))
                .map(|e| e.path())
                .collect()
        })
        .unwrap_or_default()
}

#[test]
fn an_agent_killed_at_random_moments_resumes_its_state_and_epoch() {
    let tmp = tempfile::tempdir().unwrap();
    let swarm = format!("crash{}", std::process::id());
    // r1's map flips between two versions 20 cells apart, so its revision and its state move.
    let map1 = tmp.path().join("map1/map.yaml");
    let original = map_of_robot(1);
    let mut patched = original.clone();
    for c in 0..20 {
        patched.set(
            c,
            0,
            if original.get(c, 0) == Some(0) {
                100
            } else {
                0
            },
        );
    }
    let raw = SaveOptions { mode: MapMode::Raw };
    save_map(&original, &map1, &raw).unwrap();
    let stop = Arc::new(AtomicBool::new(false));
    let flipper = {
        let (stop, map1) = (Arc::clone(&stop), map1.clone());
        std::thread::spawn(move || {
            let mut which = false;
            while !stop.load(Ordering::Relaxed) {
                std::thread::sleep(Duration::from_millis(150));
                which = !which;
                let grid = if which { &patched } else { &original };
                save_map(grid, &map1, &raw).unwrap();
            }
        })
    };

    let mut r0 = spawn(&Spawn {
        robot: "r0",
        swarm: &swarm,
        map: &map_path_of_robot(0),
        out: tmp.path().join("r0"),
        state: None,
        connect: None,
    });
    let log = Arc::clone(&r0.log);
    let hub = wait_for(&mut r0, "r0's locator", || locator(&log));
    let state_dir = tmp.path().join("state1");
    let r1_out = tmp.path().join("r1");
    let r1_spawn = Spawn {
        robot: "r1",
        swarm: &swarm,
        map: &map1,
        out: r1_out.clone(),
        state: Some(state_dir.clone()),
        connect: Some(&hub),
    };
    let r1_status = r1_out.join("status.json");
    let r0_status = tmp.path().join("r0/status.json");
    let started = Instant::now();
    let mut r1 = spawn(&r1_spawn);
    let first = wait_for(&mut r1, "r1 merges r0 from scratch", || {
        read_status(&r1_status).filter(|s| peer(s, "r0").is_some_and(|p| p.merged))
    });
    let cold = started.elapsed();
    assert!(r1.log_has("no saved state"), "{}", r1.log_text());
    // From scratch the pair is searched: what the restarts below must not need.
    let searched = r1.first_line("estimate done");
    assert!(searched.is_some_and(|l| l.contains("reverified=0")));
    let epoch = first.map_epoch;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(SEED);
    let mut figures = Vec::new();
    let mut mid_write_kills = 0;
    for round in 0..MID_WRITE_KILLS + RANDOM_KILLS {
        // What r0 has heard of r1 so far.
        let heard = wait_for(&mut r0, "r0 hears r1", || {
            let s = read_status(&r0_status)?;
            let p = peer(&s, "r1")?;
            (p.map_epoch == Some(epoch)).then_some(p.grid_revision?)
        });
        // The last complete state is what a restart starts from: wait until it holds the
        // placement (r1 merged r0 a moment ago; the write that records it may be the one a
        // mid-write kill interrupts).
        wait_for(&mut r1, "a saved state holding r0's placement", || {
            let saved = agent::state::load(&state_dir).ok()??;
            saved
                .placed
                .iter()
                .any(|(k, _)| k.robot.as_str() == "r0")
                .then_some(())
        });
        if round < MID_WRITE_KILLS {
            // Mid-write: the moment a write's temporary file appears.
            let seen = poll_until(&mut r1, "a state write", Duration::ZERO, || {
                temporaries(&state_dir).into_iter().next()
            });
            r1.child.kill().unwrap();
            r1.child.wait().unwrap();
            // Still there: the kill came before the rename.
            if seen.exists() {
                mid_write_kills += 1;
            }
        } else {
            let delay = Duration::from_secs_f64(rng.random_range(0.0..1.5));
            std::thread::sleep(delay);
            r1.child.kill().unwrap();
            r1.child.wait().unwrap();
        }
        let left = temporaries(&state_dir);
        // Whatever the moment, the state file on disk is whole.
        let saved = agent::state::load(&state_dir)
            .expect("the state file is never torn")
            .expect("a state file is there");
        assert_eq!(saved.epoch, epoch);
        std::fs::remove_file(&r1_status).ok();

        let restarted = Instant::now();
        r1 = spawn(&r1_spawn);
        // Its first status already places r0: the restored placement, before any estimate.
        let first = wait_for(&mut r1, "r1's first status after the restart", || {
            read_status(&r1_status)
        });
        let to_status = restarted.elapsed();
        assert_eq!(first.map_epoch, epoch, "the same map keeps its epoch");
        assert_eq!(first.merge.estimates, 0);
        let p = peer(&first, "r0").expect("r0 is in the restored state");
        assert!(p.merged, "the restored placement: {first:?}");
        let XyTheta { x, y, theta } = p.transform.unwrap();
        assert_close(1, 0, &se2(x, y, theta));
        // The first estimate verifies it again, where the truth says.
        let verified = wait_for(&mut r1, "r1 re-verifies r0", || {
            read_status(&r1_status).filter(|s| s.merge.estimates >= 1)
        });
        let to_verified = restarted.elapsed();
        let p = peer(&verified, "r0").unwrap();
        assert!(p.merged, "re-verified: {verified:?}");
        let estimate = r1.first_line("estimate done");
        let estimate = estimate.expect("the first estimate's line");
        assert!(
            estimate.contains("pairs=1 reverified=1"),
            "the restored placement is re-verified, not searched again: {estimate}"
        );
        let XyTheta { x, y, theta } = p.transform.unwrap();
        assert_close(1, 0, &se2(x, y, theta));
        // r0 takes what the restarted agent sends as news.
        wait_for(&mut r0, "r0's view of r1 moves on", || {
            let s = read_status(&r0_status)?;
            let p = peer(&s, "r1")?;
            (p.map_epoch == Some(epoch) && p.grid_revision > Some(heard)).then_some(())
        });
        let to_peer = restarted.elapsed();
        assert!(r1.log_has("state restored"), "{}", r1.log_text());
        assert!(r1.log_has("keeping map epoch"), "{}", r1.log_text());
        assert!(!r1.log_has("state refused"), "{}", r1.log_text());
        for t in &left {
            assert!(!t.exists(), "{} left behind", t.display());
        }
        figures.push((to_status, to_verified, to_peer));
    }

    // A torn file, as a disk without atomic renames could leave: refused, and a new epoch.
    r1.child.kill().unwrap();
    r1.child.wait().unwrap();
    let path = state_dir.join(agent::state::STATE_FILE);
    let bytes = std::fs::read(&path).unwrap();
    std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
    r1 = spawn(&r1_spawn);
    let fresh = wait_for(&mut r0, "r0 hears r1's new epoch", || {
        let s = read_status(&r0_status)?;
        let e = peer(&s, "r1")?.map_epoch?;
        (e != epoch).then_some(e)
    });
    assert!(r1.log_has("state refused"), "{}", r1.log_text());
    assert!(state_dir.join(agent::state::REFUSED_FILE).exists());
    let written = agent::state::load(&state_dir).unwrap().unwrap();
    assert_eq!(written.epoch, fresh);

    stop.store(true, Ordering::Relaxed);
    flipper.join().unwrap();
    let ms = |d: Duration| d.as_secs_f64() * 1e3;
    eprintln!(
        "cold start to merged: {:.0} ms; kills: {} (temporary still there at the kill: \
         {mid_write_kills} of {MID_WRITE_KILLS} tries)",
        ms(cold),
        figures.len()
    );
    for (i, (status, verified, peer)) in figures.iter().enumerate() {
        eprintln!(
            "restart {i}: merged (restored) {:.0} ms, re-verified {:.0} ms, peer updated {:.0} ms",
            ms(*status),
            ms(*verified),
            ms(*peer)
        );
    }
}
