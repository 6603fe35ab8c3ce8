//! The swarm on real Zenoh peer sessions over loopback: the same simulation, but every message
//! crosses a real TCP connection.
//!
//! Sessions live on a tokio runtime of their own; the simulation loop stays synchronous and
//! reads what has arrived at each step. Messages travel in wall-clock time while the robots
//! move in simulated time, so each step waits a little (see [`STEP_PAUSE`]) to let them land;
//! a run is then slower than on the memory mesh and not exactly reproducible.

use crate::scenario::Scenario;
use crate::swarm::{Outcome, Sim, SimError, robot_id};
use crate::world::World;
use agent::clock::ManualClock;
use agent::mesh::Mesh;
use agent::mesh::zenoh::{ZenohMesh, ZenohSettings};
use protocol::SwarmId;
use std::sync::Arc;
use std::time::Duration;

/// Wall-clock pause per simulated step, so that messages sent in one step arrive by the next.
const STEP_PAUSE: Duration = Duration::from_millis(2);

/// Runs `scenario` with one Zenoh peer session per agent, all on 127.0.0.1.
pub(crate) fn run(
    world: &World,
    scenario: &Scenario,
    clock: Arc<ManualClock>,
    swarm: &SwarmId,
    progress: &mut dyn FnMut(f64),
) -> Result<Outcome, SimError> {
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .map_err(|e| SimError::Scenario(format!("cannot start the tokio runtime: {e}")))?;
    let meshes = runtime.block_on(open_all(swarm, scenario.robots))?;
    let sim = Sim::new(world, scenario, clock, swarm, meshes)?;
    let (outcome, meshes) = sim.run(progress, &mut |_| std::thread::sleep(STEP_PAUSE))?;
    runtime.block_on(async {
        for mesh in meshes {
            if let Err(e) = mesh.close().await {
                tracing::warn!(error = %e, "closing a session");
            }
        }
    });
    Ok(outcome)
}

/// The first session listens on a free loopback port; the others listen too and connect to it
/// (Zenoh's peer gossip then joins them all). No multicast: nothing leaves the machine.
async fn open_all(swarm: &SwarmId, robots: usize) -> Result<Vec<ZenohMesh>, SimError> {
    let listen = vec!["tcp/127.0.0.1:0".to_owned()];
    let first = ZenohSettings {
        listen: listen.clone(),
        ..ZenohSettings::default()
    };
    let mesh0 = ZenohMesh::open(&first, swarm, &robot_id(0)).await?;
    let hub = mesh0
        .locators()
        .await
        .into_iter()
        .find(|l| l.starts_with("tcp/127.0.0.1:"))
        .ok_or_else(|| SimError::Scenario("the first session has no loopback locator".into()))?;
    let others = ZenohSettings {
        listen,
        connect: vec![hub],
        ..ZenohSettings::default()
    };
    let mut meshes = vec![mesh0];
    for i in 1..robots {
        meshes.push(ZenohMesh::open(&others, swarm, &robot_id(i)).await?);
    }
    Ok(meshes)
}
