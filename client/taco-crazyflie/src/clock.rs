//! The bridge's clock. A real vehicle always flies on [`WallClock`] with the gain loop in
//! `Pacing::Realtime`; a simulated vehicle may also fly on a [`VirtualClock`] (faster than real
//! time, with the gain loop in `Pacing::Lockstep`, which stops the clock while a request is
//! out and applies each reply after its measured round trip).

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use taco_gain_loop::gain_loop::Pacing;

/// A monotonic clock in seconds from its start.
pub trait Clock: Send + Sync {
    fn now_s(&self) -> f64;
    /// Returns at `t_s` (or at once if that has passed).
    fn sleep_until(&self, t_s: f64);
    /// The gain loop's pacing on this clock.
    fn pacing(&self) -> Pacing;
}

/// The wall clock.
#[derive(Debug, Clone, Copy)]
pub struct WallClock {
    origin: Instant,
}

impl WallClock {
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
        }
    }
}

impl Default for WallClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for WallClock {
    fn now_s(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }

    fn sleep_until(&self, t_s: f64) {
        let at = Duration::from_secs_f64(t_s.max(0.0));
        if let Some(d) = at.checked_sub(self.origin.elapsed()) {
            std::thread::sleep(d);
        }
    }

    fn pacing(&self) -> Pacing {
        Pacing::Realtime
    }
}

/// Simulated time that advances only when the control loop sleeps.
#[derive(Debug, Clone, Default)]
pub struct VirtualClock {
    bits: Arc<AtomicU64>,
}

impl VirtualClock {
    pub fn new() -> Self {
        Self::default()
    }
}

impl Clock for VirtualClock {
    fn now_s(&self) -> f64 {
        f64::from_bits(self.bits.load(Ordering::Acquire))
    }

    fn sleep_until(&self, t_s: f64) {
        if t_s > self.now_s() {
            self.bits.store(t_s.to_bits(), Ordering::Release);
        }
    }

    fn pacing(&self) -> Pacing {
        Pacing::Lockstep
    }
}

impl<C: Clock + ?Sized> Clock for Arc<C> {
    fn now_s(&self) -> f64 {
        (**self).now_s()
    }
    fn sleep_until(&self, t_s: f64) {
        (**self).sleep_until(t_s)
    }
    fn pacing(&self) -> Pacing {
        (**self).pacing()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn virtual_clock_moves_only_forward_when_slept() {
        let c = VirtualClock::new();
        assert_eq!(c.now_s(), 0.0);
        c.sleep_until(0.25);
        let c2 = c.clone();
        assert_eq!(c2.now_s(), 0.25);
        c.sleep_until(0.1);
        assert_eq!(c.now_s(), 0.25);
        assert_eq!(c.pacing(), Pacing::Lockstep);
    }

    #[test]
    fn wall_clock_sleeps() {
        let c = WallClock::new();
        c.sleep_until(0.02);
        assert!(c.now_s() >= 0.02);
        assert_eq!(c.pacing(), Pacing::Realtime);
    }
}
