//! Time as the runtime sees it: a monotonic clock for rates and timeouts, and wall-clock
//! nanoseconds for message stamps. Injected, so the simulator can run agents in simulated
//! time and tests can step it.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

/// A source of time. `now` is monotonic (time since the clock started); `unix_nanos` is only
/// for stamps, never compared across robots.
pub trait Clock: Send + Sync + 'static {
    /// Monotonic time since this clock started.
    fn now(&self) -> Duration;
    /// Nanoseconds since the UNIX epoch on this robot's clock.
    fn unix_nanos(&self) -> u64;
}

/// A shared clock.
pub type SharedClock = Arc<dyn Clock>;

/// The machine's clocks.
#[derive(Debug, Clone)]
pub struct SystemClock {
    start: Instant,
}

impl SystemClock {
    /// A clock starting now.
    pub fn new() -> Self {
        Self {
            start: Instant::now(),
        }
    }

    /// The same, shared.
    pub fn shared() -> SharedClock {
        Arc::new(Self::new())
    }
}

impl Default for SystemClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for SystemClock {
    fn now(&self) -> Duration {
        self.start.elapsed()
    }

    fn unix_nanos(&self) -> u64 {
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
    }
}

/// A clock that moves only when told to (tests and simulated time).
#[derive(Debug, Default)]
pub struct ManualClock {
    nanos: AtomicU64,
    unix_start_nanos: u64,
}

impl ManualClock {
    /// A clock at zero whose stamps start at `unix_start_nanos`.
    pub fn new(unix_start_nanos: u64) -> Arc<Self> {
        Arc::new(Self {
            nanos: AtomicU64::new(0),
            unix_start_nanos,
        })
    }

    /// Moves the clock forward.
    pub fn advance(&self, by: Duration) {
        let by = u64::try_from(by.as_nanos()).unwrap_or(u64::MAX);
        self.nanos.fetch_add(by, Ordering::SeqCst);
    }

    /// Sets the clock to `to` if that is later than now (it never goes back).
    pub fn advance_to(&self, to: Duration) {
        let to = u64::try_from(to.as_nanos()).unwrap_or(u64::MAX);
        self.nanos.fetch_max(to, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> Duration {
        Duration::from_nanos(self.nanos.load(Ordering::SeqCst))
    }

    fn unix_nanos(&self) -> u64 {
        self.unix_start_nanos
            .saturating_add(self.nanos.load(Ordering::SeqCst))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn manual_clock_moves_only_forward() {
        let clock = ManualClock::new(1_000);
        clock.advance(Duration::from_millis(5));
        clock.advance_to(Duration::from_millis(2));
        assert_eq!(clock.now(), Duration::from_millis(5));
        assert_eq!(clock.unix_nanos(), 1_000 + 5_000_000);
    }

    #[test]
    fn system_clock_is_monotonic() {
        let clock = SystemClock::new();
        let a = clock.now();
        let b = clock.now();
        assert!(b >= a);
        assert!(clock.unix_nanos() > 1_600_000_000_000_000_000);
    }
}
