//! Packet delay without `netem`: the robot's outgoing packets go to netfilter's user-space
//! queue (an iptables `NFQUEUE` rule, [`super::netns::Network::set_delay`]), and this holds
//! each one for the delay before letting it go, in order. Like `netem delay` on the robot's
//! side of its veth: every packet, TCP's acknowledgements too, so a round trip between two
//! robots grows by twice the delay.

use anyhow::{Context, Result};
use std::collections::VecDeque;
use std::io::ErrorKind;
use std::time::{Duration, Instant};

/// The queue number the rule sends packets to.
pub const QUEUE: u16 = 0;
/// Packets the kernel holds for us before it drops more (netem's default limit is 1000).
const QUEUE_MAX_LEN: u32 = 10_000;

/// Holds every packet of queue [`QUEUE`] for `delay`, for ever. Run it in the robot's
/// namespace (netfilter queues are per namespace) before the rule is added.
pub fn serve(delay: Duration) -> Result<()> {
    let mut queue = nfq::Queue::open().context("opening a netfilter queue socket")?;
    queue.bind(QUEUE).context("binding netfilter queue 0")?;
    // Only the verdict matters: the kernel keeps the packet, we copy none of it.
    queue.set_copy_range(QUEUE, 0)?;
    queue.set_queue_max_len(QUEUE, QUEUE_MAX_LEN)?;
    // A full queue drops, as a full netem queue does, instead of letting packets skip the delay.
    queue.set_fail_open(QUEUE, false)?;
    queue.set_nonblocking(true);
    eprintln!("delay: holding packets {} ms", delay.as_millis());
    let mut held: VecDeque<(Instant, nfq::Message)> = VecDeque::new();
    loop {
        loop {
            match queue.recv() {
                Ok(msg) => held.push_back((Instant::now() + delay, msg)),
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) => return Err(e).context("reading the netfilter queue"),
            }
        }
        let now = Instant::now();
        while held.front().is_some_and(|(due, _)| *due <= now) {
            if let Some((_, mut msg)) = held.pop_front() {
                msg.set_verdict(nfq::Verdict::Accept);
                queue.verdict(msg).context("releasing a packet")?;
            }
        }
        let next = held.front().map_or(Duration::from_millis(1), |(due, _)| {
            due.saturating_duration_since(now)
        });
        std::thread::sleep(next.min(Duration::from_millis(1)));
    }
}
