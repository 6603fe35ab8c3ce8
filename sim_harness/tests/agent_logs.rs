//! A simulated swarm runs every agent in one process: each agent's log lines say which agent
//! wrote them.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::io::Write;
use std::sync::{Arc, Mutex};

use sim_harness::scenario::Scenario;
use sim_harness::swarm;
use sim_harness::world::{WorldSpec, generate};

/// The log output, shared with the subscriber's writer.
#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Write for Captured {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(buf);
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[test]
fn each_agents_lines_name_the_agent() {
    let captured = Captured::default();
    let writer = captured.clone();
    tracing_subscriber::fmt()
        // Info from the node's step, warnings only from its estimates (as the default filter).
        .with_env_filter(tracing_subscriber::EnvFilter::new(
            "warn,agent::node=info,agent::node::merger=warn",
        ))
        .with_span_events(tracing_subscriber::fmt::format::FmtSpan::NEW)
        .with_ansi(false)
        .with_writer(move || writer.clone())
        .init();
    let world = generate(&WorldSpec::new(14.0, 10.0, 1)).unwrap();
    swarm::run(&world, &Scenario::new(2, 3.0, 1), &mut |_| {}).unwrap();
    let text = String::from_utf8(captured.0.lock().unwrap().clone()).unwrap();
    // Each agent hears the other come alive, inside its own step.
    for (me, peer) in [("r0", "r1"), ("r1", "r0")] {
        assert!(
            text.lines()
                .any(|l| l.contains(&format!("agent{{me={me}}}"))
                    && l.contains("peer is alive")
                    && l.contains(&format!("robot={peer}"))),
            "no line of {me} hearing {peer}:\n{text}"
        );
        // Its estimates, which run off the stepping thread, name it too, at a level the
        // default filter (`warn`) keeps: their warnings carry it.
        assert!(
            text.lines()
                .any(|l| l.contains(&format!("estimate{{robot={me}}}")) && l.contains("new")),
            "no estimate of {me} opened:\n{text}"
        );
    }
}
