//! The gain-scheduling state machine of one vehicle: pure and synchronous (copper-rs style).
//!
//! Inputs are the vehicle's clock (`now_s`, any monotonic time base in seconds), the tuner's
//! replies and failures; outputs are the gains to apply, the request to send and events to
//! log. It never waits, so neither a slow reply nor an unreachable server can block the control
//! loop that drives it.
//!
//! Rules:
//! - A request goes out on every replanning tick `start + k · period` (k = 0, 1, …), at most one
//!   in flight at a time. Its deadline is `sent + deadline_s` (≤ the period).
//! - A reply strictly before its deadline is applied: the gains become the vehicle's last good
//!   gains and the consecutive-miss counter resets ([`Event::Recovered`] if it was non-zero).
//! - A miss is a request without a usable reply by its deadline ([`MissKind::Late`]), a failed
//!   request (unreachable server, overload, rejection), or a tick skipped while backing off.
//!   Every miss is counted and reported as an [`Event::Miss`]; the vehicle keeps its last good
//!   gains until `max_misses` consecutive misses, then falls back to the nominal gains.
//! - A reply after its deadline is never applied ([`Event::LateReplyIgnored`]).
//! - Unreachable or overloaded: no request before `now + backoff`; the backoff doubles on each
//!   such failure up to `backoff_max_s` and resets on a good reply. Requests stay on the tick
//!   grid, so the first one after the backoff is also the reconnection attempt.

use serde::Serialize;
use taco_core::{FieldError, Gains};

/// Tolerance of time comparisons, s (ticks are computed by multiplication, replies arrive at
/// sums of floating-point times).
const EPS_S: f64 = 1e-9;

/// Settings of the gain-scheduling loop.
#[derive(Debug, Clone, PartialEq)]
pub struct SchedulerConfig {
    /// Time between requests, s (TACO: 0.5 s).
    pub replan_period_s: f64,
    /// A reply must arrive within this time of its request, s; 0 < deadline ≤ period.
    pub deadline_s: f64,
    /// Consecutive misses after which the vehicle flies the nominal gains (≥ 1).
    pub max_misses: u32,
    /// First backoff after an unreachable or overloaded server, s.
    pub backoff_initial_s: f64,
    /// Largest backoff, s.
    pub backoff_max_s: f64,
    /// The fallback gains.
    pub nominal: Gains,
}

impl Default for SchedulerConfig {
    fn default() -> Self {
        Self {
            replan_period_s: 0.5,
            deadline_s: 0.5,
            // The last good gains were chosen for the next 1 s: after two missed periods they
            // are stale.
            max_misses: 2,
            backoff_initial_s: 0.25,
            backoff_max_s: 4.0,
            nominal: Gains::NOMINAL,
        }
    }
}

impl SchedulerConfig {
    /// Checks the settings; the error names the offending field.
    pub fn validate(&self) -> Result<(), FieldError> {
        let p = self.replan_period_s;
        if !(p.is_finite() && p > 0.0) {
            return Err(FieldError::new(
                "replan_period_s",
                format!("replan period must be finite and > 0 s, got {p}"),
            ));
        }
        let d = self.deadline_s;
        if !(d.is_finite() && d > 0.0 && d <= p + EPS_S) {
            return Err(FieldError::new(
                "deadline_s",
                format!("deadline must satisfy 0 < deadline <= replan period ({p} s), got {d} s"),
            ));
        }
        if self.max_misses == 0 {
            return Err(FieldError::new("max_misses", "max misses must be >= 1"));
        }
        let (b0, b1) = (self.backoff_initial_s, self.backoff_max_s);
        if !(b1.is_finite() && b1 > 0.0) {
            return Err(FieldError::new(
                "backoff_max_s",
                format!("backoff must be finite and > 0 s, got {b1} s"),
            ));
        }
        if !(b0.is_finite() && b0 > 0.0 && b0 <= b1) {
            return Err(FieldError::new(
                "backoff_initial_s",
                format!("backoff must satisfy 0 < initial <= max ({b1} s), got {b0} s"),
            ));
        }
        self.nominal.validate().map_err(|e| e.under("nominal"))
    }
}

/// Why a request failed, as the tuner adapter reports it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Failure {
    /// No reply within the deadline.
    Timeout,
    /// Connection refused or lost, server shutting down (gRPC UNAVAILABLE). Starts a backoff.
    Unreachable,
    /// The server shed the request (RESOURCE_EXHAUSTED). Starts a backoff.
    Overloaded,
    /// Any other error: invalid request, server fault, malformed reply.
    Rejected,
}

/// The kinds of miss, counted separately in [`SchedulerStats`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum MissKind {
    /// No usable reply before the deadline.
    Late,
    Unreachable,
    Overloaded,
    Rejected,
    /// A tick without a request because the loop was backing off.
    Skipped,
}

/// A request the driver must send now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ticket {
    pub seq: u64,
    /// Absolute deadline on the scheduler's clock, s.
    pub deadline_s: f64,
    /// The same deadline relative to now, s (for the RPC's timeout).
    pub timeout_s: f64,
}

/// Something worth a log line.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    Miss {
        /// The request that missed (`None` for a skipped tick).
        seq: Option<u64>,
        kind: MissKind,
        consecutive: u32,
    },
    FellBackToNominal {
        consecutive: u32,
    },
    /// A good reply after `after_misses` consecutive misses.
    Recovered {
        after_misses: u32,
    },
    /// A reply that came after its deadline (or for a request no longer awaited); not applied.
    LateReplyIgnored {
        seq: u64,
        late_by_s: f64,
    },
    BackoffStarted {
        until_s: f64,
        backoff_s: f64,
    },
}

/// Where the gains currently flown come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum GainSource {
    /// The gains the vehicle started with.
    Initial,
    /// The last good reply.
    Tuned,
    /// The fallback after `max_misses` consecutive misses.
    Nominal,
}

/// What the driver must do after one input.
#[derive(Debug, Clone, Default, PartialEq)]
#[must_use]
pub struct Output {
    /// Send this request.
    pub request: Option<Ticket>,
    /// Fly these gains from now on.
    pub apply: Option<Gains>,
    pub events: Vec<Event>,
}

/// Counters of one vehicle's loop.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SchedulerStats {
    pub requests: u64,
    /// Replies applied.
    pub replies: u64,
    pub late: u64,
    pub unreachable: u64,
    pub overloaded: u64,
    pub rejected: u64,
    pub skipped: u64,
    /// Replies that arrived after their deadline (also counted as `late` when their request
    /// had not been expired yet).
    pub late_replies_ignored: u64,
    pub fallbacks: u64,
    pub recoveries: u64,
    pub max_consecutive_misses: u32,
}

impl SchedulerStats {
    /// Every kind of miss together.
    pub fn misses(&self) -> u64 {
        self.late + self.unreachable + self.overloaded + self.rejected + self.skipped
    }

    pub fn add(&mut self, o: &Self) {
        self.requests += o.requests;
        self.replies += o.replies;
        self.late += o.late;
        self.unreachable += o.unreachable;
        self.overloaded += o.overloaded;
        self.rejected += o.rejected;
        self.skipped += o.skipped;
        self.late_replies_ignored += o.late_replies_ignored;
        self.fallbacks += o.fallbacks;
        self.recoveries += o.recoveries;
        self.max_consecutive_misses = self.max_consecutive_misses.max(o.max_consecutive_misses);
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Pending {
    seq: u64,
    deadline_s: f64,
}

/// One vehicle's gain-scheduling state machine (see the module docs).
#[derive(Debug, Clone)]
pub struct Scheduler {
    cfg: SchedulerConfig,
    start_s: f64,
    /// Index of the next tick.
    next_tick: u64,
    next_seq: u64,
    in_flight: Option<Pending>,
    /// The last request given up on (to report how late its reply is).
    last_expired: Option<Pending>,
    applied: Gains,
    source: GainSource,
    last_good: Option<Gains>,
    consecutive: u32,
    backoff_s: f64,
    backoff_until_s: f64,
    stats: SchedulerStats,
}

impl Scheduler {
    /// A loop whose first tick is at `start_s`, flying `initial` until the first reply.
    pub fn new(cfg: SchedulerConfig, initial: Gains, start_s: f64) -> Result<Self, FieldError> {
        cfg.validate()?;
        if !start_s.is_finite() {
            return Err(FieldError::new(
                "start_s",
                format!("start time must be finite, got {start_s}"),
            ));
        }
        Ok(Self {
            backoff_s: cfg.backoff_initial_s,
            cfg,
            start_s,
            next_tick: 0,
            next_seq: 0,
            in_flight: None,
            last_expired: None,
            applied: initial,
            source: GainSource::Initial,
            last_good: None,
            consecutive: 0,
            backoff_until_s: f64::NEG_INFINITY,
            stats: SchedulerStats::default(),
        })
    }

    pub fn config(&self) -> &SchedulerConfig {
        &self.cfg
    }

    pub fn stats(&self) -> &SchedulerStats {
        &self.stats
    }

    /// The gains the vehicle should be flying.
    pub fn gains(&self) -> Gains {
        self.applied
    }

    pub fn source(&self) -> GainSource {
        self.source
    }

    pub fn last_good(&self) -> Option<Gains> {
        self.last_good
    }

    pub fn consecutive_misses(&self) -> u32 {
        self.consecutive
    }

    /// The request awaiting its reply, if any.
    pub fn in_flight(&self) -> Option<u64> {
        self.in_flight.map(|p| p.seq)
    }

    /// Time of the next replanning tick, s.
    pub fn next_tick_s(&self) -> f64 {
        self.tick_time(self.next_tick)
    }

    fn tick_time(&self, k: u64) -> f64 {
        self.start_s + k as f64 * self.cfg.replan_period_s
    }

    /// Advances the clock: expires an overdue request and, on a tick, issues the next request
    /// (or skips it while backing off). Call it at least once per control step.
    pub fn tick(&mut self, now_s: f64) -> Output {
        let mut out = Output::default();
        self.expire(now_s, &mut out);
        if now_s + EPS_S < self.next_tick_s() {
            return out;
        }
        // Onto the next grid point after now (a driver that stalled skips the ticks it missed).
        let k = ((now_s - self.start_s) / self.cfg.replan_period_s + EPS_S).floor();
        self.next_tick = (k.max(0.0) as u64 + 1).max(self.next_tick + 1);
        if let Some(p) = self.in_flight.take() {
            // Only reachable when the deadline equals the period up to rounding.
            self.last_expired = Some(p);
            self.miss(MissKind::Late, Some(p.seq), &mut out);
        }
        if now_s + EPS_S < self.backoff_until_s {
            self.miss(MissKind::Skipped, None, &mut out);
            return out;
        }
        let seq = self.next_seq;
        self.next_seq += 1;
        let deadline_s = now_s + self.cfg.deadline_s;
        self.in_flight = Some(Pending { seq, deadline_s });
        self.stats.requests += 1;
        out.request = Some(Ticket {
            seq,
            deadline_s,
            timeout_s: self.cfg.deadline_s,
        });
        out
    }

    /// The tuner answered request `seq` with `gains` at `now_s`.
    pub fn on_reply(&mut self, seq: u64, now_s: f64, gains: Gains) -> Output {
        let mut out = Output::default();
        match self.in_flight {
            Some(p) if p.seq == seq => {
                self.in_flight = None;
                if now_s >= p.deadline_s - EPS_S {
                    self.late_reply(seq, now_s - p.deadline_s, &mut out);
                    self.miss(MissKind::Late, Some(seq), &mut out);
                } else if gains.validate().is_err() {
                    self.miss(MissKind::Rejected, Some(seq), &mut out);
                } else {
                    self.accept(gains, &mut out);
                }
            }
            _ => {
                // Expired already (its miss is counted) or never sent.
                let late_by = match self.last_expired {
                    Some(p) if p.seq == seq => (now_s - p.deadline_s).max(0.0),
                    _ => 0.0,
                };
                self.late_reply(seq, late_by, &mut out);
            }
        }
        out
    }

    /// Request `seq` failed at `now_s`.
    pub fn on_failure(&mut self, seq: u64, now_s: f64, failure: Failure) -> Output {
        let mut out = Output::default();
        let current = matches!(self.in_flight, Some(p) if p.seq == seq);
        if current {
            self.in_flight = None;
            let kind = match failure {
                Failure::Timeout => MissKind::Late,
                Failure::Unreachable => MissKind::Unreachable,
                Failure::Overloaded => MissKind::Overloaded,
                Failure::Rejected => MissKind::Rejected,
            };
            self.miss(kind, Some(seq), &mut out);
        }
        // A stale failure (its request already expired and counted) still says the server is
        // down, so it backs off too, as long as nothing newer has been sent.
        let latest = self.next_seq.checked_sub(1) == Some(seq);
        if matches!(failure, Failure::Unreachable | Failure::Overloaded) && (current || latest) {
            self.backoff_until_s = now_s + self.backoff_s;
            out.events.push(Event::BackoffStarted {
                until_s: self.backoff_until_s,
                backoff_s: self.backoff_s,
            });
            self.backoff_s = (self.backoff_s * 2.0).min(self.cfg.backoff_max_s);
        }
        out
    }

    fn expire(&mut self, now_s: f64, out: &mut Output) {
        if let Some(p) = self.in_flight
            && now_s >= p.deadline_s - EPS_S
        {
            self.in_flight = None;
            self.last_expired = Some(p);
            self.miss(MissKind::Late, Some(p.seq), out);
        }
    }

    fn late_reply(&mut self, seq: u64, late_by_s: f64, out: &mut Output) {
        self.stats.late_replies_ignored += 1;
        out.events.push(Event::LateReplyIgnored { seq, late_by_s });
    }

    fn accept(&mut self, gains: Gains, out: &mut Output) {
        self.stats.replies += 1;
        if self.consecutive > 0 {
            self.stats.recoveries += 1;
            out.events.push(Event::Recovered {
                after_misses: self.consecutive,
            });
        }
        self.consecutive = 0;
        self.backoff_s = self.cfg.backoff_initial_s;
        self.backoff_until_s = f64::NEG_INFINITY;
        self.last_good = Some(gains);
        self.applied = gains;
        self.source = GainSource::Tuned;
        out.apply = Some(gains);
    }

    fn miss(&mut self, kind: MissKind, seq: Option<u64>, out: &mut Output) {
        self.consecutive += 1;
        let s = &mut self.stats;
        match kind {
            MissKind::Late => s.late += 1,
            MissKind::Unreachable => s.unreachable += 1,
            MissKind::Overloaded => s.overloaded += 1,
            MissKind::Rejected => s.rejected += 1,
            MissKind::Skipped => s.skipped += 1,
        }
        s.max_consecutive_misses = s.max_consecutive_misses.max(self.consecutive);
        out.events.push(Event::Miss {
            seq,
            kind,
            consecutive: self.consecutive,
        });
        if self.consecutive >= self.cfg.max_misses && self.applied != self.cfg.nominal {
            self.applied = self.cfg.nominal;
            self.source = GainSource::Nominal;
            self.stats.fallbacks += 1;
            out.apply = Some(self.cfg.nominal);
            out.events.push(Event::FellBackToNominal {
                consecutive: self.consecutive,
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tuned(k: f64) -> Gains {
        let mut g = Gains::NOMINAL.to_array();
        g[0] = k;
        Gains::from_array(g)
    }

    fn sched(max_misses: u32) -> Scheduler {
        Scheduler::new(
            SchedulerConfig {
                max_misses,
                ..Default::default()
            },
            Gains::NOMINAL,
            0.0,
        )
        .unwrap()
    }

    /// Ticks every 10 ms from `from` (inclusive) to `to` (exclusive), collecting the outputs.
    fn run(s: &mut Scheduler, from: f64, to: f64) -> Vec<(f64, Output)> {
        let mut v = Vec::new();
        let mut k = (from / 0.01).round() as u64;
        loop {
            let t = k as f64 * 0.01;
            if t >= to - 1e-12 {
                break;
            }
            let o = s.tick(t);
            if o != Output::default() {
                v.push((t, o));
            }
            k += 1;
        }
        v
    }

    fn misses(o: &Output) -> Vec<MissKind> {
        o.events
            .iter()
            .filter_map(|e| match e {
                Event::Miss { kind, .. } => Some(*kind),
                _ => None,
            })
            .collect()
    }

    #[test]
    fn requests_once_per_period_with_the_deadline() {
        let mut s = sched(2);
        let t0 = s.tick(0.0).request.unwrap();
        assert_eq!(t0.seq, 0);
        assert_eq!(t0.deadline_s, 0.5);
        assert_eq!(t0.timeout_s, 0.5);
        assert_eq!(s.in_flight(), Some(0));
        // Nothing more until the next tick, however often the driver polls.
        for k in 1..50 {
            assert_eq!(s.tick(k as f64 * 0.01), Output::default());
        }
        let _ = s.on_reply(0, 0.05, tuned(7.0));
        let out = run(&mut s, 0.5, 2.0);
        let times: Vec<f64> = out.iter().map(|(t, _)| *t).collect();
        assert_eq!(times.len(), 3);
        for (t, want) in times.iter().zip([0.5, 1.0, 1.5]) {
            assert!((t - want).abs() < 1e-9, "{times:?}");
        }
        assert_eq!(s.stats().requests, 4);
    }

    #[test]
    fn a_good_reply_is_applied_and_kept() {
        let mut s = sched(2);
        let _ = s.tick(0.0);
        let out = s.on_reply(0, 0.004, tuned(8.0));
        assert_eq!(out.apply, Some(tuned(8.0)));
        assert!(out.events.is_empty());
        assert_eq!(s.gains(), tuned(8.0));
        assert_eq!(s.source(), GainSource::Tuned);
        assert_eq!(s.last_good(), Some(tuned(8.0)));
        assert_eq!(s.stats().replies, 1);
        assert_eq!(s.stats().misses(), 0);
    }

    #[test]
    fn misses_are_counted_and_last_good_gains_kept_until_the_limit() {
        let mut s = sched(3);
        let _ = s.tick(0.0);
        let _ = s.on_reply(0, 0.01, tuned(8.0));
        // Requests 1, 2 and 3 get no answer.
        let _ = s.tick(0.5);
        let o = s.tick(1.0);
        assert_eq!(misses(&o), vec![MissKind::Late]);
        assert_eq!(o.apply, None);
        assert_eq!(s.consecutive_misses(), 1);
        assert_eq!(s.gains(), tuned(8.0));
        let o = s.tick(1.5);
        assert_eq!(misses(&o), vec![MissKind::Late]);
        assert_eq!(o.apply, None, "2 < 3 misses: still the last good gains");
        assert_eq!(s.gains(), tuned(8.0));
        // The third consecutive miss falls back to nominal, exactly once.
        let o = s.tick(2.0);
        assert_eq!(o.apply, Some(Gains::NOMINAL));
        assert!(
            o.events
                .contains(&Event::FellBackToNominal { consecutive: 3 })
        );
        assert_eq!(s.source(), GainSource::Nominal);
        assert_eq!(s.last_good(), Some(tuned(8.0)));
        let o = s.tick(2.5);
        assert_eq!(o.apply, None);
        assert_eq!(s.stats().late, 4);
        assert_eq!(s.stats().fallbacks, 1);
        assert_eq!(s.stats().max_consecutive_misses, 4);
    }

    #[test]
    fn the_deadline_expires_between_ticks() {
        let mut s = Scheduler::new(
            SchedulerConfig {
                deadline_s: 0.1,
                ..Default::default()
            },
            Gains::NOMINAL,
            0.0,
        )
        .unwrap();
        let _ = s.tick(0.0);
        assert_eq!(s.tick(0.09), Output::default());
        let o = s.tick(0.1);
        assert_eq!(misses(&o), vec![MissKind::Late]);
        assert_eq!(o.request, None);
        assert_eq!(s.in_flight(), None);
    }

    #[test]
    fn recovers_on_the_next_good_reply() {
        let mut s = sched(2);
        let _ = s.tick(0.0);
        let _ = s.on_reply(0, 0.01, tuned(8.0));
        let _ = s.tick(0.5);
        let _ = s.tick(1.0);
        let o = s.tick(1.5);
        assert_eq!(o.apply, Some(Gains::NOMINAL));
        let seq = o.request.unwrap().seq;
        let o = s.on_reply(seq, 1.52, tuned(9.0));
        assert_eq!(o.apply, Some(tuned(9.0)));
        assert_eq!(o.events, vec![Event::Recovered { after_misses: 2 }]);
        assert_eq!(s.consecutive_misses(), 0);
        assert_eq!(s.source(), GainSource::Tuned);
        assert_eq!(s.stats().recoveries, 1);
        // Counting starts afresh: one miss does not fall back.
        let _ = s.tick(2.0);
        let o = s.tick(2.5);
        assert_eq!(o.apply, None);
        assert_eq!(s.gains(), tuned(9.0));
    }

    #[test]
    fn late_replies_are_ignored() {
        let mut s = sched(2);
        let _ = s.tick(0.0);
        let _ = s.on_reply(0, 0.01, tuned(8.0));
        // Request 1 expires at the tick that sends request 2; its reply comes afterwards.
        let _ = s.tick(0.5);
        let o = s.tick(1.0);
        assert_eq!(misses(&o), vec![MissKind::Late]);
        let o = s.on_reply(1, 1.02, tuned(1.0));
        assert_eq!(o.apply, None);
        assert!(matches!(
            o.events[..],
            [Event::LateReplyIgnored { seq: 1, .. }]
        ));
        assert_eq!(s.gains(), tuned(8.0));
        assert_eq!(
            s.in_flight(),
            Some(2),
            "the current request is still awaited"
        );
        assert_eq!(s.stats().late, 1, "the late reply is not a second miss");
        // A reply after its deadline but before any tick expired it: ignored and one miss.
        let o = s.on_reply(2, 1.5, tuned(2.0));
        assert_eq!(misses(&o), vec![MissKind::Late]);
        assert_eq!(o.apply, Some(Gains::NOMINAL), "second consecutive miss");
        assert_eq!(s.stats().late, 2);
        assert_eq!(s.stats().late_replies_ignored, 2);
        // Replies to unknown requests are ignored too.
        let o = s.on_reply(99, 1.6, tuned(3.0));
        assert_eq!(o.apply, None);
        assert_eq!(s.stats().replies, 1);
    }

    #[test]
    fn invalid_gains_are_a_rejection() {
        let mut s = sched(2);
        let _ = s.tick(0.0);
        let o = s.on_reply(0, 0.01, tuned(f64::NAN));
        assert_eq!(o.apply, None);
        assert_eq!(misses(&o), vec![MissKind::Rejected]);
        assert_eq!(s.gains(), Gains::NOMINAL);
    }

    #[test]
    fn unreachable_backs_off_exponentially_and_resets_on_success() {
        let mut s = Scheduler::new(
            SchedulerConfig {
                max_misses: 100,
                backoff_initial_s: 0.25,
                backoff_max_s: 1.0,
                ..Default::default()
            },
            Gains::NOMINAL,
            0.0,
        )
        .unwrap();
        // Every request fails at once with UNAVAILABLE; record when requests go out.
        let mut sent = Vec::new();
        let mut backoffs = Vec::new();
        for k in 0..800 {
            let t = k as f64 * 0.01;
            let o = s.tick(t);
            if let Some(r) = o.request {
                sent.push(t);
                let o = s.on_failure(r.seq, t + 0.001, Failure::Unreachable);
                assert_eq!(misses(&o), vec![MissKind::Unreachable]);
                for e in o.events {
                    if let Event::BackoffStarted { backoff_s, .. } = e {
                        backoffs.push(backoff_s);
                    }
                }
            }
        }
        assert_eq!(backoffs[..4], [0.25, 0.5, 1.0, 1.0]);
        // 0.25 s: the next tick; 0.5 s: one tick skipped; then 1 s: one request per 1.5 s.
        let want = [0.0, 0.5, 1.5, 3.0, 4.5, 6.0, 7.5];
        assert_eq!(sent.len(), want.len(), "{sent:?}");
        for (a, b) in sent.iter().zip(want) {
            assert!((a - b).abs() < 1e-9, "{sent:?}");
        }
        let st = *s.stats();
        assert_eq!(st.unreachable, 7);
        assert_eq!(st.skipped, 16 - 7);
        assert_eq!(st.misses(), 16, "every tick of 0..8 s is a miss");
        // A good reply resets the backoff: the next failure backs off by the initial value.
        assert!(s.tick(8.0).request.is_none());
        assert!(s.tick(8.5).request.is_none());
        let seq = s.tick(9.0).request.expect("backoff over").seq;
        let _ = s.on_reply(seq, 9.01, tuned(5.0));
        let seq = s.tick(9.5).request.unwrap().seq;
        let o = s.on_failure(seq, 9.5, Failure::Overloaded);
        assert!(o.events.contains(&Event::BackoffStarted {
            until_s: 9.75,
            backoff_s: 0.25
        }));
        assert_eq!(s.stats().overloaded, 1);
    }

    #[test]
    fn timeouts_and_rejections_do_not_back_off() {
        let mut s = sched(10);
        for (k, f) in [Failure::Timeout, Failure::Rejected]
            .into_iter()
            .enumerate()
        {
            let t = k as f64 * 0.5;
            let r = s.tick(t).request.expect("no backoff");
            let o = s.on_failure(r.seq, t + 0.01, f);
            assert!(
                !o.events
                    .iter()
                    .any(|e| matches!(e, Event::BackoffStarted { .. }))
            );
        }
        assert!(s.tick(1.0).request.is_some());
        assert_eq!(s.stats().late, 1);
        assert_eq!(s.stats().rejected, 1);
    }

    #[test]
    fn stale_failures_are_not_counted_twice() {
        let mut s = sched(10);
        let _ = s.tick(0.0);
        let o = s.tick(0.5); // expires 0, sends 1
        assert_eq!(misses(&o), vec![MissKind::Late]);
        let o = s.on_failure(0, 0.6, Failure::Timeout);
        assert_eq!(o, Output::default());
        assert_eq!(s.in_flight(), Some(1));
        assert_eq!(s.stats().misses(), 1);
    }

    #[test]
    fn a_stalled_driver_resumes_on_the_grid() {
        let mut s = sched(10);
        let _ = s.tick(0.0);
        let _ = s.on_reply(0, 0.01, tuned(8.0));
        // No call between 0.01 and 1.73 s: one request at 1.73, the next on the grid at 2.0.
        let o = s.tick(1.73);
        assert!(o.request.is_some());
        assert!((s.next_tick_s() - 2.0).abs() < 1e-9);
    }

    #[test]
    fn nominal_initial_gains_do_not_count_as_a_fallback() {
        let mut s = sched(1);
        let _ = s.tick(0.0);
        let o = s.tick(0.5);
        assert_eq!(o.apply, None);
        assert_eq!(s.stats().fallbacks, 0);
        // Initial gains other than nominal do fall back.
        let mut s = Scheduler::new(
            SchedulerConfig {
                max_misses: 1,
                ..Default::default()
            },
            tuned(3.0),
            0.0,
        )
        .unwrap();
        let _ = s.tick(0.0);
        assert_eq!(s.tick(0.5).apply, Some(Gains::NOMINAL));
    }

    #[test]
    fn config_is_validated() {
        let mut nominal = Gains::NOMINAL;
        nominal.kv[1] = -1.0;
        let bad = [
            (
                SchedulerConfig {
                    replan_period_s: 0.0,
                    ..Default::default()
                },
                "replan_period_s",
            ),
            (
                SchedulerConfig {
                    deadline_s: 0.6,
                    ..Default::default()
                },
                "deadline_s",
            ),
            (
                SchedulerConfig {
                    deadline_s: f64::NAN,
                    ..Default::default()
                },
                "deadline_s",
            ),
            (
                SchedulerConfig {
                    max_misses: 0,
                    ..Default::default()
                },
                "max_misses",
            ),
            (
                SchedulerConfig {
                    backoff_initial_s: 2.0,
                    backoff_max_s: 1.0,
                    ..Default::default()
                },
                "backoff_initial_s",
            ),
            (
                SchedulerConfig {
                    backoff_max_s: f64::INFINITY,
                    ..Default::default()
                },
                "backoff_max_s",
            ),
            (
                SchedulerConfig {
                    nominal,
                    ..Default::default()
                },
                "nominal.kv_y",
            ),
        ];
        for (c, field) in bad {
            let e = Scheduler::new(c.clone(), Gains::NOMINAL, 0.0).unwrap_err();
            assert_eq!(e.field, field, "{c:?}: {e}");
            assert_eq!(c.validate(), Err(e));
        }
        assert!(SchedulerConfig::default().validate().is_ok());
        let e = Scheduler::new(SchedulerConfig::default(), Gains::NOMINAL, f64::NAN).unwrap_err();
        assert_eq!(e.field, "start_s");
    }
}
