//! A [`Mesh`] over a real Zenoh peer session.
//!
//! One [`ZenohMesh`] is one Zenoh session in peer mode. It announces its robot with a liveliness
//! token on `swarm/<swarm>/<robot>/alive`, watches the swarm's tokens, subscribes to everything
//! under `swarm/<swarm>/**`, and serves its snapshot key with a queryable.
//!
//! Zenoh calls back on its own threads, and those callbacks never block: they `try_send` into
//! bounded channels that [`Mesh::recv`] and [`Mesh::try_recv`] read.
//!
//! - Samples, queries and replies share one fair queue of [`EVENT_CAPACITY`], served round
//!   robin by source (the robot a key names), so that one peer's flood delays that peer, not
//!   the others. When it is full an event is dropped (the newest of the longest queue),
//!   counted ([`ZenohMesh::dropped_events`]) and logged at most once a second. Losing a sample
//!   is repaired by the protocol's keyframes; a query dropped this way finishes with no answer
//!   and the peer asks again.
//! - Liveliness has its own channel of [`LIVELINESS_CAPACITY`], so a flood of samples cannot
//!   crowd out a robot's arrival or departure, and it is read first. If even that channel
//!   fills up, later changes are kept as each robot's latest state and handed out after the
//!   queued ones: liveliness is coalesced, never lost.
//!
//! Nothing here blocks its caller for long. [`Mesh::put`] publishes with
//! [`CongestionControl::Drop`], so a congested link costs at most Zenoh's `wait_before_drop`
//! (1 ms by default, 50 ms for a message in fragments). A request's `get`, and the answer to a
//! query, may wait on a congested link (Zenoh resolves them synchronously even when awaited), so
//! they run on tokio's blocking pool.
//!
//! Zenoh's stable API does not say which port a `…:0` listener was given, so the session
//! enables Zenoh's admin space (read-only: Zenoh's default permissions, which this module does
//! not change) and [`ZenohMesh::locators`] reads its own `@/<zid>/peer` entry.

mod channels;
mod tls;

pub use tls::{DEFAULT_TLS_LISTEN, TlsSettings, access_control};

use super::{Mesh, MeshError, MeshEvent, Responder};
use channels::{Inbox, Outbox, channels};
use protocol::keys::swarm_everything;
use protocol::{KeyKind, RobotId, SwarmId, key, parse_key, swarm_wildcard};
use std::path::PathBuf;
use std::time::Duration;
use tokio::runtime::{Handle, RuntimeFlavor};
use tokio::sync::watch;
use zenoh::key_expr::KeyExpr;
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::Subscriber;
use zenoh::qos::CongestionControl;
use zenoh::query::{ConsolidationMode, Query, QueryTarget, Queryable, Reply, Selector};
use zenoh::sample::{Locality, Sample, SampleKind};
use zenoh::{Config, Session, Wait};

/// Samples, queries and replies waiting to be read before new ones are dropped.
pub const EVENT_CAPACITY: usize = 1024;

/// Liveliness changes waiting to be read before further ones are coalesced per robot.
pub const LIVELINESS_CAPACITY: usize = 256;

/// How long [`ZenohMesh::open`] watches for another agent's token on our robot id.
pub const DUPLICATE_CHECK_TIMEOUT: Duration = Duration::from_millis(500);

/// How long a [`Mesh::request`] waits for answers.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(5);

/// The selector parameter that names who asks for snapshots (`…/snapshot?from=<robot>`), so
/// that peers can budget their answers per requester.
pub const REQUESTER_PARAMETER: &str = "from";

/// How long [`ZenohMesh::locators`] waits for the session's admin space.
const ADMIN_TIMEOUT: Duration = Duration::from_secs(1);

/// Settings for a Zenoh peer session.
///
/// `Default` gives no endpoints and multicast scouting **off** (the agent's own configuration
/// turns it on by default); with no `listen` endpoints Zenoh keeps its default listener.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ZenohSettings {
    /// Endpoints to listen on, such as `tcp/127.0.0.1:7447` (port 0 picks a free port; see
    /// [`ZenohMesh::locators`]). Empty keeps Zenoh's default (or the config file's).
    pub listen: Vec<String>,
    /// Endpoints to connect to: peers or a router. Empty keeps the config file's.
    pub connect: Vec<String>,
    /// Multicast scouting: find peers on the local network without naming them.
    pub multicast: bool,
    /// A Zenoh JSON5 configuration to start from; the mode (always `peer`), `listen`,
    /// `connect`, `multicast` and `tls` are applied on top of it.
    pub config_file: Option<PathBuf>,
    /// Mutual TLS with the swarm's CA and, with a roster, access control. `None`: links as
    /// the endpoints (or the file) say, usually plain TCP.
    pub tls: Option<TlsSettings>,
}

/// One agent's endpoint on a Zenoh peer session.
pub struct ZenohMesh {
    session: Session,
    robot: RobotId,
    outbox: Outbox,
    inbox: Inbox,
    runtime: Handle,
    declared: Declared,
}

/// What the session declared for us, undeclared on [`Mesh::close`].
struct Declared {
    token: LivelinessToken,
    liveliness: Subscriber<()>,
    samples: Subscriber<()>,
    snapshot: Queryable<()>,
}

impl std::fmt::Debug for ZenohMesh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohMesh")
            .field("robot", &self.robot)
            .field("zid", &self.session.zid().to_string())
            .finish_non_exhaustive()
    }
}

impl ZenohMesh {
    /// Opens a peer session for `robot` in `swarm`.
    ///
    /// Fails with [`MeshError::DuplicateId`] when another agent's token on
    /// `swarm/<swarm>/<robot>/alive` appears within [`DUPLICATE_CHECK_TIMEOUT`] (so every
    /// open takes at least that long); two agents that start at the same moment can both miss
    /// each other, and the token of an agent that crashed lingers until its Zenoh lease ends.
    /// Needs a multi-thread tokio runtime (Zenoh refuses the current-thread one).
    pub async fn open(
        settings: &ZenohSettings,
        swarm: &SwarmId,
        robot: &RobotId,
    ) -> Result<Self, MeshError> {
        let runtime = Handle::try_current()
            .map_err(|e| MeshError::Zenoh(format!("a Zenoh session needs a tokio runtime: {e}")))?;
        if runtime.runtime_flavor() == RuntimeFlavor::CurrentThread {
            return Err(MeshError::Zenoh(
                "a Zenoh session needs a multi-thread tokio runtime".to_owned(),
            ));
        }
        let config = session_config(settings, swarm)?;
        let session = zenoh::open(config)
            .await
            .map_err(|e| MeshError::Zenoh(format!("opening the session: {e}")))?;
        let (outbox, inbox) = channels();
        match declare(&session, swarm, robot, &outbox, &runtime).await {
            Ok(declared) => {
                tracing::info!(%swarm, %robot, zid = %session.zid(), "zenoh mesh open");
                Ok(Self {
                    session,
                    robot: robot.clone(),
                    outbox,
                    inbox,
                    runtime,
                    declared,
                })
            }
            Err(err) => {
                // The declaration error is the one the caller gets; a failure to close the
                // half-open session on top of it only matters for debugging.
                if let Err(close) = session.close().await {
                    tracing::debug!("closing the half-open session: {close}");
                }
                Err(err)
            }
        }
    }

    /// The locators this session listens on, with the real port when port 0 was asked (for
    /// tests and logs). Empty if the session's admin space does not answer.
    pub async fn locators(&self) -> Vec<String> {
        let selector = format!("@/{}/peer", self.session.zid());
        let replies = match self.session.get(&selector).timeout(ADMIN_TIMEOUT).await {
            Ok(replies) => replies,
            Err(e) => {
                tracing::warn!("asking the admin space for our locators: {e}");
                return Vec::new();
            }
        };
        let mut locators = Vec::new();
        while let Ok(reply) = replies.recv_async().await {
            let Ok(sample) = reply.result() else {
                continue;
            };
            match serde_json::from_slice::<serde_json::Value>(&sample.payload().to_bytes()) {
                Ok(info) => locators.extend(
                    info.get("locators")
                        .and_then(serde_json::Value::as_array)
                        .into_iter()
                        .flatten()
                        .filter_map(serde_json::Value::as_str)
                        .map(str::to_owned),
                ),
                Err(e) => tracing::warn!("reading our admin space entry: {e}"),
            }
        }
        locators
    }

    /// The Zenoh session, for other traffic on the same connections (ROS 2 topics: see
    /// [`crate::ros2_node`]). Closed with the mesh.
    pub fn session(&self) -> &Session {
        &self.session
    }

    /// Events lost so far because the event channel was full.
    pub fn dropped_events(&self) -> u64 {
        self.outbox.dropped()
    }
}

/// The session configuration: the file (if any), then peer mode and `settings` on top.
fn session_config(settings: &ZenohSettings, swarm: &SwarmId) -> Result<Config, MeshError> {
    let mut config = match &settings.config_file {
        Some(path) => Config::from_file(path)
            .map_err(|e| MeshError::Config(format!("{}: {e}", path.display())))?,
        None => Config::default(),
    };
    let mut insert = |key: &str, value: String| {
        config
            .insert_json5(key, &value)
            .map_err(|e| MeshError::Config(format!("{key} = {value}: {e}")))
    };
    insert("mode", "\"peer\"".to_owned())?;
    if !settings.listen.is_empty() {
        insert("listen/endpoints", json_list(&settings.listen)?)?;
    } else if settings.tls.is_some() && settings.config_file.is_none() {
        // Zenoh's default listener is plain TCP, which the TLS-only link list refuses.
        insert(
            "listen/endpoints",
            json_list(&[DEFAULT_TLS_LISTEN.to_owned()])?,
        )?;
    }
    if !settings.connect.is_empty() {
        insert("connect/endpoints", json_list(&settings.connect)?)?;
    }
    insert("scouting/multicast/enabled", settings.multicast.to_string())?;
    // Read-only by Zenoh's default permissions; it is how `locators` learns the bound ports.
    insert("adminspace/enabled", "true".to_owned())?;
    if let Some(tls) = &settings.tls {
        tls::apply(&mut config, tls, swarm)?;
    }
    Ok(config)
}

fn json_list(items: &[String]) -> Result<String, MeshError> {
    serde_json::to_string(items).map_err(|e| MeshError::Config(format!("{items:?}: {e}")))
}

/// Checks that our robot id is free, then declares everything the endpoint needs.
async fn declare(
    session: &Session,
    swarm: &SwarmId,
    robot: &RobotId,
    outbox: &Outbox,
    runtime: &Handle,
) -> Result<Declared, MeshError> {
    let alive_key = key(swarm, robot, KeyKind::Alive);

    // Any token on our own key seen before we declare ours belongs to another agent.
    let (own_token_seen, mut own_token) = watch::channel(false);
    let liveliness = session
        .liveliness()
        .declare_subscriber(swarm_wildcard(swarm, KeyKind::Alive))
        .history(true)
        .callback({
            let outbox = outbox.clone();
            let own = robot.clone();
            move |sample| on_liveliness(&outbox, &own, &own_token_seen, &sample)
        })
        .await
        .map_err(zenoh_error("declaring the liveliness subscriber"))?;
    if duplicate_present(&mut own_token).await {
        return Err(MeshError::DuplicateId(robot.to_string()));
    }

    let samples = session
        .declare_subscriber(swarm_everything(swarm))
        .allowed_origin(Locality::Remote)
        .callback({
            let outbox = outbox.clone();
            let own = robot.clone();
            move |sample| on_sample(&outbox, &own, &sample)
        })
        .await
        .map_err(zenoh_error("declaring the swarm subscriber"))?;

    let snapshot_key = key(swarm, robot, KeyKind::Snapshot);
    let snapshot = session
        .declare_queryable(&snapshot_key)
        .allowed_origin(Locality::Remote)
        .callback({
            let outbox = outbox.clone();
            let runtime = runtime.clone();
            let snapshot_key = snapshot_key.clone();
            move |query| on_query(&outbox, &runtime, &snapshot_key, query)
        })
        .await
        .map_err(zenoh_error("declaring the snapshot queryable"))?;

    // Last, so that peers never see our token before we can hear them.
    let token = session
        .liveliness()
        .declare_token(&alive_key)
        .await
        .map_err(zenoh_error("declaring the liveliness token"))?;

    Ok(Declared {
        token,
        liveliness,
        samples,
        snapshot,
    })
}

/// Whether another agent's token on our key shows up within [`DUPLICATE_CHECK_TIMEOUT`].
///
/// The liveliness subscriber (declared just before, with history) flags `own_token` when our
/// key appears. A one-shot liveliness `get` is not enough: it asks only the peers connected at
/// that moment, and the other agent's token may reach us only once gossip has connected us to
/// that agent, which can be after `zenoh::open` returns (a `get`-only check let a live
/// duplicate in now and then in `tests/zenoh_mesh.rs`). The subscriber hears it whenever it
/// comes within the window.
async fn duplicate_present(own_token: &mut watch::Receiver<bool>) -> bool {
    let seen =
        tokio::time::timeout(DUPLICATE_CHECK_TIMEOUT, own_token.wait_for(|seen| *seen)).await;
    // `wait_for` fails only if the sender is gone with the subscriber, which we still hold.
    matches!(seen, Ok(Ok(_)))
}

fn zenoh_error(doing: &'static str) -> impl FnOnce(zenoh::Error) -> MeshError {
    move |e| MeshError::Zenoh(format!("{doing}: {e}"))
}

/// A token of the swarm appeared or went away. Our own key only feeds the duplicate check.
fn on_liveliness(
    outbox: &Outbox,
    own: &RobotId,
    own_token_seen: &watch::Sender<bool>,
    sample: &Sample,
) {
    let Ok(parsed) = parse_key(sample.key_expr().as_str()) else {
        let key = sample.key_expr();
        tracing::debug!(%key, "ignoring a liveliness token outside the protocol");
        return;
    };
    if parsed.kind != KeyKind::Alive {
        return;
    }
    let alive = sample.kind() == SampleKind::Put;
    if parsed.robot == *own {
        if alive {
            own_token_seen.send_replace(true);
        }
        return;
    }
    outbox.liveliness(parsed.robot, alive);
}

/// A sample published under the swarm by someone else.
fn on_sample(outbox: &Outbox, own: &RobotId, sample: &Sample) {
    let key = sample.key_expr().as_str();
    let Ok(parsed) = parse_key(key) else {
        tracing::debug!(%key, "ignoring a sample outside the protocol");
        return;
    };
    if parsed.robot == *own
        || matches!(parsed.kind, KeyKind::Alive | KeyKind::Snapshot)
        || sample.kind() != SampleKind::Put
    {
        return;
    }
    let event = MeshEvent::Sample {
        key: key.to_owned(),
        payload: sample.payload().to_bytes().into_owned(),
    };
    outbox.event(parsed.robot.as_str(), event);
}

/// A peer asks for our snapshot: hand the query to the runtime with a way to answer it.
fn on_query(outbox: &Outbox, runtime: &Handle, snapshot_key: &str, query: Query) {
    // Read before the query moves into the responder.
    let requester = query
        .parameters()
        .get(REQUESTER_PARAMETER)
        .filter(|name| RobotId::new(name).is_ok())
        .map(str::to_owned);
    let reply_key = snapshot_key.to_owned();
    let runtime = runtime.clone();
    // Dropping the responder drops the query, which finishes it with no answer.
    let reply = Responder::new(move |payload| {
        // The answer takes the query's congestion control and may wait on a congested link:
        // send it from the blocking pool, not from the caller's loop.
        runtime.spawn_blocking(move || {
            if let Err(e) = query.reply(&reply_key, payload).wait() {
                tracing::warn!(key = %reply_key, "answering a snapshot query: {e}");
            }
        });
    });
    // Queries queue by who they say they are: one that floods waits behind the others.
    let source = requester.clone().unwrap_or_default();
    let event = MeshEvent::Query {
        key: snapshot_key.to_owned(),
        requester,
        reply,
    };
    outbox.event(&source, event);
}

/// An answer to one of our requests.
fn on_reply(outbox: &Outbox, own: &RobotId, reply: &Reply) {
    let sample = match reply.result() {
        Ok(sample) => sample,
        Err(e) => {
            tracing::debug!("a peer answered a request with an error: {:?}", e.payload());
            return;
        }
    };
    let key = sample.key_expr().as_str();
    match parse_key(key) {
        Ok(parsed) if parsed.robot == *own => {}
        Ok(parsed) => {
            let event = MeshEvent::Reply {
                key: key.to_owned(),
                payload: sample.payload().to_bytes().into_owned(),
            };
            outbox.event(parsed.robot.as_str(), event);
        }
        Err(_) => tracing::debug!(%key, "ignoring a reply outside the protocol"),
    }
}

impl Mesh for ZenohMesh {
    fn put(&self, key: &str, payload: Vec<u8>) -> Result<(), MeshError> {
        let key_expr = KeyExpr::try_from(key).map_err(|e| MeshError::Key {
            key: key.to_owned(),
            reason: e.to_string(),
        })?;
        self.session
            .put(key_expr, payload)
            .congestion_control(CongestionControl::Drop)
            .allowed_destination(Locality::Remote)
            .wait()
            .map_err(|e| MeshError::Zenoh(format!("publishing on `{key}`: {e}")))
    }

    fn request(&self, selector: &str) -> Result<(), MeshError> {
        // Parse now, so that a bad selector is the caller's error rather than a log line.
        let parsed = Selector::try_from(selector.to_owned()).map_err(|e| MeshError::Key {
            key: selector.to_owned(),
            reason: e.to_string(),
        })?;
        let mut parameters = parsed.parameters().clone();
        parameters.insert(REQUESTER_PARAMETER, self.robot.as_str());
        let parsed = Selector::owned(parsed.key_expr().clone(), parameters);
        let session = self.session.clone();
        let outbox = self.outbox.clone();
        let own = self.robot.clone();
        let selector = selector.to_owned();
        // Sending the query may wait on a congested link; answers arrive in the callback.
        self.runtime.spawn_blocking(move || {
            let sent = session
                .get(parsed)
                .target(QueryTarget::All)
                .consolidation(ConsolidationMode::None)
                .allowed_destination(Locality::Remote)
                .timeout(REQUEST_TIMEOUT)
                .callback(move |reply| on_reply(&outbox, &own, &reply))
                .wait();
            if let Err(e) = sent {
                tracing::warn!(%selector, "sending a request: {e}");
            }
        });
        Ok(())
    }

    async fn recv(&mut self) -> Option<MeshEvent> {
        self.inbox.recv().await
    }

    fn try_recv(&mut self) -> Option<MeshEvent> {
        self.inbox.try_recv()
    }

    async fn close(self) -> Result<(), MeshError> {
        let Self {
            session, declared, ..
        } = self;
        let mut failures = Vec::new();
        // The token first, so that peers see us leave as early as possible.
        if let Err(e) = declared.token.undeclare().await {
            failures.push(format!("liveliness token: {e}"));
        }
        if let Err(e) = declared.liveliness.undeclare().await {
            failures.push(format!("liveliness subscriber: {e}"));
        }
        if let Err(e) = declared.samples.undeclare().await {
            failures.push(format!("swarm subscriber: {e}"));
        }
        if let Err(e) = declared.snapshot.undeclare().await {
            failures.push(format!("snapshot queryable: {e}"));
        }
        if let Err(e) = session.close().await {
            failures.push(format!("session: {e}"));
        }
        if failures.is_empty() {
            Ok(())
        } else {
            Err(MeshError::Zenoh(format!(
                "closing: {}",
                failures.join("; ")
            )))
        }
    }
}
