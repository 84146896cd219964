//! The driver of the gain-scheduling loop, shared by every kind of vehicle: one [`Scheduler`]
//! per vehicle, requests sent on a tokio runtime, replies fed back through a channel. The
//! control loop calls [`GainLoop::poll`] once per control step; it never waits on the network
//! in [`Pacing::Realtime`].
//!
//! [`Pacing::Lockstep`] is for simulation: the simulated clock stops while requests are out,
//! and each reply is delivered at `sent + measured round-trip time` on the simulated clock, so
//! the flight sees the real latency (and the real misses) but the result does not depend on
//! how fast the simulator runs.

use std::sync::Arc;
use std::sync::mpsc;
use std::time::{Duration, Instant};

use serde::Serialize;
use taco_core::{FieldError, Gains};

use crate::scheduler::{Event, GainSource, Scheduler, SchedulerConfig, SchedulerStats};
use crate::tuner::{Snapshot, TuneError, TuneReply, TuneRequest, Tuner};

/// The vehicle side of the loop: what a simulated batch and a real Crazyflie both provide.
pub trait Fleet {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Whether vehicle `i` still flies and wants gains.
    fn is_active(&self, i: usize) -> bool;
    /// State and upcoming reference of vehicle `i` now.
    fn observe(&self, i: usize) -> Snapshot;
    /// Vehicle `i` flies `gains` from its next control step on.
    fn apply_gains(&mut self, i: usize, gains: &Gains);
    /// Vehicle `i`'s airframe, sent with every request; `None` (the default) is the
    /// Crazyflie 2.0.
    fn airframe(&self, _i: usize) -> Option<taco_core::Airframe> {
        None
    }
}

/// How the loop's clock relates to the wall clock.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Simulated time, stopped while requests are out (see the module docs).
    Lockstep,
    /// The clock is the wall clock (real vehicles, real-time simulation): replies are applied
    /// when they arrive, never waited for.
    Realtime,
}

/// One change of a vehicle's gains.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GainChange {
    pub t_s: f64,
    pub vehicle: usize,
    pub gains: [f64; 8],
    pub source: GainSource,
}

struct Completion {
    vehicle: usize,
    seq: u64,
    sent_s: f64,
    latency: Duration,
    result: Result<TuneReply, TuneError>,
}

/// One scheduler per vehicle plus the plumbing to a [`Tuner`].
pub struct GainLoop<T: Tuner> {
    tuner: Arc<T>,
    rt: tokio::runtime::Handle,
    pacing: Pacing,
    ids: Vec<String>,
    schedulers: Vec<Scheduler>,
    tx: mpsc::Sender<Completion>,
    rx: mpsc::Receiver<Completion>,
    outstanding: usize,
    /// Lockstep: completions waiting for their arrival time on the loop's clock.
    due: Vec<(f64, Completion)>,
    latencies_ms: Vec<Vec<f64>>,
    changes: Vec<GainChange>,
    /// Lockstep: every reply lands this long after its request, whatever its real round trip.
    modelled_latency_s: Option<f64>,
}

impl<T: Tuner> GainLoop<T> {
    /// A loop for vehicles `ids` flying `initial[i]`, with its first tick at `start_s`. Fails
    /// on an invalid `cfg` or `start_s` (see [`Scheduler::new`]), or if `initial` is not one
    /// gain set per id.
    pub fn new(
        tuner: Arc<T>,
        rt: tokio::runtime::Handle,
        pacing: Pacing,
        cfg: &SchedulerConfig,
        ids: Vec<String>,
        initial: &[Gains],
        start_s: f64,
    ) -> Result<Self, FieldError> {
        if ids.len() != initial.len() {
            return Err(FieldError::new(
                "initial",
                format!(
                    "{} vehicle ids but {} initial gain sets",
                    ids.len(),
                    initial.len()
                ),
            ));
        }
        let schedulers = initial
            .iter()
            .map(|g| Scheduler::new(cfg.clone(), *g, start_s))
            .collect::<Result<Vec<_>, _>>()?;
        let (tx, rx) = mpsc::channel();
        Ok(Self {
            tuner,
            rt,
            pacing,
            latencies_ms: vec![Vec::new(); ids.len()],
            ids,
            schedulers,
            tx,
            rx,
            outstanding: 0,
            due: Vec::new(),
            changes: Vec::new(),
            modelled_latency_s: None,
        })
    }

    /// Lockstep only: every reply is applied exactly `latency` after its request on the
    /// simulated clock (at the first control step at or after it), however long it really
    /// took — flights then do not depend on the machine's speed and are reproducible. Real
    /// round trips are still recorded ([`Self::latencies_ms`]); a request that outlives its
    /// deadline still fails.
    pub fn with_modelled_latency(mut self, latency: Duration) -> Self {
        self.modelled_latency_s = Some(latency.as_secs_f64());
        self
    }

    pub fn len(&self) -> usize {
        self.schedulers.len()
    }

    pub fn is_empty(&self) -> bool {
        self.schedulers.is_empty()
    }

    pub fn stats(&self, i: usize) -> &SchedulerStats {
        self.schedulers[i].stats()
    }

    pub fn scheduler(&self, i: usize) -> &Scheduler {
        &self.schedulers[i]
    }

    /// Round-trip times of vehicle `i`'s applied replies, ms.
    pub fn latencies_ms(&self, i: usize) -> &[f64] {
        &self.latencies_ms[i]
    }

    /// Every change of gains so far, in time order.
    pub fn gain_changes(&self) -> &[GainChange] {
        &self.changes
    }

    /// One control step at `now_s` on the loop's clock: applies what has arrived, expires what
    /// is overdue, sends what is due.
    pub fn poll(&mut self, fleet: &mut impl Fleet, now_s: f64) {
        assert_eq!(fleet.len(), self.len(), "fleet and loop sizes differ");
        while let Ok(c) = self.rx.try_recv() {
            self.outstanding -= 1;
            self.arrived(fleet, c, now_s);
        }
        self.deliver_due(fleet, now_s);
        let mut sent = false;
        for i in 0..self.len() {
            if !fleet.is_active(i) {
                continue;
            }
            let out = self.schedulers[i].tick(now_s);
            self.handle(fleet, i, now_s, &out.events, out.apply);
            if let Some(t) = out.request {
                let request = TuneRequest {
                    vehicle_id: self.ids[i].clone(),
                    snapshot: fleet.observe(i),
                    current_gains: Some(self.schedulers[i].gains()),
                    timeout: Duration::from_secs_f64(t.timeout_s),
                    airframe: fleet.airframe(i),
                };
                let (tuner, tx, seq) = (self.tuner.clone(), self.tx.clone(), t.seq);
                self.outstanding += 1;
                sent = true;
                self.rt.spawn(async move {
                    let t0 = Instant::now();
                    let result = tuner.tune(request).await;
                    let _ = tx.send(Completion {
                        vehicle: i,
                        seq,
                        sent_s: now_s,
                        latency: t0.elapsed(),
                        result,
                    });
                });
            }
        }
        if sent && self.pacing == Pacing::Lockstep {
            self.wait_all(fleet, now_s);
        }
    }

    /// Lockstep: waits for every outstanding request (each ends by its timeout).
    fn wait_all(&mut self, fleet: &mut impl Fleet, now_s: f64) {
        let limit = Duration::from_secs_f64(
            self.schedulers
                .first()
                .map_or(1.0, |s| s.config().deadline_s)
                + 5.0,
        );
        while self.outstanding > 0 {
            match self.rx.recv_timeout(limit) {
                Ok(c) => {
                    self.outstanding -= 1;
                    self.arrived(fleet, c, now_s);
                }
                Err(_) => {
                    // A tuner that ignores its timeout: give up on it; the scheduler expires
                    // the request at its deadline.
                    tracing::error!(
                        outstanding = self.outstanding,
                        "tuner did not return within its timeout + 5 s"
                    );
                    break;
                }
            }
        }
        self.deliver_due(fleet, now_s);
    }

    fn arrived(&mut self, fleet: &mut impl Fleet, c: Completion, now_s: f64) {
        match self.pacing {
            Pacing::Realtime => self.deliver(fleet, c, now_s),
            Pacing::Lockstep => {
                // 1 µs early: lands at the step at or after sent + latency despite rounding.
                let at = match self.modelled_latency_s {
                    Some(l) if c.result.is_ok() => c.sent_s + l - 1e-6,
                    _ => c.sent_s + c.latency.as_secs_f64(),
                };
                self.due.push((at, c));
            }
        }
    }

    fn deliver_due(&mut self, fleet: &mut impl Fleet, now_s: f64) {
        if self.due.is_empty() {
            return;
        }
        self.due.sort_by(|a, b| a.0.total_cmp(&b.0));
        let n = self.due.partition_point(|(at, _)| *at <= now_s);
        let ready: Vec<(f64, Completion)> = self.due.drain(..n).collect();
        for (at, c) in ready {
            self.deliver(fleet, c, at);
        }
    }

    fn deliver(&mut self, fleet: &mut impl Fleet, c: Completion, at_s: f64) {
        let i = c.vehicle;
        let out = match c.result {
            Ok(reply) => {
                let o = self.schedulers[i].on_reply(c.seq, at_s, reply.gains);
                if o.apply.is_some() {
                    self.latencies_ms[i].push(c.latency.as_secs_f64() * 1e3);
                }
                o
            }
            Err(e) => {
                tracing::debug!(vehicle = %self.ids[i], seq = c.seq, error = %e, "gain request failed");
                self.schedulers[i].on_failure(c.seq, at_s, e.failure)
            }
        };
        if fleet.is_active(i) {
            self.handle(fleet, i, at_s, &out.events, out.apply);
        }
    }

    fn handle(
        &mut self,
        fleet: &mut impl Fleet,
        i: usize,
        t_s: f64,
        events: &[Event],
        apply: Option<Gains>,
    ) {
        let id = &self.ids[i];
        for e in events {
            match *e {
                Event::Miss {
                    seq,
                    kind,
                    consecutive,
                } => tracing::warn!(
                    vehicle = %id, t_s, seq, ?kind, consecutive, "gain request missed"
                ),
                Event::FellBackToNominal { consecutive } => tracing::warn!(
                    vehicle = %id, t_s, consecutive, "falling back to nominal gains"
                ),
                Event::Recovered { after_misses } => tracing::info!(
                    vehicle = %id, t_s, after_misses, "tuned gains again"
                ),
                Event::LateReplyIgnored { seq, late_by_s } => tracing::warn!(
                    vehicle = %id, t_s, seq, late_by_ms = late_by_s * 1e3, "late reply ignored"
                ),
                Event::BackoffStarted { until_s, backoff_s } => tracing::info!(
                    vehicle = %id, t_s, until_s, backoff_s, "server unreachable or overloaded: backing off"
                ),
            }
        }
        if let Some(g) = apply {
            fleet.apply_gains(i, &g);
            self.changes.push(GainChange {
                t_s,
                vehicle: i,
                gains: g.to_array(),
                source: self.schedulers[i].source(),
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scheduler::Failure;
    use std::sync::Mutex;
    use taco_core::LOOKAHEAD_POINTS;

    /// Vehicles that only record what they are told.
    struct Dummy {
        gains: Vec<Gains>,
        active: Vec<bool>,
    }

    impl Fleet for Dummy {
        fn len(&self) -> usize {
            self.gains.len()
        }
        fn is_active(&self, i: usize) -> bool {
            self.active[i]
        }
        fn observe(&self, i: usize) -> Snapshot {
            Snapshot {
                pos_world_m: [i as f64, 0.0, 1.0],
                vel_world_m_s: [0.0; 3],
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                omega_body_rad_s: [0.0; 3],
                lookahead_m: [[0.0; 3]; LOOKAHEAD_POINTS],
            }
        }
        fn apply_gains(&mut self, i: usize, g: &Gains) {
            self.gains[i] = *g;
        }
    }

    /// Answers kp_x = 1 + x-position after `delay`, or fails while `down`.
    struct Fake {
        delay: Duration,
        down: Mutex<bool>,
        calls: Mutex<u32>,
    }

    impl Tuner for Fake {
        async fn tune(&self, r: TuneRequest) -> Result<TuneReply, TuneError> {
            *self.calls.lock().unwrap() += 1;
            if *self.down.lock().unwrap() {
                return Err(TuneError::new(Failure::Unreachable, "down"));
            }
            if self.delay >= r.timeout {
                tokio::time::sleep(r.timeout).await;
                return Err(TuneError::new(Failure::Timeout, "slow"));
            }
            tokio::time::sleep(self.delay).await;
            let mut g = Gains::NOMINAL.to_array();
            g[0] = 1.0 + r.snapshot.pos_world_m[0];
            Ok(TuneReply {
                gains: Gains::from_array(g),
                predicted_cost: 0.0,
                server_compute_ms: 0.0,
            })
        }
    }

    fn fake(delay_ms: u64) -> Arc<Fake> {
        Arc::new(Fake {
            delay: Duration::from_millis(delay_ms),
            down: Mutex::new(false),
            calls: Mutex::new(0),
        })
    }

    fn rt() -> tokio::runtime::Runtime {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .unwrap()
    }

    fn setup<T: Tuner>(
        tuner: Arc<T>,
        rt: &tokio::runtime::Runtime,
        pacing: Pacing,
        n: usize,
    ) -> (GainLoop<T>, Dummy) {
        let cfg = SchedulerConfig {
            deadline_s: 0.1,
            ..Default::default()
        };
        let l = GainLoop::new(
            tuner,
            rt.handle().clone(),
            pacing,
            &cfg,
            (0..n).map(|i| format!("v{i}")).collect(),
            &vec![Gains::NOMINAL; n],
            0.0,
        )
        .unwrap();
        let f = Dummy {
            gains: vec![Gains::NOMINAL; n],
            active: vec![true; n],
        };
        (l, f)
    }

    #[test]
    fn lockstep_applies_each_reply_after_its_latency() {
        let rt = rt();
        let (mut l, mut f) = setup(fake(20), &rt, Pacing::Lockstep, 3);
        f.active[2] = false;
        l.poll(&mut f, 0.0);
        // The replies took ≥ 20 ms: not yet applied at 10 ms, applied by 30 ms.
        assert_eq!(f.gains[1], Gains::NOMINAL);
        l.poll(&mut f, 0.01);
        assert_eq!(f.gains[1], Gains::NOMINAL);
        let mut t = 0.02;
        while f.gains[1] == Gains::NOMINAL {
            t += 0.01;
            l.poll(&mut f, t);
            assert!(t < 0.09, "reply never applied");
        }
        assert_eq!(f.gains[0].kp[0], 1.0);
        assert_eq!(f.gains[1].kp[0], 2.0);
        assert_eq!(
            f.gains[2],
            Gains::NOMINAL,
            "inactive vehicles are left alone"
        );
        assert_eq!(l.stats(0).replies, 1);
        assert_eq!(l.stats(2).requests, 0);
        assert_eq!(l.latencies_ms(1).len(), 1);
        assert!(l.latencies_ms(1)[0] >= 20.0);
        assert_eq!(l.gain_changes().len(), 2);
    }

    #[test]
    fn modelled_latency_lands_at_the_same_step_however_long_the_call_took() {
        let rt = rt();
        for delay_ms in [5, 60] {
            let (l, mut f) = setup(fake(delay_ms), &rt, Pacing::Lockstep, 1);
            let mut l = l.with_modelled_latency(Duration::from_millis(50));
            let mut applied_at = None;
            for k in 0..10 {
                let t = k as f64 * 0.01;
                l.poll(&mut f, t);
                if applied_at.is_none() && f.gains[0] != Gains::NOMINAL {
                    applied_at = Some(k);
                }
            }
            assert_eq!(applied_at, Some(5), "delay {delay_ms} ms");
            assert!(l.latencies_ms(0)[0] >= delay_ms as f64);
        }
    }

    #[test]
    fn slow_tuner_is_a_miss_in_lockstep() {
        let rt = rt();
        let (mut l, mut f) = setup(fake(500), &rt, Pacing::Lockstep, 1);
        for k in 0..=150 {
            l.poll(&mut f, k as f64 * 0.01);
        }
        let s = l.stats(0);
        assert_eq!(s.requests, 4);
        // The fourth (sent at 1.5 s) is still awaited: its deadline is 1.6 s.
        assert_eq!(s.late, 3);
        assert_eq!(s.replies, 0);
        assert_eq!(l.scheduler(0).in_flight(), Some(3));
    }

    #[test]
    fn realtime_never_waits_and_recovers_after_an_outage() {
        let rt = rt();
        let tuner = fake(1);
        let (mut l, mut f) = setup(tuner.clone(), &rt, Pacing::Realtime, 2);
        let start = Instant::now();
        let mut worst = Duration::ZERO;
        let mut k = 0u64;
        let step = |k: u64| k as f64 * 0.01;
        // 0–1 s up, 1–2.5 s down, 2.5–4 s up, polled at 100 Hz on the wall clock.
        while k <= 400 {
            let t = step(k);
            *tuner.down.lock().unwrap() = (1.0..2.5).contains(&t);
            let wait = Duration::from_secs_f64(t).saturating_sub(start.elapsed());
            std::thread::sleep(wait);
            let t0 = Instant::now();
            l.poll(&mut f, start.elapsed().as_secs_f64());
            worst = worst.max(t0.elapsed());
            k += 1;
        }
        assert!(worst < Duration::from_millis(20), "poll took {worst:?}");
        let s = l.stats(0);
        assert!(s.unreachable >= 1, "{s:?}");
        assert!(s.fallbacks >= 1, "{s:?}");
        assert!(s.recoveries >= 1, "{s:?}");
        assert_eq!(f.gains[0].kp[0], 1.0, "tuned again after the outage");
        assert!(*tuner.calls.lock().unwrap() >= 7);
    }

    #[test]
    fn invalid_setups_are_refused_naming_the_field() {
        let rt = rt();
        let new = |cfg: &SchedulerConfig, ids: usize, initial: usize, start_s: f64| {
            GainLoop::new(
                fake(1),
                rt.handle().clone(),
                Pacing::Lockstep,
                cfg,
                (0..ids).map(|i| format!("v{i}")).collect(),
                &vec![Gains::NOMINAL; initial],
                start_s,
            )
            .err()
        };
        let ok = SchedulerConfig::default();
        assert_eq!(new(&ok, 2, 2, 0.0), None);
        assert_eq!(new(&ok, 2, 1, 0.0).unwrap().field, "initial");
        assert_eq!(new(&ok, 1, 1, f64::INFINITY).unwrap().field, "start_s");
        let bad = SchedulerConfig {
            max_misses: 0,
            ..ok
        };
        assert_eq!(new(&bad, 1, 1, 0.0).unwrap().field, "max_misses");
    }
}
