//! Three agents on real Zenoh sessions over loopback, with the real maps of
//! `fixtures/cases/trio_freiburg`: in one process, and as three `swarm-agent run` processes.
//! They find each other (explicit endpoints, no multicast), exchange maps and agree on where
//! everyone's map lies.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use agent::mesh::zenoh::{ZenohMesh, ZenohSettings};
use agent::status::{StatusJson, XyTheta};
use engine::geometry::se2;
use protocol::{RobotId, SwarmId};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};
use support::live::{self, LiveAgent};
use support::{assert_close, map_of_robot, map_path_of_robot};
use tokio::sync::watch;

const DEADLINE: Duration = Duration::from_secs(60);

fn robot(i: usize) -> RobotId {
    RobotId::new(&format!("r{i}")).unwrap()
}

fn index_of(id: &str) -> usize {
    id.trim_start_matches('r').parse().unwrap()
}

/// Every peer of every status is merged where the truth says.
fn check_agreement(statuses: &[StatusJson]) {
    for status in statuses {
        let me = index_of(&status.robot_id);
        assert_eq!(status.peers.len(), 2, "{status:?}");
        for peer in &status.peers {
            assert!(peer.merged && peer.alive, "{status:?}");
            let XyTheta { x, y, theta } = peer.transform.unwrap();
            assert_close(me, index_of(&peer.id), &se2(x, y, theta));
        }
    }
}

fn all_merged(status: &StatusJson) -> bool {
    status.peers.len() == 2 && status.peers.iter().all(|p| p.merged)
}

/// The `tcp/127.0.0.1:PORT` locator among `locators`.
fn loopback(locators: &[String]) -> String {
    locators
        .iter()
        .find(|l| l.starts_with("tcp/127.0.0.1:"))
        .cloned()
        .unwrap_or_else(|| panic!("no loopback locator in {locators:?}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn three_agents_in_one_process_find_each_other_and_agree() {
    let swarm = SwarmId::new(&format!("zin{}", std::process::id())).unwrap();
    let listen = vec!["tcp/127.0.0.1:0".to_owned()];
    let first = ZenohSettings {
        listen: listen.clone(),
        ..ZenohSettings::default()
    };
    let mesh0 = ZenohMesh::open(&first, &swarm, &robot(0)).await.unwrap();
    let hub = loopback(&mesh0.locators().await);
    let others = ZenohSettings {
        listen,
        connect: vec![hub],
        ..ZenohSettings::default()
    };
    let mut meshes = vec![mesh0];
    for i in 1..3 {
        meshes.push(ZenohMesh::open(&others, &swarm, &robot(i)).await.unwrap());
    }
    let (stop_tx, stop_rx) = watch::channel(false);
    let agents: Vec<LiveAgent> = meshes
        .into_iter()
        .enumerate()
        .map(|(i, mesh)| {
            let node = live::node(&swarm, robot(i), 1000 + i as u64);
            live::start(node, map_of_robot(i), mesh, stop_rx.clone())
        })
        .collect();
    let start = Instant::now();
    loop {
        let statuses: Vec<StatusJson> = agents.iter().map(LiveAgent::status).collect();
        if statuses.iter().all(all_merged) {
            check_agreement(&statuses);
            break;
        }
        assert!(start.elapsed() < DEADLINE, "not all merged: {statuses:#?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    for agent in &agents {
        assert!(agent.view.borrow().merged.is_some());
    }
    stop_tx.send(true).unwrap();
    for agent in agents {
        let summary = agent.stopped().await;
        assert!(summary.estimates >= 1);
    }
}

/// A `swarm-agent run` child whose stderr is read on a thread (so it never blocks), and the
/// loopback locator it reported.
struct AgentProcess {
    child: Child,
    locator: std::sync::mpsc::Receiver<String>,
}

fn spawn_agent(i: usize, swarm: &str, out: &Path, connect: Option<&str>) -> AgentProcess {
    let mut command = Command::new(env!("CARGO_BIN_EXE_swarm-agent"));
    command
        .args(["run", "--robot-id", &format!("r{i}"), "--swarm", swarm])
        .arg("--map")
        .arg(map_path_of_robot(i))
        .args(["--no-multicast", "--listen", "tcp/127.0.0.1:0"])
        .arg("--output")
        .arg(out.join(format!("r{i}")))
        .args(["--output-interval-ms", "300"])
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    if let Some(hub) = connect {
        command.args(["--connect", hub]);
    }
    let mut child = command.spawn().unwrap();
    let stderr = child.stderr.take().unwrap();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            if let Some(at) = line.find("tcp/127.0.0.1:") {
                let locator: String = line[at..]
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || "/.:".contains(*c))
                    .collect();
                // The test may have stopped listening; nothing to do then.
                tx.send(locator).ok();
            }
        }
    });
    AgentProcess { child, locator: rx }
}

fn read_status(path: &Path) -> Option<StatusJson> {
    let text = std::fs::read_to_string(path).ok()?;
    serde_json::from_str(&text).ok()
}

#[test]
fn three_agent_processes_find_each_other_and_agree() {
    let out = tempfile::tempdir().unwrap();
    let swarm = format!("zproc{}", std::process::id());
    let first = spawn_agent(0, &swarm, out.path(), None);
    let hub = first
        .locator
        .recv_timeout(Duration::from_secs(20))
        .expect("the first agent reports its locator");
    let mut agents = vec![first];
    for i in 1..3 {
        agents.push(spawn_agent(i, &swarm, out.path(), Some(&hub)));
    }
    let status_path = |i: usize| out.path().join(format!("r{i}/status.json"));
    let start = Instant::now();
    let statuses = loop {
        let statuses: Vec<Option<StatusJson>> =
            (0..3).map(|i| read_status(&status_path(i))).collect();
        if statuses.iter().all(|s| s.as_ref().is_some_and(all_merged)) {
            break statuses.into_iter().flatten().collect::<Vec<_>>();
        }
        if start.elapsed() > DEADLINE {
            for a in &mut agents {
                a.child.kill().ok();
            }
            panic!("not all merged: {statuses:#?}");
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    check_agreement(&statuses);
    // SIGTERM, as systemd stops the service: a clean exit with the outputs flushed.
    for a in &agents {
        let status = Command::new("kill")
            .args(["-TERM", &a.child.id().to_string()])
            .status()
            .unwrap();
        assert!(status.success());
    }
    for (i, a) in agents.iter_mut().enumerate() {
        let deadline = Instant::now() + Duration::from_secs(15);
        let exit = loop {
            if let Some(exit) = a.child.try_wait().unwrap() {
                break exit;
            }
            if Instant::now() > deadline {
                a.child.kill().ok();
                panic!("agent {i} did not stop on SIGTERM");
            }
            std::thread::sleep(Duration::from_millis(50));
        };
        assert!(exit.success(), "agent {i} exited with {exit}");
        let merged = agent::mapfile::load_map(
            &out.path().join(format!("r{i}/merged.yaml")),
            &agent::mapfile::LoadOptions::default(),
        )
        .unwrap();
        assert!(
            merged.grid.census().known_cells() > map_of_robot(i).census().known_cells(),
            "agent {i}'s merged map holds more than its own"
        );
    }
}
