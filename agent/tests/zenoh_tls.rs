//! Mutual TLS and access control on real Zenoh sessions over loopback, with certificates made
//! by `deploy/tls-certs.sh`: strangers (plain TCP, or TLS with another CA's certificate) never
//! join; a swarm robot cannot publish on another robot's keys nor announce another robot; a
//! certificate of the swarm CA outside the roster gets no snapshot; and two agents still merge
//! each other's maps.
//!
//! The hand-made peers are bare Zenoh sessions (not [`ZenohMesh`]), so that they can do what
//! an honest agent never does. Each check has a control that must pass in the same run (the
//! robot's own keys do arrive), so that a broken set-up cannot pass for a working filter.

#![allow(clippy::unwrap_used, clippy::expect_used)]

mod support;

use agent::mesh::zenoh::{TlsSettings, ZenohMesh, ZenohSettings};
use agent::mesh::{Mesh, MeshEvent};
use agent::status::{StatusJson, XyTheta};
use engine::geometry::se2;
use protocol::{RobotId, SwarmId};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};
use support::live::{self, LiveAgent};
use support::{assert_close, map_of_robot};
use tokio::sync::watch;
use tokio::time::timeout;
use zenoh::liveliness::LivelinessToken;
use zenoh::sample::SampleKind;
use zenoh::{Config, Session, Wait};

/// How long a check waits for what must arrive.
const WAIT: Duration = Duration::from_secs(10);

/// How long a check watches for what must not arrive, after its control arrived.
const QUIET: Duration = Duration::from_millis(1500);

/// The swarm CA and certificates, made once per test in a temporary folder.
struct Certs {
    dir: tempfile::TempDir,
}

impl Certs {
    /// A swarm CA with certificates for `names`, and a second, unrelated CA ("rogue") with
    /// certificates for `rogue_names`.
    fn make(names: &[&str], rogue_names: &[&str]) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy/tls-certs.sh");
        for (ca, names) in [("swarm", names), ("rogue", rogue_names)] {
            let ca_dir = dir.path().join(ca);
            let run = |args: &[&str]| {
                let out = Command::new(&script)
                    .arg(&ca_dir)
                    .args(args)
                    .output()
                    .expect("running deploy/tls-certs.sh (needs bash and openssl)");
                assert!(
                    out.status.success(),
                    "tls-certs.sh {args:?}: {}",
                    String::from_utf8_lossy(&out.stderr)
                );
            };
            run(&["ca"]);
            for name in names {
                run(&["cert", name]);
            }
        }
        Self { dir }
    }

    fn file(&self, ca: &str, name: &str, file: &str) -> PathBuf {
        self.dir.path().join(ca).join(name).join(file)
    }

    /// `name`'s files under the CA `ca`, as the agent takes them.
    fn settings(&self, ca: &str, name: &str, roster: &[&str]) -> TlsSettings {
        TlsSettings {
            ca: self.file(ca, name, "ca.pem"),
            cert: self.file(ca, name, "robot.pem"),
            key: self.file(ca, name, "robot-key.pem"),
            roster: roster.iter().map(|r| RobotId::new(r).unwrap()).collect(),
            local_ros2_domain: None,
        }
    }
}

fn swarm(test: &str) -> SwarmId {
    SwarmId::new(&format!("tls{}-{test}", std::process::id())).unwrap()
}

fn robot(name: &str) -> RobotId {
    RobotId::new(name).unwrap()
}

/// An agent's mesh with TLS (and access control when `roster` is not empty), listening on a
/// free loopback port.
async fn open_agent(
    certs: &Certs,
    swarm: &SwarmId,
    name: &str,
    roster: &[&str],
    connect: &[String],
) -> ZenohMesh {
    let settings = ZenohSettings {
        listen: vec!["tls/127.0.0.1:0".to_owned()],
        connect: connect.to_vec(),
        multicast: false,
        config_file: None,
        tls: Some(certs.settings("swarm", name, roster)),
    };
    timeout(WAIT, ZenohMesh::open(&settings, swarm, &robot(name)))
        .await
        .expect("opening the agent's session timed out")
        .unwrap_or_else(|e| panic!("opening {name}: {e}"))
}

/// The one `tls/127.0.0.1:PORT` locator of `mesh`.
async fn tls_locator(mesh: &ZenohMesh) -> String {
    let locators = mesh.locators().await;
    locators
        .iter()
        .find(|l| l.starts_with("tls/127.0.0.1:"))
        .cloned()
        .unwrap_or_else(|| panic!("no loopback TLS locator in {locators:?}"))
}

/// A bare Zenoh peer session connecting to `endpoint`, with a TLS identity when given.
/// `session`'s liveliness token for robot `robot` of `swarm` (its own, or a forged one).
async fn alive_token(session: &Session, swarm: &SwarmId, robot: &str) -> LivelinessToken {
    session
        .liveliness()
        .declare_token(format!("swarm/{swarm}/{robot}/alive"))
        .await
        .unwrap()
}

async fn bare_peer(endpoint: &str, tls: Option<&TlsSettings>) -> Session {
    let mut config = Config::default();
    let mut set = |key: &str, value: String| config.insert_json5(key, &value).unwrap();
    set("mode", "\"peer\"".to_owned());
    set("scouting/multicast/enabled", "false".to_owned());
    set("listen/endpoints", "[]".to_owned());
    set("connect/endpoints", format!("[\"{endpoint}\"]"));
    if let Some(tls) = tls {
        let path = |p: &Path| format!("\"{}\"", p.display());
        set("transport/link/tls/root_ca_certificate", path(&tls.ca));
        set("transport/link/tls/connect_certificate", path(&tls.cert));
        set("transport/link/tls/connect_private_key", path(&tls.key));
        set("transport/link/tls/enable_mtls", "true".to_owned());
        set(
            "transport/link/tls/verify_name_on_connect",
            "false".to_owned(),
        );
    }
    timeout(WAIT, zenoh::open(config))
        .await
        .expect("opening a bare session timed out")
        .unwrap()
}

/// The keys of every sample and liveliness token `session` hears under the swarm, as they come.
struct Ears {
    heard: tokio::sync::mpsc::UnboundedReceiver<String>,
    _samples: zenoh::pubsub::Subscriber<()>,
    _tokens: zenoh::pubsub::Subscriber<()>,
}

async fn listen_to(session: &Session, swarm: &SwarmId) -> Ears {
    let (tx, heard) = tokio::sync::mpsc::unbounded_channel();
    let everything = format!("swarm/{swarm}/**");
    let samples = session
        .declare_subscriber(&everything)
        .callback({
            let tx = tx.clone();
            move |s| {
                tx.send(format!("sample {}", s.key_expr())).ok();
            }
        })
        .await
        .unwrap();
    let tokens = session
        .liveliness()
        .declare_subscriber(&everything)
        .history(true)
        .callback(move |s| {
            if s.kind() == SampleKind::Put {
                tx.send(format!("token {}", s.key_expr())).ok();
            }
        })
        .await
        .unwrap();
    Ears {
        heard,
        _samples: samples,
        _tokens: tokens,
    }
}

impl Ears {
    /// Waits up to `wait` for a heard key that starts with `what`.
    async fn hear(&mut self, what: &str, wait: Duration) -> bool {
        let deadline = tokio::time::Instant::now() + wait;
        loop {
            match tokio::time::timeout_at(deadline, self.heard.recv()).await {
                Ok(Some(heard)) if heard.starts_with(what) => return true,
                Ok(Some(_)) => {}
                Ok(None) | Err(_) => return false,
            }
        }
    }

    /// Everything heard within `wait`.
    async fn all(&mut self, wait: Duration) -> Vec<String> {
        let mut all = Vec::new();
        let deadline = tokio::time::Instant::now() + wait;
        while let Ok(Some(heard)) = tokio::time::timeout_at(deadline, self.heard.recv()).await {
            all.push(heard);
        }
        all
    }
}

/// What `mesh` delivers within `wait`, as `sample KEY`, `alive ROBOT`, `query KEY`.
async fn mesh_events(mesh: &mut ZenohMesh, wait: Duration) -> Vec<String> {
    let mut events = Vec::new();
    let deadline = tokio::time::Instant::now() + wait;
    while let Ok(Some(event)) = tokio::time::timeout_at(deadline, mesh.recv()).await {
        events.push(describe(event));
    }
    events
}

fn describe(event: MeshEvent) -> String {
    match event {
        MeshEvent::Sample { key, .. } => format!("sample {key}"),
        MeshEvent::Liveliness { robot, alive } => format!("alive {robot} {alive}"),
        MeshEvent::Query { key, reply, .. } => {
            reply.send(b"snapshot".to_vec());
            format!("query {key}")
        }
        MeshEvent::Reply { key, .. } => format!("reply {key}"),
    }
}

/// Publishes on the agent's grid key every 100 ms until dropped, as a running agent does.
fn keep_publishing(mesh: &ZenohMesh, swarm: &SwarmId, name: &str) -> tokio::task::JoinHandle<()> {
    let session = mesh.session().clone();
    let key = format!("swarm/{swarm}/{name}/grid");
    tokio::spawn(async move {
        loop {
            if session.put(&key, vec![1, 2, 3]).await.is_err() {
                return;
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
    })
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn peers_without_a_swarm_certificate_never_join() {
    let certs = Certs::make(&["r0", "r1"], &["r1"]);
    let swarm = swarm("strangers");
    let mut agent = open_agent(&certs, &swarm, "r0", &["r0", "r1"], &[]).await;
    let tls = tls_locator(&agent).await;
    let tcp = tls.replacen("tls/", "tcp/", 1);
    let publishing = keep_publishing(&agent, &swarm, "r0");

    // A plain TCP peer dialling the TLS port, and a TLS peer whose certificate (CN r1, a
    // roster name) is signed by another CA.
    let plain = bare_peer(&tcp, None).await;
    let rogue = bare_peer(&tls, Some(&certs.settings("rogue", "r1", &[]))).await;
    // The control: the same bare peer with r1's real certificate.
    let member = bare_peer(&tls, Some(&certs.settings("swarm", "r1", &[]))).await;
    let mut strangers = Vec::new();
    let mut stranger_tokens = Vec::new();
    for session in [&plain, &rogue] {
        strangers.push(listen_to(session, &swarm).await);
        stranger_tokens.push(alive_token(session, &swarm, "r9").await);
    }
    let mut ears = listen_to(&member, &swarm).await;
    let _token = alive_token(&member, &swarm, "r1").await;
    for session in [&plain, &rogue] {
        session
            .put(format!("swarm/{swarm}/r9/grid"), vec![9])
            .await
            .unwrap();
    }

    assert!(
        ears.hear(&format!("token swarm/{swarm}/r0/alive"), WAIT)
            .await,
        "the member hears the agent's token"
    );
    assert!(
        ears.hear(&format!("sample swarm/{swarm}/r0/grid"), WAIT)
            .await,
        "the member hears the agent's samples"
    );
    // The strangers announce and publish as r9: the agent hears the member's r1 only.
    let heard_by_agent = mesh_events(&mut agent, QUIET).await;
    assert_eq!(heard_by_agent, ["alive r1 true"]);
    for (name, mut stranger) in ["plain TCP", "rogue CA"].into_iter().zip(strangers) {
        // Its own r9 token and samples come back to it locally; nothing else may.
        let mut heard = stranger.all(QUIET).await;
        heard.retain(|key| !key.contains("/r9/"));
        assert!(heard.is_empty(), "the {name} peer heard {heard:?}");
    }
    for (name, session) in [("plain TCP", &plain), ("rogue CA", &rogue)] {
        let peers: Vec<_> = session.info().peers_zid().await.collect();
        assert!(
            peers.is_empty(),
            "the {name} peer is connected to {peers:?}"
        );
    }
    assert_eq!(agent.session().info().peers_zid().await.count(), 1);
    drop(stranger_tokens);

    publishing.abort();
    for session in [plain, rogue, member] {
        session.close().await.unwrap();
    }
    agent.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_robot_cannot_speak_for_another_and_outsiders_cannot_query() {
    let roster = ["r0", "r1", "r2"];
    let certs = Certs::make(&["r0", "r1", "stranger"], &[]);
    let swarm = swarm("acl");
    let mut agent = open_agent(&certs, &swarm, "r0", &roster, &[]).await;
    let tls = tls_locator(&agent).await;
    let member = bare_peer(&tls, Some(&certs.settings("swarm", "r1", &[]))).await;
    let stranger = bare_peer(&tls, Some(&certs.settings("swarm", "stranger", &[]))).await;

    // r1 announces r2 and itself, and publishes on r2's and r0's keys, then on its own: in the
    // same order on the same link, so once its own sample is in, the forged ones would be too.
    let forged_token = alive_token(&member, &swarm, "r2").await;
    let own_token = alive_token(&member, &swarm, "r1").await;
    let mut events = Vec::new();
    let deadline = Instant::now() + WAIT;
    let own_sample = format!("sample swarm/{swarm}/r1/grid");
    while !events.contains(&own_sample) {
        assert!(
            Instant::now() < deadline,
            "r1's own sample never came: {events:?}"
        );
        for key in ["r2/grid", "r2/pose", "r0/links", "r1/grid"] {
            member
                .put(format!("swarm/{swarm}/{key}"), vec![7])
                .await
                .unwrap();
        }
        events.extend(mesh_events(&mut agent, Duration::from_millis(200)).await);
    }
    events.extend(mesh_events(&mut agent, QUIET).await);
    assert!(events.contains(&"alive r1 true".to_owned()), "{events:?}");
    for event in &events {
        assert!(
            event == "alive r1 true" || *event == own_sample,
            "r1 spoke for another robot: {event}"
        );
    }

    // A query from the stranger (a certificate of the swarm CA, not in the roster) never
    // reaches the agent and gets no answer; the member's does and gets one.
    let ask = |session: &Session| {
        session
            .get(format!("swarm/{swarm}/*/snapshot"))
            .timeout(Duration::from_secs(2))
            .wait()
            .unwrap()
    };
    let stranger_replies = ask(&stranger);
    let queries = mesh_events(&mut agent, QUIET).await;
    assert!(
        queries.is_empty(),
        "the stranger's query arrived: {queries:?}"
    );
    let mut stranger_answers = 0;
    while let Ok(reply) = stranger_replies.recv_async().await {
        stranger_answers += usize::from(reply.result().is_ok());
    }
    assert_eq!(stranger_answers, 0, "the stranger got a snapshot");

    let member_replies = ask(&member);
    let queries = mesh_events(&mut agent, QUIET).await;
    assert_eq!(queries, [format!("query swarm/{swarm}/r0/snapshot")]);
    let reply = timeout(WAIT, member_replies.recv_async())
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        reply.result().unwrap().payload().to_bytes().as_ref(),
        b"snapshot"
    );

    drop((forged_token, own_token));
    for session in [member, stranger] {
        session.close().await.unwrap();
    }
    agent.close().await.unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn two_agents_merge_each_others_maps_over_tls_with_access_control() {
    let roster = ["r0", "r1"];
    let certs = Certs::make(&roster, &[]);
    let swarm = swarm("merge");
    let mesh0 = open_agent(&certs, &swarm, "r0", &roster, &[]).await;
    let hub = tls_locator(&mesh0).await;
    let mesh1 = open_agent(&certs, &swarm, "r1", &roster, &[hub]).await;
    let (stop_tx, stop_rx) = watch::channel(false);
    let agents: Vec<LiveAgent> = [mesh0, mesh1]
        .into_iter()
        .enumerate()
        .map(|(i, mesh)| {
            let node = live::node(&swarm, robot(roster[i]), 1000 + i as u64);
            live::start(node, map_of_robot(i), mesh, stop_rx.clone())
        })
        .collect();
    let start = Instant::now();
    loop {
        let statuses: Vec<StatusJson> = agents.iter().map(LiveAgent::status).collect();
        if statuses
            .iter()
            .all(|s| s.peers.len() == 1 && s.peers.iter().all(|p| p.merged))
        {
            for status in &statuses {
                let me: usize = status.robot_id[1..].parse().unwrap();
                let peer = &status.peers[0];
                let XyTheta { x, y, theta } = peer.transform.unwrap();
                assert_close(me, 1 - me, &se2(x, y, theta));
            }
            break;
        }
        assert!(
            start.elapsed() < Duration::from_secs(30),
            "not merged: {statuses:#?}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    stop_tx.send(true).unwrap();
    for agent in agents {
        agent.stopped().await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_local_ros2_router_gets_ros2_keys_over_loopback_tcp_and_nothing_of_the_swarm() {
    let roster = ["r0"];
    let certs = Certs::make(&roster, &[]);
    let swarm = swarm("ros2");
    let domain = 4;
    let settings = ZenohSettings {
        listen: vec!["tls/127.0.0.1:0".to_owned(), "tcp/127.0.0.1:0".to_owned()],
        multicast: false,
        tls: Some(TlsSettings {
            local_ros2_domain: Some(domain),
            ..certs.settings("swarm", "r0", &roster)
        }),
        ..ZenohSettings::default()
    };
    let mut agent = timeout(WAIT, ZenohMesh::open(&settings, &swarm, &robot("r0")))
        .await
        .unwrap()
        .unwrap();
    let locators = agent.locators().await;
    let tcp = locators
        .iter()
        .find(|l| l.starts_with("tcp/127.0.0.1:"))
        .unwrap_or_else(|| panic!("no loopback TCP locator in {locators:?}"));
    // The robot's rmw_zenoh router, as a plain session on loopback TCP.
    let router = bare_peer(tcp, None).await;
    let (ros_tx, mut ros_rx) = tokio::sync::mpsc::unbounded_channel();
    let _agent_ros = agent
        .session()
        .declare_subscriber(format!("{domain}/**"))
        .callback(move |s| {
            ros_tx.send(s.key_expr().to_string()).ok();
        })
        .await
        .unwrap();
    let mut router_ears = listen_to(&router, &swarm).await;
    let (router_tx, mut router_rx) = tokio::sync::mpsc::unbounded_channel();
    let _router_ros = router
        .declare_subscriber(format!("{domain}/**"))
        .callback(move |s| {
            router_tx.send(s.key_expr().to_string()).ok();
        })
        .await
        .unwrap();
    let publishing = keep_publishing(&agent, &swarm, "r0");

    // Both ways on the domain's keys: the router's /map reaches the agent, and the agent's
    // merged map reaches the router.
    let map_key = format!("{domain}/map/nav_msgs::msg::dds_::OccupancyGrid_/RIHS01_x");
    let merged_key = format!("{domain}/swarm/merged_map/nav_msgs::msg::dds_::OccupancyGrid_/x");
    let deadline = Instant::now() + WAIT;
    let (mut agent_got_map, mut router_got_merged) = (false, false);
    while !(agent_got_map && router_got_merged) {
        assert!(
            Instant::now() < deadline,
            "ROS 2 keys over loopback TCP: agent heard the map {agent_got_map}, \
             router heard the merged map {router_got_merged}"
        );
        // A forged swarm sample first, on the same link: it must not arrive.
        router
            .put(format!("swarm/{swarm}/r5/grid"), vec![1])
            .await
            .unwrap();
        router.put(&map_key, vec![1]).await.unwrap();
        agent.session().put(&merged_key, vec![2]).await.unwrap();
        tokio::time::sleep(Duration::from_millis(200)).await;
        while let Ok(key) = ros_rx.try_recv() {
            agent_got_map |= key == map_key;
        }
        while let Ok(key) = router_rx.try_recv() {
            router_got_merged |= key == merged_key;
        }
    }
    let events = mesh_events(&mut agent, QUIET).await;
    assert!(
        events.is_empty(),
        "the router reached the swarm's keys: {events:?}"
    );
    let mut heard = router_ears.all(QUIET).await;
    // Its own r5 samples come back to it locally; the agent's token and grid must not.
    heard.retain(|key| !key.contains("/r5/"));
    assert!(heard.is_empty(), "the router heard the swarm: {heard:?}");

    publishing.abort();
    router.close().await.unwrap();
    agent.close().await.unwrap();
}

/// The loopback TLS locator `session` listens on, from its admin space (`@/<zid>/<mode>`).
async fn admin_locator(session: &Session, mode: &str) -> String {
    let replies = session
        .get(format!("@/{}/{mode}", session.zid()))
        .await
        .unwrap();
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        let info: serde_json::Value = serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
        if let Some(locator) = info["locators"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|l| l.as_str())
            .find(|l| l.starts_with("tls/127.0.0.1:"))
        {
            return locator.to_owned();
        }
    }
    panic!("no loopback TLS locator in {session:?}'s admin space");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn robots_that_meet_through_a_router_link_directly_and_are_checked_by_certificate() {
    let roster = ["r0", "r1"];
    let certs = Certs::make(&["r0", "r1", "hub"], &[]);
    let swarm = swarm("router");

    // The swarm's zenohd (tls.toml's set-up), in process: router mode with the hub's
    // certificate, not in the roster.
    let hub = certs.settings("swarm", "hub", &[]);
    let mut config = Config::default();
    let mut set = |key: &str, value: String| config.insert_json5(key, &value).unwrap();
    let path = |p: &Path| format!("\"{}\"", p.display());
    set("mode", "\"router\"".to_owned());
    set("scouting/multicast/enabled", "false".to_owned());
    set("adminspace/enabled", "true".to_owned());
    set("listen/endpoints", "[\"tls/127.0.0.1:0\"]".to_owned());
    set("transport/link/protocols", "[\"tls\"]".to_owned());
    set("transport/link/tls/root_ca_certificate", path(&hub.ca));
    set("transport/link/tls/listen_certificate", path(&hub.cert));
    set("transport/link/tls/listen_private_key", path(&hub.key));
    set("transport/link/tls/enable_mtls", "true".to_owned());
    let router = zenoh::open(config).await.unwrap();
    let hub_locator = admin_locator(&router, "router").await;

    // Both connect to the hub only; the agent listens, so the member can dial it once the hub
    // has told it where.
    let mut agent = open_agent(
        &certs,
        &swarm,
        "r0",
        &roster,
        std::slice::from_ref(&hub_locator),
    )
    .await;
    let member = bare_peer(&hub_locator, Some(&certs.settings("swarm", "r1", &[]))).await;
    let _forged_token = alive_token(&member, &swarm, "r0").await;
    let _own_token = alive_token(&member, &swarm, "r1").await;
    let own_sample = format!("sample swarm/{swarm}/r1/grid");
    let mut events = Vec::new();
    let deadline = Instant::now() + WAIT;
    while !events.contains(&own_sample) {
        assert!(
            Instant::now() < deadline,
            "r1's own sample never came: {events:?}"
        );
        for key in ["r0/grid", "r0/pose", "r1/grid"] {
            member
                .put(format!("swarm/{swarm}/{key}"), vec![7])
                .await
                .unwrap();
        }
        events.extend(mesh_events(&mut agent, Duration::from_millis(200)).await);
    }
    events.extend(mesh_events(&mut agent, QUIET).await);
    assert!(events.contains(&"alive r1 true".to_owned()), "{events:?}");
    for event in &events {
        assert!(
            event == "alive r1 true" || *event == own_sample,
            "r1 spoke for another robot: {event}"
        );
    }
    // What came, came over the direct link, under r1's certificate.
    let peers: Vec<_> = agent.session().info().peers_zid().await.collect();
    assert_eq!(peers, [member.zid()]);

    member.close().await.unwrap();
    agent.close().await.unwrap();
    router.close().await.unwrap();
}
