//! The async driver: one task owns a [`Node`], feeds it mesh events, local map updates and
//! ticks, runs estimates on a blocking worker, and writes outputs. Follows mini-redis's shape:
//! [`run`] gets its shutdown from the caller and returns once outputs are flushed and the mesh
//! endpoint is closed.

use crate::clock::SharedClock;
use crate::fsutil;
use crate::http::View;
use crate::mapfile::{self, SaveOptions};
use crate::mesh::Mesh;
use crate::node::merger::EstimateOutcome;
use crate::node::{Node, Now, Outgoing};
use crate::source::MapSource;
use crate::status::StatusJson;
use engine::grid::OccupancyGrid;
use std::future::Future;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::{mpsc, watch};

/// How the driver runs, besides the node's own rates.
#[derive(Debug, Clone)]
pub struct RuntimeOptions {
    /// The loop's tick: source polls, publications, merges and compositions happen on ticks.
    pub tick: Duration,
    /// Where to write merged.pgm, merged.yaml and status.json, if anywhere.
    pub output_dir: Option<PathBuf>,
    /// How often to write them while something changes.
    pub output_interval: Duration,
    /// How often to refresh the published [`View`] when nothing else changed.
    pub status_interval: Duration,
    /// Where to keep the state file ([`crate::state`]), if anywhere.
    pub state_dir: Option<PathBuf>,
    /// How often to write it while something it holds changes.
    pub state_interval: Duration,
}

impl Default for RuntimeOptions {
    fn default() -> Self {
        Self {
            tick: Duration::from_millis(50),
            output_dir: None,
            output_interval: Duration::from_secs(5),
            status_interval: Duration::from_millis(500),
            state_dir: None,
            state_interval: Duration::from_secs(10),
        }
    }
}

/// What a finished run did.
#[derive(Debug, Clone, Copy, Default)]
pub struct RunSummary {
    /// Estimates finished.
    pub estimates: u64,
    /// Compositions.
    pub compositions: u64,
    /// Output writes.
    pub writes: u64,
    /// State file writes begun.
    pub state_writes: u64,
}

/// Runs `node` on `mesh` with `source` until `shutdown` resolves or the mesh closes. The
/// latest [`View`] goes to `view` (the HTTP view and tests read it).
pub async fn run<M: Mesh, S: MapSource>(
    mut node: Node,
    mut mesh: M,
    mut source: S,
    clock: SharedClock,
    options: RuntimeOptions,
    view: watch::Sender<Arc<View>>,
    shutdown: impl Future<Output = ()>,
) -> RunSummary {
    let mut summary = RunSummary::default();
    let mut tick = tokio::time::interval(options.tick);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    // One estimate runs at a time, so one slot is enough.
    // `None`: the job panicked (a bug in the engine), and the next estimate may start.
    let (done_tx, mut done_rx) = mpsc::channel::<Option<EstimateOutcome>>(1);
    let mut last_source_error: Option<String> = None;
    let mut written_at: Option<Duration> = None;
    let mut written_compositions = 0;
    let mut shown_at: Option<Duration> = None;
    let mut shown_compositions = u64::MAX;
    let mut writer: Option<tokio::task::JoinHandle<()>> = None;
    let mut state_writer = StateWriter::default();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            // The caller wants us to stop (signal, test, simulator).
            () = &mut shutdown => break,
            // Something from the mesh: a peer's message, a query, liveliness.
            event = mesh.recv() => match event {
                Some(event) => node.handle(event, Now::of(&*clock)),
                None => {
                    tracing::warn!("mesh endpoint closed; stopping");
                    break;
                }
            },
            // An estimate finished on the worker.
            Some(outcome) = done_rx.recv() => match outcome {
                Some(outcome) => {
                    node.finish_estimate(outcome);
                    summary.estimates += 1;
                }
                None => {
                    tracing::error!("an estimate panicked; merging goes on with the last placements");
                    node.abandon_estimate();
                }
            },
            // The heartbeat: everything that runs at a rate.
            _ = tick.tick() => {
                let now = Now::of(&*clock);
                match source.poll(now.mono) {
                    Ok(update) => {
                        last_source_error = None;
                        if let Some(grid) = update.grid {
                            node.set_local_grid(grid);
                        }
                        if let Some((pose, covariance)) = update.pose {
                            node.set_local_pose(pose, covariance, now);
                        }
                    }
                    Err(e) => {
                        // Logged once per distinct problem: a map saver mid-write retries soon.
                        let text = e.to_string();
                        if last_source_error.as_deref() != Some(&text) {
                            tracing::warn!(error = %text, "local map not read; keeping the last one");
                            last_source_error = Some(text);
                        }
                    }
                }
                send(&mesh, node.poll(now));
                if let Some(job) = node.start_estimate(now) {
                    let done = done_tx.clone();
                    tokio::task::spawn_blocking(move || {
                        // A panic must not leave the node waiting for this outcome forever.
                        let outcome =
                            std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| job.run()))
                                .ok();
                        // Fails only when the loop has ended; the outcome is then moot.
                        if done.blocking_send(outcome).is_err() {
                            tracing::debug!("estimate finished after shutdown");
                        }
                    });
                }
                if node.compose(now) {
                    summary.compositions += 1;
                }
                let compositions = node.stats().compositions;
                let stale = shown_at.is_none_or(|t| now.mono.saturating_sub(t) >= options.status_interval);
                if compositions != shown_compositions || stale {
                    shown_at = Some(now.mono);
                    shown_compositions = compositions;
                    view.send_replace(Arc::new(View {
                        status: StatusJson::of(&node, now),
                        merged: node.merged().cloned(),
                    }));
                }
                let busy = writer.as_ref().is_some_and(|w| !w.is_finished());
                let due = written_at.is_none_or(|t| now.mono.saturating_sub(t) >= options.output_interval);
                if let Some(dir) = options.output_dir.as_ref().filter(|_| due && !busy && compositions != written_compositions) {
                    written_at = Some(now.mono);
                    written_compositions = compositions;
                    let dir = dir.clone();
                    let status = StatusJson::of(&node, now);
                    let merged = node.merged().cloned();
                    summary.writes += 1;
                    writer = Some(tokio::task::spawn_blocking(move || write_outputs(&dir, merged.as_deref(), &status)));
                }
                if let Some(dir) = &options.state_dir {
                    if state_writer.tick(&node, dir, options.state_interval, now) {
                        summary.state_writes += 1;
                    }
                }
            }
        }
    }
    // Flush: wait for a write in progress, then write the final state.
    if let Some(w) = writer.take() {
        if let Err(e) = w.await {
            tracing::warn!(error = %e, "output writer failed");
        }
    }
    let now = Now::of(&*clock);
    node.recompose(now);
    view.send_replace(Arc::new(View {
        status: StatusJson::of(&node, now),
        merged: node.merged().cloned(),
    }));
    if let Some(dir) = &options.output_dir {
        let dir = dir.clone();
        let status = StatusJson::of(&node, now);
        let merged = node.merged().cloned();
        summary.writes += 1;
        if let Err(e) =
            tokio::task::spawn_blocking(move || write_outputs(&dir, merged.as_deref(), &status))
                .await
        {
            tracing::warn!(error = %e, "final output write failed");
        }
    }
    if let Some(dir) = &options.state_dir {
        state_writer.finish().await;
        let (dir, state) = (dir.clone(), node.export_state());
        summary.state_writes += 1;
        match tokio::task::spawn_blocking(move || crate::state::save(&dir, &state)).await {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => tracing::warn!(error = %e, "final state not written"),
            Err(e) => tracing::warn!(error = %e, "final state write failed"),
        }
    }
    if let Err(e) = mesh.close().await {
        tracing::warn!(error = %e, "mesh did not close cleanly");
    }
    summary.estimates = node.stats().estimates;
    summary.compositions = node.stats().compositions;
    tracing::info!(
        estimates = summary.estimates,
        compositions = summary.compositions,
        "agent stopped"
    );
    summary
}

/// Writes the state file on the blocking pool, one write at a time, when what it holds changed
/// ([`Node::state_version`]) and the interval has passed.
#[derive(Default)]
struct StateWriter {
    written_at: Option<Duration>,
    version: Option<u64>,
    task: Option<tokio::task::JoinHandle<()>>,
}

impl StateWriter {
    /// Starts a write if one is due; returns whether it did.
    fn tick(&mut self, node: &Node, dir: &Path, interval: Duration, now: Now) -> bool {
        let busy = self.task.as_ref().is_some_and(|t| !t.is_finished());
        let due = self
            .written_at
            .is_none_or(|t| now.mono.saturating_sub(t) >= interval);
        let version = node.state_version();
        if busy || !due || self.version == Some(version) {
            return false;
        }
        self.written_at = Some(now.mono);
        self.version = Some(version);
        // Grids and features are shared, not copied; encoding happens on the worker.
        let (dir, state) = (dir.to_owned(), node.export_state());
        self.task = Some(tokio::task::spawn_blocking(
            move || match crate::state::save(&dir, &state) {
                Ok(bytes) => tracing::debug!(bytes, "state written"),
                Err(e) => tracing::warn!(error = %e, "state not written"),
            },
        ));
        true
    }

    /// Waits for a write in progress.
    async fn finish(&mut self) {
        if let Some(task) = self.task.take() {
            if let Err(e) = task.await {
                tracing::warn!(error = %e, "state writer failed");
            }
        }
    }
}

fn send<M: Mesh>(mesh: &M, out: Vec<Outgoing>) {
    for message in out {
        let result = match &message {
            Outgoing::Put { key, payload } => mesh.put(key, payload.clone()),
            Outgoing::Request { selector } => mesh.request(selector),
        };
        if let Err(e) = result {
            tracing::warn!(error = %e, "mesh refused a message");
        }
    }
}

/// Writes `merged.pgm` + `merged.yaml` (if there is a merged map) and `status.json` into
/// `dir`, each atomically.
pub fn write_outputs(dir: &Path, merged: Option<&OccupancyGrid>, status: &StatusJson) {
    if let Err(e) = std::fs::create_dir_all(dir) {
        tracing::warn!(dir = %dir.display(), error = %e, "cannot create the output folder");
        return;
    }
    if let Some(grid) = merged {
        if let Err(e) = mapfile::save_map(grid, &dir.join("merged.yaml"), &SaveOptions::default()) {
            tracing::warn!(error = %e, "merged map not written");
        }
    }
    match serde_json::to_vec_pretty(status) {
        Ok(bytes) => {
            let path = dir.join("status.json");
            if let Err(e) = fsutil::atomic_write(&path, &bytes) {
                tracing::warn!(path = %path.display(), error = %e, "status not written");
            }
        }
        Err(e) => tracing::warn!(error = %e, "status not serialised"),
    }
}
