//! Agents on a real mesh in this process: a node on a fixed grid, run by the runtime until the
//! test says stop, its view read for statuses.

use agent::clock::SystemClock;
use agent::http::View;
use agent::mesh::Mesh;
use agent::node::{Node, NodeConfig, Now, Timing};
use agent::runtime::{self, RunSummary, RuntimeOptions};
use agent::source::{ChannelSource, SourceHandle};
use agent::status::StatusJson;
use engine::grid::OccupancyGrid;
use engine::merge::MergeOptions;
use protocol::{RobotId, SwarmId};
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::watch;
use tokio::task::JoinHandle;

/// A node as the tests run it: default rates, one merge thread.
pub fn node(swarm: &SwarmId, robot: RobotId, epoch: u64) -> Node {
    Node::new(NodeConfig {
        swarm: swarm.clone(),
        robot,
        epoch,
        timing: Timing::default(),
        keyframe_interval: 50,
        merge: MergeOptions {
            threads: 1,
            ..MergeOptions::default()
        },
    })
}

/// A running agent.
pub struct LiveAgent {
    /// What it shows.
    pub view: watch::Receiver<Arc<View>>,
    /// Its map source: a new grid goes in here.
    pub source: SourceHandle,
    task: JoinHandle<RunSummary>,
}

/// Runs `node` on `mesh` with `grid` as its map until `stop` turns true.
pub fn start(
    node: Node,
    grid: OccupancyGrid,
    mesh: impl Mesh,
    stop: watch::Receiver<bool>,
) -> LiveAgent {
    let clock = SystemClock::shared();
    let (source, handle) = ChannelSource::new();
    handle.set_grid(grid);
    let (view_tx, view) = watch::channel(Arc::new(View {
        status: StatusJson::of(&node, Now::of(&*clock)),
        merged: None,
    }));
    let mut stop = stop;
    let task = tokio::spawn(runtime::run(
        node,
        mesh,
        source,
        clock,
        RuntimeOptions::default(),
        view_tx,
        async move {
            while !*stop.borrow_and_update() {
                if stop.changed().await.is_err() {
                    break;
                }
            }
        },
    ));
    LiveAgent {
        view,
        source: handle,
        task,
    }
}

impl LiveAgent {
    /// Its status now.
    pub fn status(&self) -> StatusJson {
        self.view.borrow().status.clone()
    }

    /// Waits for it to stop (after `stop` turned true); fails if it takes over 10 s.
    pub async fn stopped(self) -> RunSummary {
        tokio::time::timeout(Duration::from_secs(10), self.task)
            .await
            .expect("the agent stops promptly")
            .expect("the agent's task ends without a panic")
    }
}
