//! Packet delay without `netem`: the robot's outgoing packets go to netfilter's user-space
//! queue (an iptables `NFQUEUE` rule, [`super::netns::Network::set_delay`]), and this holds
//! each one for the delay before letting it go. Like `netem delay` on the robot's side of its
//! veth: every packet, TCP's acknowledgements too, so a round trip between two robots grows by
//! twice the delay. With a jitter each packet is held the delay plus a seeded uniform share of
//! the jitter and released when due, so packets overtake each other (netem's reordering by
//! jitter).

use anyhow::{Context, Result};
use rand::{Rng, SeedableRng};
use std::collections::BTreeMap;
use std::io::ErrorKind;
use std::time::{Duration, Instant};

/// The queue number the rule sends packets to.
pub const QUEUE: u16 = 0;
/// Packets the kernel holds for us before it drops more (netem's default limit is 1000).
const QUEUE_MAX_LEN: u32 = 10_000;

/// When a packet that arrived at `now` is due: `delay` plus `jitter` times a draw in [0, 1).
pub fn due(now: Instant, delay: Duration, jitter: Duration, draw: f64) -> Instant {
    now + delay + jitter.mul_f64(draw.clamp(0.0, 1.0))
}

/// Holds every packet of queue [`QUEUE`] for `delay` plus up to `jitter` (drawn from `seed`),
/// for ever. Run it in the robot's namespace (netfilter queues are per namespace) before the
/// rule is added.
pub fn serve(delay: Duration, jitter: Duration, seed: u64) -> Result<()> {
    let mut queue = nfq::Queue::open().context("opening a netfilter queue socket")?;
    queue.bind(QUEUE).context("binding netfilter queue 0")?;
    // Only the verdict matters: the kernel keeps the packet, we copy none of it.
    queue.set_copy_range(QUEUE, 0)?;
    queue.set_queue_max_len(QUEUE, QUEUE_MAX_LEN)?;
    // A full queue drops, as a full netem queue does, instead of letting packets skip the delay.
    queue.set_fail_open(QUEUE, false)?;
    queue.set_nonblocking(true);
    eprintln!(
        "delay: holding packets {} ms + up to {} ms",
        delay.as_millis(),
        jitter.as_millis()
    );
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    // By due time, then arrival: equal due times keep their order.
    let mut held: BTreeMap<(Instant, u64), nfq::Message> = BTreeMap::new();
    let mut arrivals = 0u64;
    loop {
        loop {
            match queue.recv() {
                Ok(msg) => {
                    let at = due(Instant::now(), delay, jitter, rng.random::<f64>());
                    held.insert((at, arrivals), msg);
                    arrivals += 1;
                }
                Err(e) if e.kind() == ErrorKind::WouldBlock => break,
                Err(e) => return Err(e).context("reading the netfilter queue"),
            }
        }
        let now = Instant::now();
        while let Some(entry) = held.first_entry().filter(|e| e.key().0 <= now) {
            let mut msg = entry.remove();
            msg.set_verdict(nfq::Verdict::Accept);
            queue.verdict(msg).context("releasing a packet")?;
        }
        let next = held
            .first_key_value()
            .map_or(Duration::from_millis(1), |((at, _), _)| {
                at.saturating_duration_since(now)
            });
        std::thread::sleep(next.min(Duration::from_millis(1)));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_packet_is_due_after_the_delay_and_within_the_jitter() {
        let now = Instant::now();
        let ms = Duration::from_millis;
        assert_eq!(due(now, ms(50), ms(0), 0.7), now + ms(50));
        assert_eq!(due(now, ms(0), ms(20), 0.5), now + ms(10));
        assert_eq!(due(now, ms(0), ms(20), 7.0), now + ms(20));
        // A later packet with a smaller draw overtakes an earlier one: reordering.
        let first = due(now, ms(0), ms(20), 0.9);
        let second = due(now + ms(1), ms(0), ms(20), 0.1);
        assert!(second < first);
    }
}
