//! `taco-sim eval table2`: the paper's Table II — mean position error (crashes) of each gain
//! method on five seeded test sets of trajectories.
//!
//! Test sets (each trajectory 6–10 s, drawn from its own ChaCha8 stream (seed, set, index), so
//! trajectory i does not depend on how many are drawn; the vehicle starts in hover at the
//! trajectory's start):
//!
//! | set | construction |
//! |---|---|
//! | `minsnap` | MinSnap through waypoints of the datasets' sampler (box [−2, 2]² × [0.5, 2.5] m, spacing 1–2.5 m), one average speed U(1, 2.5) m/s |
//! | `minsnap-hard` | the same at U(1.5, 3.5) m/s |
//! | `minsnap-varying` | the same waypoints, one speed U(1, 3) m/s per segment |
//! | `zigzag` | piecewise linear (velocity jumps at each corner, like the datasets' ZigZag) through the same waypoints at U(1, 2.5) m/s |
//! | `lissajous` | a 3-D Lissajous curve around (0, 0, 1.5) m — amplitudes U(0.5, 1.5) m in x, y and U(0, 0.3) m in z, ω U(0.5, 2) rad/s, random phases — interpolated by MinSnap through samples every ≤ 0.4 s (at rest at both ends); out of the training distribution |
//!
//! The duration T ~ U(6, 10) s is drawn first; the waypoint path is cut where its flight time
//! reaches T (the last segment shortened).
//!
//! Methods ([`crate::methods::METHODS`], the one table of them): `nominal`
//! ([`Gains::NOMINAL`], no server), `oracle-static` and `oracle-adaptive` (gains optimised by
//! CMA-ES on the true simulator, see [`crate::oracle`]), `full`, `full-airframe` and
//! `notraj` (the gain-scheduling loop of `fly --server`, lockstep, against a `taco-server` with
//! `models/full.json`, `models/full_airframe.json` resp. `models/notraj.json`; `full-airframe`
//! only when named), `mpc` (taco-mpc's nonlinear MPC). How each
//! kind of method flies a test set is `fly_set` below. For reproducibility every reply is applied
//! exactly `latency_ms` after its request on the simulated clock
//! ([`GainLoop::with_modelled_latency`]), however long it really took; [`TimedTuner`] records
//! the real round trips and counts those longer than `latency_ms` (`latency_overruns`: how
//! optimistic the modelled latency was on this machine).
//!
//! Metric: mean position error over the flight; a flight that crashes (simulator flag:
//! error > 5 m or non-finite state) or whose mean error exceeds 5 m counts as a crash and is
//! excluded from the mean.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use taco_core::{FieldError, Gains, NUM_GAINS};
use taco_sim::params::VehicleParams;
use taco_sim::traj::{
    AnyTrajectory, Lissajous3D, MinSnap, MinSnapError, SamplerError, TrajError, Trajectory,
    WaypointSampler, ZigZag, ZigZagError,
};

use crate::error::{EvalError, UnderField, UnknownName, check_latency_ms};
use crate::fly::{FlyOutcome, FlySpec, VehicleReport, fly, fly_with};
pub use crate::methods::{Flies, METHODS, Method, MethodSpec};
use crate::oracle::{self, OracleConfig};
use taco_gain_loop::gain_loop::{GainLoop, Pacing};
use taco_gain_loop::grpc::GrpcTuner;
use taco_gain_loop::guard::{Envelope, Guarded};
use taco_gain_loop::scheduler::SchedulerConfig;
use taco_gain_loop::tuner::{TuneError, TuneReply, TuneRequest, Tuner};

/// Mean errors above this count as crashes, m.
pub const CRASH_ERROR_M: f64 = 5.0;
/// Trajectory durations, s.
pub const DURATION_S: [f64; 2] = [6.0, 10.0];
/// Draws whose reference acceleration peaks above this are redrawn, m/s²: the Crazyflie's
/// thrust-to-weight ratio ≈ 2 allows ≈ 17 m/s² horizontally, and RotorPy's time allocation
/// through sharp turns of random waypoints yields references up to 100 m/s² that no gains fly.
pub const MAX_REF_ACC_M_S2: f64 = 20.0;

/// Peak reference acceleration, sampled every 10 ms.
pub(crate) fn peak_acc(t: &AnyTrajectory, duration_s: f64) -> f64 {
    let n = (duration_s / 0.01).ceil() as usize;
    (0..=n)
        .map(|k| dist(&t.eval(k as f64 * 0.01).acc_world_m_s2, &[0.0; 3]))
        .fold(0.0, f64::max)
}

/// One of Table II's test sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum TestSet {
    #[serde(rename = "minsnap")]
    MinSnap,
    #[serde(rename = "minsnap-hard")]
    MinSnapHard,
    #[serde(rename = "minsnap-varying")]
    MinSnapVarying,
    #[serde(rename = "zigzag")]
    ZigZag,
    Lissajous,
}

impl TestSet {
    pub const ALL: [TestSet; 5] = [
        TestSet::MinSnap,
        TestSet::MinSnapHard,
        TestSet::MinSnapVarying,
        TestSet::ZigZag,
        TestSet::Lissajous,
    ];

    /// Command-line name.
    pub fn name(self) -> &'static str {
        match self {
            TestSet::MinSnap => "minsnap",
            TestSet::MinSnapHard => "minsnap-hard",
            TestSet::MinSnapVarying => "minsnap-varying",
            TestSet::ZigZag => "zigzag",
            TestSet::Lissajous => "lissajous",
        }
    }

    /// Column title (the paper's).
    pub fn title(self) -> &'static str {
        match self {
            TestSet::MinSnap => "MinSnap",
            TestSet::MinSnapHard => "MinSnap-Hard",
            TestSet::MinSnapVarying => "MinSnap-Varying",
            TestSet::ZigZag => "ZigZag",
            TestSet::Lissajous => "Lissajous",
        }
    }

    pub fn parse(s: &str) -> Result<Self, UnknownName> {
        Self::ALL
            .into_iter()
            .find(|t| t.name() == s.trim())
            .ok_or_else(|| UnknownName {
                what: "test set",
                name: s.to_string(),
                expected: Self::ALL.map(|t| t.name()).join(", "),
            })
    }

    fn index(self) -> u64 {
        Self::ALL.iter().position(|&t| t == self).unwrap() as u64
    }
}

pub(crate) fn uniform(rng: &mut impl Rng, [lo, hi]: [f64; 2]) -> f64 {
    lo + (hi - lo) * rng.random::<f64>()
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// The datasets' waypoint sampler (datagen's defaults).
pub(crate) fn sampler() -> WaypointSampler {
    WaypointSampler::new([-2.0, -2.0, 0.5], [2.0, 2.0, 2.5], 1.0, 2.5)
        .expect("valid sampler bounds")
}

/// Waypoints and per-segment speeds whose flight time Σ dᵢ/vᵢ is `t_s` (the last segment cut).
fn waypoint_path(
    rng: &mut ChaCha8Rng,
    t_s: f64,
    mut speed: impl FnMut(&mut ChaCha8Rng) -> f64,
) -> Result<(Vec<[f64; 3]>, Vec<f64>), DrawError> {
    let pts = sampler().sample(64, None, rng)?;
    let mut wps = vec![pts[0]];
    let mut speeds = Vec::new();
    let mut t = 0.0;
    for p in &pts[1..] {
        let prev = *wps.last().unwrap();
        let v = speed(rng);
        let d = dist(&prev, p);
        if t + d / v < t_s {
            t += d / v;
            wps.push(*p);
            speeds.push(v);
            continue;
        }
        let frac = (t_s - t) * v / d;
        if frac * d > 0.3 {
            wps.push(std::array::from_fn(|k| prev[k] + frac * (p[k] - prev[k])));
            speeds.push(v);
        }
        return Ok((wps, speeds));
    }
    Err(DrawError::PathTooShort)
}

/// Why one draw of a test-set trajectory failed.
#[derive(Debug)]
enum DrawError {
    Traj(TrajError),
    PathTooShort,
}

macro_rules! draw_error_from {
    ($($e:ty),*) => {$(
        impl From<$e> for DrawError {
            fn from(e: $e) -> Self {
                Self::Traj(e.into())
            }
        }
    )*};
}
draw_error_from!(SamplerError, MinSnapError, ZigZagError);

/// One draw of `set` (its duration and acceleration not checked yet).
fn draw(set: TestSet, rng: &mut ChaCha8Rng) -> Result<AnyTrajectory, DrawError> {
    let t_s = uniform(rng, DURATION_S);
    Ok(match set {
        TestSet::MinSnap | TestSet::MinSnapHard => {
            let range = if set == TestSet::MinSnap {
                [1.0, 2.5]
            } else {
                [1.5, 3.5]
            };
            let v = uniform(rng, range);
            let (wps, _) = waypoint_path(rng, t_s, |_| v)?;
            MinSnap::with_avg_speed(&wps, v)?.into()
        }
        TestSet::MinSnapVarying => {
            let (wps, speeds) = waypoint_path(rng, t_s, |r| uniform(r, [1.0, 3.0]))?;
            MinSnap::with_segment_speeds(&wps, &speeds)?.into()
        }
        TestSet::ZigZag => {
            let v = uniform(rng, [1.0, 2.5]);
            let (wps, _) = waypoint_path(rng, t_s, |_| v)?;
            let knots: Vec<[f64; 3]> = wps[1..]
                .iter()
                .map(|p| std::array::from_fn(|a| p[a] - wps[0][a]))
                .collect();
            let durations: Vec<f64> = wps.windows(2).map(|w| dist(&w[0], &w[1]) / v).collect();
            AnyTrajectory::ZigZag(ZigZag::new(wps[0], &knots, &durations)?)
        }
        TestSet::Lissajous => {
            let l = Lissajous3D {
                offset_world_m: [0.0, 0.0, 1.5],
                amplitude_m: [
                    uniform(rng, [0.5, 1.5]),
                    uniform(rng, [0.5, 1.5]),
                    uniform(rng, [0.0, 0.3]),
                ],
                freq_rad_s: std::array::from_fn(|_| uniform(rng, [0.5, 2.0])),
                phase_rad: std::array::from_fn(|_| uniform(rng, [0.0, std::f64::consts::TAU])),
            };
            let n = (t_s / 0.4).ceil() as usize;
            let dt = t_s / n as f64;
            let wps: Vec<[f64; 3]> = (0..=n).map(|k| l.eval(k as f64 * dt).pos_world_m).collect();
            MinSnap::with_durations(&wps, &vec![dt; n])?.into()
        }
    })
}

/// Trajectory `index` of test set `set` for `seed` (redrawn from the same stream until it lasts
/// 6–10 s and its reference acceleration stays below [`MAX_REF_ACC_M_S2`]).
pub fn trajectory(set: TestSet, seed: u64, index: u64) -> Result<AnyTrajectory, EvalError> {
    let what = || format!("{} trajectory {index}", set.name());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream((set.index() << 32) | index);
    for _ in 0..10_000 {
        let t = draw(set, &mut rng).map_err(|e| match e {
            DrawError::Traj(e) => EvalError::trajectory(what(), e),
            DrawError::PathTooShort => EvalError::PathTooShort { what: what() },
        })?;
        let d = t.duration_s().unwrap_or(f64::INFINITY);
        if (DURATION_S[0]..=DURATION_S[1]).contains(&d) && peak_acc(&t, d) <= MAX_REF_ACC_M_S2 {
            return Ok(t);
        }
    }
    Err(EvalError::NoFeasibleDraw {
        what: what(),
        limits: " in 6–10 s",
    })
}

/// The first `n` trajectories of `set`.
pub fn test_set(set: TestSet, seed: u64, n: usize) -> Result<Vec<AnyTrajectory>, EvalError> {
    (0..n as u64).map(|i| trajectory(set, seed, i)).collect()
}

/// A tuner that measures its inner tuner's round trips and counts those longer than
/// `budget` (the modelled latency of a lockstep evaluation: such replies are still applied at
/// `sent + budget`, so the count says how optimistic that model was on this machine).
pub struct TimedTuner<T> {
    inner: T,
    budget: Duration,
    overruns: AtomicU64,
    calls: AtomicU64,
    sum_us: AtomicU64,
    max_us: AtomicU64,
}

impl<T: Tuner> TimedTuner<T> {
    pub fn new(inner: T, budget: Duration) -> Self {
        Self {
            inner,
            budget,
            overruns: AtomicU64::new(0),
            calls: AtomicU64::new(0),
            sum_us: AtomicU64::new(0),
            max_us: AtomicU64::new(0),
        }
    }

    /// Round trips that took longer than the budget so far.
    pub fn overruns(&self) -> u64 {
        self.overruns.load(Ordering::Relaxed)
    }

    /// Mean and max real round trip so far, ms.
    pub fn round_trip_ms(&self) -> (f64, f64) {
        let n = self.calls.load(Ordering::Relaxed).max(1) as f64;
        (
            self.sum_us.load(Ordering::Relaxed) as f64 / n / 1e3,
            self.max_us.load(Ordering::Relaxed) as f64 / 1e3,
        )
    }
}

impl<T: Tuner> Tuner for TimedTuner<T> {
    async fn tune(&self, request: TuneRequest) -> Result<TuneReply, TuneError> {
        let t0 = tokio::time::Instant::now();
        let r = self.inner.tune(request).await;
        let us = t0.elapsed().as_micros() as u64;
        self.calls.fetch_add(1, Ordering::Relaxed);
        self.sum_us.fetch_add(us, Ordering::Relaxed);
        self.max_us.fetch_max(us, Ordering::Relaxed);
        if t0.elapsed() > self.budget {
            self.overruns.fetch_add(1, Ordering::Relaxed);
        }
        r
    }
}

/// What to evaluate.
#[derive(Debug, Clone, Serialize)]
pub struct EvalConfig {
    pub sets: Vec<TestSet>,
    pub methods: Vec<Method>,
    pub trajectories: usize,
    pub seed: u64,
    /// Every reply is applied this long after its request (a multiple of 10 ms, ≥ 10 ms).
    pub latency_ms: u32,
    #[serde(skip)]
    pub scheduler: SchedulerConfig,
    pub oracle_static: OracleConfig,
    pub oracle_adaptive: OracleConfig,
    /// TACO methods: fly the nominal gains instead of asking the model when the vehicle is
    /// outside this envelope ([`taco_gain_loop::guard`]); `None`: always ask.
    #[serde(skip)]
    pub envelope: Option<Envelope>,
    /// The vehicles' airframe (issue 16); `None` is the Crazyflie 2.0. The oracles search on
    /// it, and the TACO methods send it with every request.
    pub airframe: Option<taco_core::Airframe>,
    /// TACO methods: write one SVG per flight here (path, position error and the gains over
    /// time, [`crate::plot::flight_svg`]) and its gain schedule as CSV; `None`: none.
    #[serde(skip)]
    pub plot_dir: Option<std::path::PathBuf>,
}

impl EvalConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.sets.is_empty() {
            return Err(FieldError::new("sets", "need at least one test set"));
        }
        if self.methods.is_empty() {
            return Err(FieldError::new("methods", "need at least one method"));
        }
        if self.trajectories == 0 {
            return Err(FieldError::new("trajectories", "need at least one"));
        }
        check_latency_ms("latency_ms", self.latency_ms)?;
        if let Some(a) = &self.airframe {
            a.validate().map_err(|e| e.under("airframe"))?;
        }
        if f64::from(self.latency_ms) / 1e3 >= self.scheduler.deadline_s {
            return Err(FieldError::new(
                "latency_ms",
                format!(
                    "must be below the request deadline ({} ms)",
                    self.scheduler.deadline_s * 1e3
                ),
            ));
        }
        if let Some(e) = &self.envelope {
            e.validate().map_err(|e| e.under_field("envelope"))?;
        }
        self.oracle_static
            .validate()
            .map_err(|e| e.under("oracle_static"))?;
        self.oracle_adaptive
            .validate()
            .map_err(|e| e.under("oracle_adaptive"))?;
        self.scheduler
            .validate()
            .map_err(|e| e.under_field("scheduler"))
    }
}

/// One flight.
#[derive(Debug, Clone, Serialize)]
pub struct FlightResult {
    pub index: usize,
    pub duration_s: f64,
    pub mean_err_m: f64,
    pub rms_err_m: f64,
    pub max_err_m: f64,
    /// Simulator crash flag or mean error > 5 m.
    pub crashed: bool,
    pub requests: u64,
    pub applied: u64,
    pub misses: u64,
    pub fallbacks: u64,
    /// Oracle (Static): the gains it found for this trajectory and flew (kp xyz, kv xyz, kR,
    /// kΩ); what a user asks after changing the vehicle ("which fixed gains now?").
    #[serde(skip_serializing_if = "Option::is_none")]
    pub static_gains: Option<[f64; NUM_GAINS]>,
}

impl FlightResult {
    fn of(v: &VehicleReport, index: usize) -> Self {
        let s = v.loop_stats.unwrap_or_default();
        Self {
            index,
            duration_s: v.duration_s,
            mean_err_m: v.mean_err_m,
            rms_err_m: v.rms_err_m,
            max_err_m: v.max_err_m,
            crashed: v.crashed || v.mean_err_m.is_nan() || v.mean_err_m > CRASH_ERROR_M,
            requests: s.requests,
            applied: s.replies,
            misses: s.misses(),
            fallbacks: s.fallbacks,
            static_gains: None,
        }
    }
}

/// One method on one test set.
#[derive(Debug, Clone, Serialize)]
pub struct Cell {
    pub method: Method,
    pub set: TestSet,
    /// Mean of the flights' mean errors, crashes excluded (NaN → null when all crashed).
    pub mean_err_m: Option<f64>,
    pub crashes: usize,
    pub flights: Vec<FlightResult>,
    pub wall_s: f64,
}

impl Cell {
    fn of(method: Method, set: TestSet, flights: Vec<FlightResult>, wall_s: f64) -> Self {
        let ok: Vec<f64> = flights
            .iter()
            .filter(|f| !f.crashed)
            .map(|f| f.mean_err_m)
            .collect();
        Self {
            method,
            set,
            mean_err_m: (!ok.is_empty()).then(|| ok.iter().sum::<f64>() / ok.len() as f64),
            crashes: flights.len() - ok.len(),
            flights,
            wall_s,
        }
    }
}

/// A method's timing.
#[derive(Debug, Clone, Serialize)]
pub struct MethodTiming {
    pub method: Method,
    pub wall_s: f64,
    pub flights: usize,
    pub requests: u64,
    pub misses: u64,
    /// Round trips slower than the modelled latency (see [`TimedTuner`]).
    pub latency_overruns: u64,
    /// Real round trips, ms.
    pub round_trip_mean_ms: f64,
    pub round_trip_max_ms: f64,
    pub server: Option<String>,
    /// Oracles: objective evaluations (closed-loop rollouts).
    pub oracle_evals: u64,
    /// MPC: wall time per control step (one SQP-RTI iteration), ms — mean over every step,
    /// and the largest per-flight p99 and max.
    pub mpc_solve_ms_mean: Option<f64>,
    pub mpc_solve_ms_p99: Option<f64>,
    pub mpc_solve_ms_max: Option<f64>,
    pub mpc_qp_failures: u64,
    /// TACO: requests answered with the nominal gains by the envelope guard.
    pub guarded: u64,
}

/// Everything `eval table2` measured.
#[derive(Debug, Clone, Serialize)]
pub struct Table2 {
    pub config: EvalConfig,
    pub cells: Vec<Cell>,
    pub timing: Vec<MethodTiming>,
    pub wall_s: f64,
}

/// The tuner of a server-backed method: the gRPC tuner, timed, behind the envelope guard.
type MethodTuner = Guarded<TimedTuner<GrpcTuner>>;

/// What a method spent besides flying (its [`MethodTiming`]).
#[derive(Debug, Default)]
struct Spent {
    oracle_evals: u64,
    mpc_steps: u64,
    mpc_ms_sum: f64,
    mpc_p99: f64,
    mpc_max: f64,
    mpc_failures: u64,
}

/// What every flight of one table shares.
struct Table2Run<'a> {
    cfg: &'a EvalConfig,
    params: VehicleParams,
    rt: tokio::runtime::Runtime,
    /// The modelled reply latency.
    latency: Duration,
    progress: &'a ProgressBar,
}

impl Table2Run<'_> {
    /// A server-backed method's tuner (connected lazily to its server); `None` for the others.
    fn tuner(
        &self,
        method: Method,
        servers: &BTreeMap<Method, String>,
    ) -> Result<Option<Arc<MethodTuner>>, EvalError> {
        let Flies::Tuner { .. } = method.flies() else {
            return Ok(None);
        };
        let url = servers
            .get(&method)
            .ok_or(EvalError::NoServer(method.name()))?;
        let _guard = self.rt.enter();
        let grpc =
            GrpcTuner::connect_lazy(url, Duration::from_secs(2)).map_err(EvalError::gain_loop)?;
        Ok(Some(Arc::new(Guarded::new(
            TimedTuner::new(grpc, self.latency),
            self.cfg.envelope,
            Gains::NOMINAL,
        ))))
    }

    /// A one-batch flight of `trajectories` with fixed start gains.
    fn spec(&self, trajectories: Vec<Arc<AnyTrajectory>>, gains: Gains) -> FlySpec {
        FlySpec {
            trajectories,
            params: self.params.clone(),
            gains,
            record_traces: false,
            realtime_speed: None,
        }
    }

    /// Flies `method` on every trajectory of `set`, in order: the one place where each kind
    /// of method ([`Flies`]) flies.
    fn fly_set(
        &self,
        method: Method,
        set: TestSet,
        trajs: &[Arc<AnyTrajectory>],
        tuner: Option<&Arc<MethodTuner>>,
        spent: &mut Spent,
    ) -> Result<Vec<FlightResult>, EvalError> {
        let cfg = self.cfg;
        let reports: Vec<VehicleReport> = match method.flies() {
            Flies::Nominal => {
                let spec = self.spec(trajs.to_vec(), Gains::NOMINAL);
                let out = fly::<GrpcTuner>(&spec, None).vehicles;
                self.progress.inc(trajs.len() as u64);
                out
            }
            Flies::OracleStatic => {
                let cfg_s = OracleConfig {
                    seed: cfg.oracle_static.seed ^ (set.index() << 48),
                    ..cfg.oracle_static.clone()
                };
                let best = oracle::static_gains(trajs, &self.params, &cfg_s)?;
                spent.oracle_evals += best.iter().map(|o| o.evals as u64).sum::<u64>();
                let out: Vec<FlightResult> = trajs
                    .iter()
                    .zip(&best)
                    .enumerate()
                    .map(|(i, (t, o))| {
                        let spec = self.spec(vec![t.clone()], o.gains);
                        let v = fly_with(&spec, |_, _| {}).vehicles.remove(0);
                        FlightResult {
                            static_gains: Some(o.gains.to_array()),
                            ..FlightResult::of(&v, i)
                        }
                    })
                    .collect();
                self.progress.inc(trajs.len() as u64);
                return Ok(out);
            }
            Flies::OracleAdaptive => {
                let cfg_a = OracleConfig {
                    seed: cfg.oracle_adaptive.seed ^ (set.index() << 48),
                    ..cfg.oracle_adaptive.clone()
                };
                let spec = self.spec(trajs.to_vec(), Gains::NOMINAL);
                let (out, stats) = oracle::fly_adaptive(&spec, &cfg_a)?;
                spent.oracle_evals += stats.iter().map(|s| s.evals).sum::<u64>();
                self.progress.inc(trajs.len() as u64);
                out.vehicles
            }
            Flies::Tuner { .. } => {
                let tuner = tuner.ok_or(EvalError::NoServer(method.name()))?;
                let mut out = Vec::with_capacity(trajs.len());
                for (i, t) in trajs.iter().enumerate() {
                    let spec = self.spec(vec![t.clone()], Gains::NOMINAL);
                    let mut gl = GainLoop::new(
                        tuner.clone(),
                        self.rt.handle().clone(),
                        Pacing::Lockstep,
                        &cfg.scheduler,
                        vec![format!("{}-{}-{i}", method.name(), set.name())],
                        &[Gains::NOMINAL],
                        0.0,
                    )
                    .map_err(EvalError::gain_loop)?
                    .with_modelled_latency(self.latency);
                    let spec = FlySpec {
                        record_traces: cfg.plot_dir.is_some(),
                        ..spec
                    };
                    let mut flown = fly(&spec, Some(&mut gl));
                    if let Some(dir) = &cfg.plot_dir {
                        let stem = format!("{}-{}-{i:02}", method.name(), set.name());
                        write_flight_plot(dir, &stem, &flown)?;
                        for v in &mut flown.vehicles {
                            v.trace = Vec::new();
                        }
                    }
                    out.extend(flown.vehicles);
                    self.progress.inc(1);
                }
                out
            }
            Flies::Mpc => return self.fly_mpc(set, trajs, spent),
        };
        Ok(reports
            .iter()
            .enumerate()
            .map(|(i, v)| FlightResult::of(v, i))
            .collect())
    }

    /// [`Flies::Mpc`]: taco-mpc's paper settings, the trajectories in parallel.
    fn fly_mpc(
        &self,
        set: TestSet,
        trajs: &[Arc<AnyTrajectory>],
        spent: &mut Spent,
    ) -> Result<Vec<FlightResult>, EvalError> {
        let mpc_cfg = taco_mpc::MpcConfig::paper();
        let owned: Vec<AnyTrajectory> = trajs.iter().map(|t| (**t).clone()).collect();
        let flown = taco_mpc::fly_many(&self.params, &owned, &mpc_cfg);
        let mut flights = Vec::with_capacity(flown.len());
        for (i, f) in flown.into_iter().enumerate() {
            let f = f.map_err(|source| EvalError::Mpc {
                set: set.name(),
                index: i,
                source,
            })?;
            spent.mpc_steps += f.steps;
            spent.mpc_ms_sum += f.solve_ms_mean * f.steps as f64;
            spent.mpc_p99 = spent.mpc_p99.max(f.solve_ms_p99);
            spent.mpc_max = spent.mpc_max.max(f.solve_ms_max);
            spent.mpc_failures += f.qp_failures;
            flights.push(FlightResult {
                index: i,
                duration_s: f.duration_s,
                mean_err_m: f.mean_err_m,
                rms_err_m: f.rms_err_m,
                max_err_m: f.max_err_m,
                crashed: f.crashed || !f.mean_err_m.is_finite() || f.mean_err_m > CRASH_ERROR_M,
                requests: 0,
                applied: 0,
                misses: 0,
                fallbacks: 0,
                static_gains: None,
            });
        }
        self.progress.inc(trajs.len() as u64);
        Ok(flights)
    }
}

/// `stem`.svg (the flight with its gains, [`crate::plot::flight_svg`]) and `stem`.gains.csv (every
/// gain change: t_s, source, the 8 gains) of one TACO flight in `dir`.
fn write_flight_plot(
    dir: &std::path::Path,
    stem: &str,
    flown: &FlyOutcome,
) -> Result<(), EvalError> {
    let io = |e: std::io::Error| EvalError::Plot(format!("{}: {e}", dir.display()));
    std::fs::create_dir_all(dir).map_err(io)?;
    let v = &flown.vehicles[0];
    let title = format!(
        "{stem}: mean error {:.3} m{}",
        v.mean_err_m,
        if v.crashed { ", crashed" } else { "" }
    );
    crate::plot::flight_svg(
        &dir.join(format!("{stem}.svg")),
        &title,
        v,
        &Gains::NOMINAL,
        &flown.gain_changes,
    )?;
    let mut csv = format!("t_s,source,{}\n", taco_core::GAIN_NAMES.join(","));
    for c in &flown.gain_changes {
        let g: Vec<String> = c.gains.iter().map(|g| format!("{g}")).collect();
        csv += &format!("{},{:?},{}\n", c.t_s, c.source, g.join(","));
    }
    std::fs::write(dir.join(format!("{stem}.gains.csv")), csv).map_err(io)
}

/// Runs the table: every method of `cfg.methods` in order, each on every set in order.
/// `servers` maps each server-backed method to its URL.
pub fn run_table2(
    cfg: &EvalConfig,
    servers: &BTreeMap<Method, String>,
    progress: &ProgressBar,
) -> Result<Table2, EvalError> {
    cfg.validate()?;
    let t0 = Instant::now();
    let sets: Vec<(TestSet, Vec<Arc<AnyTrajectory>>)> = cfg
        .sets
        .iter()
        .map(|&s| {
            test_set(s, cfg.seed, cfg.trajectories)
                .map(|v| (s, v.into_iter().map(Arc::new).collect()))
        })
        .collect::<Result<_, _>>()?;
    let run = Table2Run {
        cfg,
        params: cfg
            .airframe
            .as_ref()
            .map_or_else(VehicleParams::crazyflie, VehicleParams::from_airframe),
        rt: tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .map_err(EvalError::Runtime)?,
        latency: Duration::from_millis(u64::from(cfg.latency_ms)),
        progress,
    };
    progress.set_length((cfg.methods.len() * sets.len() * cfg.trajectories) as u64);
    let mut cells = Vec::new();
    let mut timing = Vec::new();
    for &method in &cfg.methods {
        let tm = Instant::now();
        let mut spent = Spent::default();
        let tuner = run.tuner(method, servers)?;
        for (set, trajs) in &sets {
            progress.set_message(format!("{} / {}", method.title(), set.title()));
            let ts = Instant::now();
            let flights = run.fly_set(method, *set, trajs, tuner.as_ref(), &mut spent)?;
            cells.push(Cell::of(method, *set, flights, ts.elapsed().as_secs_f64()));
        }
        let mine = cells.iter().filter(|c| c.method == method);
        let (mut requests, mut misses, mut flights) = (0, 0, 0);
        for c in mine {
            flights += c.flights.len();
            for f in &c.flights {
                requests += f.requests;
                misses += f.misses;
            }
        }
        let mpc = spent.mpc_steps > 0;
        timing.push(MethodTiming {
            method,
            wall_s: tm.elapsed().as_secs_f64(),
            flights,
            requests,
            misses,
            latency_overruns: tuner.as_ref().map_or(0, |t| t.inner().overruns()),
            round_trip_mean_ms: tuner.as_ref().map_or(0.0, |t| t.inner().round_trip_ms().0),
            round_trip_max_ms: tuner.as_ref().map_or(0.0, |t| t.inner().round_trip_ms().1),
            server: servers.get(&method).cloned(),
            oracle_evals: spent.oracle_evals,
            mpc_solve_ms_mean: mpc.then(|| spent.mpc_ms_sum / spent.mpc_steps as f64),
            mpc_solve_ms_p99: mpc.then_some(spent.mpc_p99),
            mpc_solve_ms_max: mpc.then_some(spent.mpc_max),
            mpc_qp_failures: spent.mpc_failures,
            guarded: tuner.as_ref().map_or(0, |t| t.guarded()),
        });
    }
    progress.finish_and_clear();
    Ok(Table2 {
        config: cfg.clone(),
        cells,
        timing,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress_bar() -> ProgressBar {
    let pb = ProgressBar::new(0);
    pb.set_style(
        ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} flights, eta {eta} — {msg}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    pb
}

impl Table2 {
    pub fn cell(&self, method: Method, set: TestSet) -> Option<&Cell> {
        self.cells
            .iter()
            .find(|c| c.method == method && c.set == set)
    }

    /// The paper-style table: rows methods, columns sets, cells "mean error (crashes)", m.
    pub fn markdown(&self) -> String {
        let sets = &self.config.sets;
        let mut s = String::from("| Method |");
        for t in sets {
            s += &format!(" {} |", t.title());
        }
        s += "\n|---|";
        s += &"---|".repeat(sets.len());
        s += "\n";
        for &m in &self.config.methods {
            s += &format!("| {} |", m.title());
            for &t in sets {
                let c = self.cell(m, t).expect("every cell is run");
                match c.mean_err_m {
                    Some(e) => s += &format!(" {e:.3} ({}) |", c.crashes),
                    None => s += &format!(" — ({}) |", c.crashes),
                }
            }
            s += "\n";
        }
        s
    }

    /// The same table over the trajectories that no method crashed on, so that every
    /// method's mean is over the same flights (a method that survives a hard trajectory the
    /// others crash on pays for it in the main table, not here). The last column counts the
    /// trajectories kept.
    pub fn paired_markdown(&self) -> String {
        let sets = &self.config.sets;
        let kept: Vec<Vec<usize>> = sets
            .iter()
            .map(|&t| {
                (0..self.config.trajectories)
                    .filter(|&i| {
                        self.config.methods.iter().all(|&m| {
                            self.cell(m, t)
                                .and_then(|c| c.flights.get(i))
                                .is_some_and(|f| !f.crashed)
                        })
                    })
                    .collect()
            })
            .collect();
        let mut s = String::from("| Method |");
        for (t, k) in sets.iter().zip(&kept) {
            s += &format!(
                " {} ({} of {}) |",
                t.title(),
                k.len(),
                self.config.trajectories
            );
        }
        s += "\n|---|";
        s += &"---|".repeat(sets.len());
        s += "\n";
        for &m in &self.config.methods {
            s += &format!("| {} |", m.title());
            for (&t, k) in sets.iter().zip(&kept) {
                let c = self.cell(m, t).expect("every cell is run");
                if k.is_empty() {
                    s += " — |";
                } else {
                    let mean =
                        k.iter().map(|&i| c.flights[i].mean_err_m).sum::<f64>() / k.len() as f64;
                    s += &format!(" {mean:.3} |");
                }
            }
            s += "\n";
        }
        s
    }

    /// One line per flight.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "method,set,trajectory,duration_s,mean_err_m,rms_err_m,max_err_m,crashed,requests,applied,misses,fallbacks\n",
        );
        for c in &self.cells {
            for f in &c.flights {
                s += &format!(
                    "{},{},{},{},{},{},{},{},{},{},{},{}\n",
                    c.method.name(),
                    c.set.name(),
                    f.index,
                    f.duration_s,
                    f.mean_err_m,
                    f.rms_err_m,
                    f.max_err_m,
                    f.crashed,
                    f.requests,
                    f.applied,
                    f.misses,
                    f.fallbacks
                );
            }
        }
        s
    }

    /// Timing lines.
    pub fn timing_text(&self) -> String {
        let mut s = String::new();
        for t in &self.timing {
            s += &format!(
                "{}: {} flights in {:.1} s",
                t.method.title(),
                t.flights,
                t.wall_s
            );
            if let (Some(mean), Some(p99), Some(max)) =
                (t.mpc_solve_ms_mean, t.mpc_solve_ms_p99, t.mpc_solve_ms_max)
            {
                s += &format!(
                    ", solve time per 10 ms control step mean {mean:.2} ms (worst flight p99 {p99:.2} ms, max {max:.1} ms), {} QP failures",
                    t.mpc_qp_failures
                );
            }
            if t.guarded > 0 {
                s += &format!(", {} requests outside the envelope flew nominal", t.guarded);
            }
            if t.oracle_evals > 0 {
                s += &format!(
                    ", {} closed-loop rollouts ({:.0} per flight; CMA-ES, cmaes crate)",
                    t.oracle_evals,
                    t.oracle_evals as f64 / t.flights.max(1) as f64
                );
            }
            if t.requests > 0 {
                s += &format!(
                    ", {} requests, {} misses, round trip mean {:.1} ms / max {:.1} ms ({} longer than the modelled {} ms)",
                    t.requests,
                    t.misses,
                    t.round_trip_mean_ms,
                    t.round_trip_max_ms,
                    t.latency_overruns,
                    self.config.latency_ms
                );
            }
            s += "\n";
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_set_draws_6_to_10_s_deterministically() {
        for set in TestSet::ALL {
            let a = test_set(set, 7, 20).unwrap();
            let b = test_set(set, 7, 3).unwrap();
            for (x, y) in a.iter().zip(&b) {
                assert_eq!(x, y, "{set:?}: trajectory i does not depend on n");
            }
            for t in &a {
                let d = t.duration_s().unwrap();
                assert!((6.0..=10.0).contains(&d), "{set:?}: {d}");
                let p = t.eval(0.0).pos_world_m;
                assert!(p.iter().all(|v| v.is_finite()));
            }
            assert_ne!(a[0], test_set(set, 8, 1).unwrap()[0]);
        }
    }

    #[test]
    fn names_round_trip() {
        for s in TestSet::ALL {
            assert_eq!(TestSet::parse(s.name()).unwrap(), s);
        }
        for m in Method::all() {
            assert_eq!(Method::parse(m.name()).unwrap(), m);
        }
        let e = TestSet::parse("figure8").unwrap_err();
        assert!(
            e.to_string().starts_with("unknown test set `figure8`"),
            "{e}"
        );
    }

    fn config(methods: &[&str]) -> EvalConfig {
        EvalConfig {
            sets: vec![TestSet::ZigZag],
            methods: methods.iter().map(|m| Method::parse(m).unwrap()).collect(),
            trajectories: 1,
            seed: 2,
            latency_ms: 50,
            scheduler: SchedulerConfig::default(),
            oracle_static: OracleConfig {
                max_evals: 12,
                ..OracleConfig::static_default(2)
            },
            oracle_adaptive: OracleConfig::adaptive_default(2),
            envelope: None,
            airframe: None,
            plot_dir: None,
        }
    }

    #[test]
    fn bad_configs_name_the_field() {
        let ok = config(&["nominal"]);
        assert!(ok.validate().is_ok());
        let field = |c: EvalConfig| c.validate().unwrap_err().field;
        assert_eq!(
            field(EvalConfig {
                latency_ms: 15,
                ..ok.clone()
            }),
            "latency_ms"
        );
        assert_eq!(
            field(EvalConfig {
                latency_ms: 500,
                ..ok.clone()
            }),
            "latency_ms",
            "not below the 0.5 s deadline"
        );
        assert_eq!(
            field(EvalConfig {
                methods: vec![],
                ..ok.clone()
            }),
            "methods"
        );
        assert_eq!(
            field(EvalConfig {
                trajectories: 0,
                ..ok.clone()
            }),
            "trajectories"
        );
        let mut c = ok.clone();
        c.oracle_adaptive.sigma = 0.0;
        assert_eq!(field(c), "oracle_adaptive.sigma");
        let mut c = ok;
        c.scheduler.replan_period_s = -1.0;
        assert!(field(c).starts_with("scheduler"));
    }

    #[test]
    fn a_server_method_without_its_server_is_refused() {
        let e = run_table2(
            &config(&["nominal", "full"]),
            &BTreeMap::new(),
            &ProgressBar::hidden(),
        )
        .unwrap_err();
        assert!(matches!(e, EvalError::NoServer("full")), "{e}");
    }

    #[test]
    fn methods_run_in_the_order_given() {
        let t = run_table2(
            &config(&["oracle-static", "nominal"]),
            &BTreeMap::new(),
            &ProgressBar::hidden(),
        )
        .unwrap();
        let order: Vec<&str> = t.cells.iter().map(|c| c.method.name()).collect();
        assert_eq!(order, ["oracle-static", "nominal"]);
        assert_eq!(t.timing[0].method.name(), "oracle-static");
        assert!(t.timing[0].oracle_evals >= 12);
        let md = t.markdown();
        assert!(md.find("| Oracle (Static) |").unwrap() < md.find("| Nominal |").unwrap());
        let json = serde_json::to_value(&t).unwrap();
        assert_eq!(json["config"]["methods"][1], "nominal");
        assert_eq!(json["cells"][0]["method"], "oracle-static");
        // Oracle (Static) records the gains it flew, inside the search's bounds; others none.
        let g = t.cells[0].flights[0]
            .static_gains
            .expect("oracle-static gains");
        for (k, v) in g.iter().enumerate() {
            let [lo, hi] = taco_core::TRAINING_GAIN_BOUNDS.0[k];
            assert!((lo..=hi).contains(v), "gain {k}: {v} outside [{lo}, {hi}]");
        }
        assert_ne!(
            g,
            Gains::NOMINAL.to_array(),
            "12 CMA-ES evaluations moved no gain"
        );
        assert_eq!(json["cells"][0]["flights"][0]["static_gains"][6], g[6]);
        assert!(t.cells[1].flights[0].static_gains.is_none());
        assert!(json["cells"][1]["flights"][0].get("static_gains").is_none());
    }
}
