//! `taco-sim eval adapt`: the trajectory-adaptation experiment of the TACO paper (§VI).
//!
//! Each trajectory is a MinSnap through 5 keypoints (the datasets' waypoint sampler, one
//! average speed U(1.5, 2.5) m/s, redrawn while its reference acceleration peaks above
//! 20 m/s²), flown from hover at the first keypoint. Four flights per trajectory:
//!
//! | variant | trajectory | gains |
//! |---|---|---|
//! | `original-nominal` | as planned | nominal |
//! | `original-taco` | as planned | TACO every 0.5 s |
//! | `adapted-nominal` | adapted every 1 s | nominal |
//! | `adapted-taco` | adapted every 1 s | TACO every 0.5 s |
//!
//! Adaptation is receding: at t = 0, 1, 2, … s the part of the trajectory still ahead
//! (`PiecewisePolynomial::split_at`, so position, velocity, acceleration and jerk stay
//! continuous at the cut) is sent with the vehicle's state and current gains to
//! `AdaptTrajectory` (100 gradient steps in the MinSnap null space, `--steps`; the server's
//! step size and step cap), and
//! the answer replaces the reference from the next control step on; the keypoints and knot
//! times are kept exactly by construction. The simulated clock stops during the call (like
//! the lockstep gain loop); TACO gains come from the same lockstep gain loop as Table II
//! (replies applied `latency_ms` after each request).
//!
//! Metric: keypoint error — the distance between the vehicle and each keypoint after the
//! first at its knot time (the nearest 10 ms step), averaged over the 4 keypoints and then
//! over the trajectories; a flight that crashes counts as a crash and is excluded from the mean.

use std::path::Path;
use std::sync::Arc;
use std::time::{Duration, Instant};

use indicatif::ProgressBar;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;
use taco_core::{FieldError, Gains};
use taco_sim::params::VehicleParams;
use taco_sim::traj::{AnyTrajectory, MinSnap, PiecewisePolynomial, Trajectory};

use crate::error::{EvalError, UnderField, check_latency_ms};
use crate::eval::{MAX_REF_ACC_M_S2, TimedTuner, peak_acc, sampler, uniform};
use crate::fly::{FlySpec, SimFleet, fly_with};
use taco_gain_loop::gain_loop::{Fleet, GainLoop, Pacing};
use taco_gain_loop::grpc::{AdaptCall, GrpcTuner};
use taco_gain_loop::scheduler::SchedulerConfig;

/// Keypoints per trajectory.
pub const KEYPOINTS: usize = 5;
/// Average speeds of the trajectories, m/s.
pub const SPEED_M_S: [f64; 2] = [1.5, 2.5];

/// One of the four flights of a trajectory.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Variant {
    OriginalNominal,
    OriginalTaco,
    AdaptedNominal,
    AdaptedTaco,
}

impl Variant {
    pub const ALL: [Variant; 4] = [
        Variant::OriginalNominal,
        Variant::OriginalTaco,
        Variant::AdaptedNominal,
        Variant::AdaptedTaco,
    ];

    pub fn title(self) -> &'static str {
        match self {
            Variant::OriginalNominal => "Original, Nominal gains",
            Variant::OriginalTaco => "Original, TACO gains",
            Variant::AdaptedNominal => "Adapted, Nominal gains",
            Variant::AdaptedTaco => "Adapted, TACO gains",
        }
    }

    fn adapted(self) -> bool {
        matches!(self, Variant::AdaptedNominal | Variant::AdaptedTaco)
    }

    fn taco(self) -> bool {
        matches!(self, Variant::OriginalTaco | Variant::AdaptedTaco)
    }
}

/// What to run.
#[derive(Debug, Clone, Serialize)]
pub struct AdaptEvalConfig {
    pub trajectories: usize,
    pub seed: u64,
    pub adapt_period_s: f64,
    /// Gradient steps per AdaptTrajectory call (0: the server's default).
    pub steps: u32,
    pub latency_ms: u32,
    #[serde(skip)]
    pub scheduler: SchedulerConfig,
}

impl AdaptEvalConfig {
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.trajectories == 0 {
            return Err(FieldError::new("trajectories", "need at least one"));
        }
        if !(self.adapt_period_s.is_finite() && self.adapt_period_s >= 0.01) {
            return Err(FieldError::new(
                "adapt_period_s",
                format!("must be at least 0.01, got {}", self.adapt_period_s),
            ));
        }
        check_latency_ms("latency_ms", self.latency_ms)?;
        self.scheduler
            .validate()
            .map_err(|e| e.under_field("scheduler"))
    }
}

/// Trajectory `index` of the experiment for `seed`: MinSnap through [`KEYPOINTS`] keypoints.
pub fn keypoint_trajectory(seed: u64, index: u64) -> Result<MinSnap, EvalError> {
    let what = || format!("adaptation trajectory {index}");
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream((7 << 32) | index);
    for _ in 0..10_000 {
        let wps = sampler()
            .sample(KEYPOINTS, None, &mut rng)
            .map_err(|e| EvalError::trajectory(what(), e))?;
        let v = uniform(&mut rng, SPEED_M_S);
        let ms = MinSnap::with_avg_speed(&wps, v).map_err(|e| EvalError::trajectory(what(), e))?;
        let t = AnyTrajectory::from(ms.clone());
        let d = t.duration_s().unwrap_or(f64::INFINITY);
        if peak_acc(&t, d) <= MAX_REF_ACC_M_S2 {
            return Ok(ms);
        }
    }
    Err(EvalError::NoFeasibleDraw {
        what: what(),
        limits: "",
    })
}

/// One flight.
#[derive(Debug, Clone, Serialize)]
pub struct AdaptFlight {
    pub index: usize,
    pub variant: Variant,
    pub duration_s: f64,
    /// Distance to keypoints 2..=5 at their knot times, m.
    pub keypoint_err_m: Vec<f64>,
    pub mean_keypoint_err_m: f64,
    /// Mean distance to the (possibly adapted) reference over the flight, m.
    pub mean_tracking_err_m: f64,
    pub crashed: bool,
    pub adaptations: u32,
    pub adapt_failures: u32,
    /// Σ predicted cost before / after, over this flight's adaptations.
    pub predicted_cost_before: f64,
    pub predicted_cost_after: f64,
    pub max_constraint_residual: f64,
    pub gain_requests: u64,
    pub gain_misses: u64,
}

/// One variant over every trajectory.
#[derive(Debug, Clone, Serialize)]
pub struct VariantSummary {
    pub variant: Variant,
    /// Mean keypoint error over the flights that did not crash, m.
    pub mean_keypoint_err_m: Option<f64>,
    pub crashes: usize,
    pub wall_s: f64,
}

/// Everything `eval adapt` measured.
#[derive(Debug, Clone, Serialize)]
pub struct AdaptReport {
    pub config: AdaptEvalConfig,
    pub server: String,
    pub summary: Vec<VariantSummary>,
    pub flights: Vec<AdaptFlight>,
    pub wall_s: f64,
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

#[derive(Default)]
struct AdaptTally {
    adaptations: u32,
    failures: u32,
    before: f64,
    after: f64,
    residual: f64,
}

/// Flies trajectory `index` as `variant`.
#[allow(clippy::too_many_arguments)]
fn fly_variant(
    cfg: &AdaptEvalConfig,
    index: usize,
    ms: &MinSnap,
    variant: Variant,
    tuner: &Arc<TimedTuner<GrpcTuner>>,
    raw: &GrpcTuner,
    rt: &tokio::runtime::Runtime,
    params: &VehicleParams,
) -> Result<AdaptFlight, EvalError> {
    let poly: PiecewisePolynomial = ms.polynomial().clone();
    let duration_s = poly.total_duration_s();
    let spec = FlySpec {
        trajectories: vec![Arc::new(AnyTrajectory::Piecewise(poly.clone()))],
        params: params.clone(),
        gains: Gains::NOMINAL,
        record_traces: true,
        realtime_speed: None,
    };
    let mut gl = if variant.taco() {
        Some(
            GainLoop::new(
                tuner.clone(),
                rt.handle().clone(),
                Pacing::Lockstep,
                &cfg.scheduler,
                vec![format!("adapt-{index}")],
                &[Gains::NOMINAL],
                0.0,
            )
            .map_err(EvalError::gain_loop)?
            .with_modelled_latency(Duration::from_millis(u64::from(cfg.latency_ms))),
        )
    } else {
        None
    };
    let adapt_every = (cfg.adapt_period_s / 0.01).round() as u64;
    let mut step = 0u64;
    let mut current = poly.clone();
    let mut tally = AdaptTally::default();
    let out = fly_with(&spec, |fleet: &mut SimFleet, now_s| {
        let k = step;
        step += 1;
        // Adapt while at least 0.1 s of trajectory remains.
        if variant.adapted()
            && k.is_multiple_of(adapt_every)
            && fleet.is_active(0)
            && now_s < duration_s - 0.1
        {
            let Ok((head, tail)) = current.split_at(now_s) else {
                tally.failures += 1;
                return;
            };
            // A single piece has no free directions (its 8 coefficients are fixed by the
            // positions and end derivatives): nothing left to adapt.
            if tail.num_segments() < 2 {
                return;
            }
            let call = AdaptCall {
                trajectory: tail,
                state: fleet.sim().state(0),
                gains: fleet.sim().gains(0),
                steps: cfg.steps,
                optimize_gains: false,
                seed: Some(index as u64),
            };
            match rt.block_on(raw.adapt(&call, Duration::from_secs(5))) {
                Ok(a) => {
                    current = match head {
                        Some(h) => h.concat(&a.trajectory),
                        None => a.trajectory,
                    };
                    fleet
                        .sim_mut()
                        .set_trajectory(0, Arc::new(AnyTrajectory::Piecewise(current.clone())));
                    tally.adaptations += 1;
                    tally.before += a.initial_predicted_cost;
                    tally.after += a.final_predicted_cost;
                    tally.residual = tally.residual.max(a.max_constraint_residual);
                }
                Err(e) => {
                    tracing::warn!("trajectory {index}: AdaptTrajectory at {now_s:.2} s: {e}");
                    tally.failures += 1;
                }
            }
        }
        if let Some(l) = gl.as_mut() {
            l.poll(fleet, now_s);
        }
    });
    let v = &out.vehicles[0];
    let knots = poly.knot_times_s();
    let wps = ms.waypoints_m();
    let keypoint_err_m: Vec<f64> = (1..knots.len())
        .map(|j| {
            let row = ((knots[j] / 0.01).round() as usize).min(v.trace.len().saturating_sub(1));
            v.trace
                .get(row)
                .map_or(f64::INFINITY, |r| dist(&r.state.pos_world_m, &wps[j]))
        })
        .collect();
    let crashed = v.crashed || !v.mean_err_m.is_finite();
    let (requests, misses) = gl
        .as_ref()
        .map_or((0, 0), |l| (l.stats(0).requests, l.stats(0).misses()));
    Ok(AdaptFlight {
        index,
        variant,
        duration_s,
        mean_keypoint_err_m: keypoint_err_m.iter().sum::<f64>() / keypoint_err_m.len() as f64,
        keypoint_err_m,
        mean_tracking_err_m: v.mean_err_m,
        crashed,
        adaptations: tally.adaptations,
        adapt_failures: tally.failures,
        predicted_cost_before: tally.before,
        predicted_cost_after: tally.after,
        max_constraint_residual: tally.residual,
        gain_requests: requests,
        gain_misses: misses,
    })
}

/// Runs the experiment against the Full-model server at `url`.
pub fn run_adapt(
    cfg: &AdaptEvalConfig,
    url: &str,
    progress: &ProgressBar,
) -> Result<AdaptReport, EvalError> {
    cfg.validate()?;
    let t0 = Instant::now();
    let params = VehicleParams::crazyflie();
    let trajs: Vec<MinSnap> = (0..cfg.trajectories as u64)
        .map(|i| keypoint_trajectory(cfg.seed, i))
        .collect::<Result<_, _>>()?;
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()
        .map_err(EvalError::Runtime)?;
    let (raw, tuner) = {
        let _guard = rt.enter();
        let raw =
            GrpcTuner::connect_lazy(url, Duration::from_secs(2)).map_err(EvalError::gain_loop)?;
        let pad = Duration::from_millis(u64::from(cfg.latency_ms));
        (raw.clone(), Arc::new(TimedTuner::new(raw, pad)))
    };
    progress.set_length((Variant::ALL.len() * trajs.len()) as u64);
    let mut flights = Vec::new();
    let mut summary = Vec::new();
    for variant in Variant::ALL {
        progress.set_message(variant.title());
        let tv = Instant::now();
        let mine: Vec<AdaptFlight> = trajs
            .iter()
            .enumerate()
            .map(|(i, ms)| {
                let f = fly_variant(cfg, i, ms, variant, &tuner, &raw, &rt, &params);
                progress.inc(1);
                f
            })
            .collect::<Result<_, _>>()?;
        let ok: Vec<f64> = mine
            .iter()
            .filter(|f| !f.crashed)
            .map(|f| f.mean_keypoint_err_m)
            .collect();
        summary.push(VariantSummary {
            variant,
            mean_keypoint_err_m: (!ok.is_empty()).then(|| ok.iter().sum::<f64>() / ok.len() as f64),
            crashes: mine.len() - ok.len(),
            wall_s: tv.elapsed().as_secs_f64(),
        });
        flights.extend(mine);
    }
    progress.finish_and_clear();
    Ok(AdaptReport {
        config: cfg.clone(),
        server: url.to_string(),
        summary,
        flights,
        wall_s: t0.elapsed().as_secs_f64(),
    })
}

impl AdaptReport {
    /// The Markdown table: one row per variant.
    pub fn markdown(&self) -> String {
        let mut s = String::from(
            "| Trajectory, gains | mean keypoint error, m | crashes |\n|---|---|---|\n",
        );
        for v in &self.summary {
            s += &format!(
                "| {} | {} | {} |\n",
                v.variant.title(),
                v.mean_keypoint_err_m
                    .map_or("—".into(), |e| format!("{e:.3}")),
                v.crashes
            );
        }
        s
    }

    /// One line per flight.
    pub fn csv(&self) -> String {
        let mut s = String::from(
            "variant,trajectory,duration_s,mean_keypoint_err_m,mean_tracking_err_m,crashed,adaptations,adapt_failures,predicted_cost_before,predicted_cost_after,max_constraint_residual,gain_requests,gain_misses\n",
        );
        for f in &self.flights {
            s += &format!(
                "{},{},{},{},{},{},{},{},{},{},{},{},{}\n",
                serde_json::to_value(f.variant)
                    .ok()
                    .and_then(|v| v.as_str().map(str::to_string))
                    .unwrap_or_default(),
                f.index,
                f.duration_s,
                f.mean_keypoint_err_m,
                f.mean_tracking_err_m,
                f.crashed,
                f.adaptations,
                f.adapt_failures,
                f.predicted_cost_before,
                f.predicted_cost_after,
                f.max_constraint_residual,
                f.gain_requests,
                f.gain_misses
            );
        }
        s
    }

    /// Writes results.json, results.csv and table.md into `dir` (created).
    pub fn write(&self, dir: &Path) -> Result<(), EvalError> {
        std::fs::create_dir_all(dir).map_err(|e| EvalError::io("creating", dir, e))?;
        let w = |name: &str, text: String| {
            let path = dir.join(name);
            std::fs::write(&path, text).map_err(|e| EvalError::io("writing", path, e))
        };
        w("results.json", serde_json::to_string_pretty(self)?)?;
        w("results.csv", self.csv())?;
        w("table.md", self.markdown())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn trajectories_are_seeded_and_pass_their_keypoints() {
        let a = keypoint_trajectory(4, 2).unwrap();
        let b = keypoint_trajectory(4, 2).unwrap();
        assert_eq!(a.polynomial(), b.polynomial());
        assert_ne!(
            a.polynomial(),
            keypoint_trajectory(4, 3).unwrap().polynomial()
        );
        assert_eq!(a.waypoints_m().len(), KEYPOINTS);
        let p = a.polynomial();
        for (j, t) in p.knot_times_s().iter().enumerate() {
            let x = p.eval(*t).pos_world_m;
            assert!(dist(&x, &a.waypoints_m()[j]) < 1e-9, "keypoint {j}");
        }
    }

    #[test]
    fn bad_configs_are_rejected() {
        let ok = AdaptEvalConfig {
            trajectories: 3,
            seed: 0,
            adapt_period_s: 1.0,
            steps: 0,
            latency_ms: 50,
            scheduler: SchedulerConfig::default(),
        };
        assert!(ok.validate().is_ok());
        let field = |c: AdaptEvalConfig| c.validate().unwrap_err().field;
        assert_eq!(
            field(AdaptEvalConfig {
                trajectories: 0,
                ..ok.clone()
            }),
            "trajectories"
        );
        assert_eq!(
            field(AdaptEvalConfig {
                adapt_period_s: f64::NAN,
                ..ok.clone()
            }),
            "adapt_period_s"
        );
        assert_eq!(
            field(AdaptEvalConfig {
                latency_ms: 15,
                ..ok.clone()
            }),
            "latency_ms"
        );
        assert!(matches!(
            run_adapt(
                &AdaptEvalConfig {
                    trajectories: 0,
                    ..ok
                },
                "http://127.0.0.1:1",
                &ProgressBar::hidden()
            ),
            Err(EvalError::Config(_))
        ));
    }
}
