//! Dataset generation for the performance predictor F̂(g, o, τ̄) → c (TACO §IV-A).
//!
//! A sample draws a random trajectory, a random time t on it, a perturbed initial state near
//! τ(t), random gains, rolls the closed loop out for H steps and records
//! (g, o, τ̄, c) plus the current position error (for the No-Traj ablation).
//!
//! Closed-loop states (`closed_loop_fraction` > 0): the perturbed states above stay within
//! ±0.2 m / ±0.3 m/s of the reference, but a vehicle whose gains are scheduled in closed loop
//! (TACO itself, every 0.5 s) drifts much further — after a ZigZag corner 1–2 m and 1–2 m/s off,
//! where the predictor had never seen data and chose gains that crashed. A closed-loop sample
//! state is instead the state reached at t by flying the trajectory from hover at its start
//! with gains redrawn uniformly from the gain box every `closed_loop_gain_hold_s` (the visited
//! distribution of a gain scheduler, as in DAgger's on-policy data, without needing a model).
//! Flights that crashed before t, or ended further than `closed_loop_max_pos_err_m` off the
//! reference, keep the perturbed state.
//!
//! Who picks a closed-loop flight's gains is a [`GainPolicy`]: [`RandomGains`] (the default,
//! above) or, for on-policy data (DAgger, issue #13), the learned tuner itself — implemented
//! outside this crate (`taco-dagger`), so that the simulator stays free of ONNX. A policy sees
//! one flight at a time in effect: what it returns for a flight may depend only on that
//! flight's state, reference, replan index and random stream, which keeps shards tiling.
//!
//! Local gain labels (`local_gains_per_state` > 0, issue #13): the search compares candidates
//! near the gains the tuner flies (its anchors and their perturbations), but uniform labels
//! rarely fall there, so F̂ is least accurate exactly where its argmin is taken (the
//! optimiser's curse). In a closed-loop sample state's run of `gains_per_state` samples, the
//! last `local_gains_per_state` label instead Gaussian perturbations (σ = `local_gain_std` ×
//! each gain's bound width, clamped, as the server's search perturbs) of the gains the flight
//! flies at that state — with `taco-dagger`, the tuner's own recent answer. Perturbed
//! (non-closed-loop) states keep uniform gains.
//!
//! Airframes (`airframes`, issue #16): instead of the one `vehicle`, runs of
//! `samples_per_airframe` consecutive samples each fly an airframe drawn from a weighted mixture
//! of preset families ([`crate::airframes`]); `airframe.npy` records each sample's parameters.
//!
//! Determinism: sample `i` draws from its own RNG stream (seed, i) and its trajectory from the
//! stream (seed, ⌊i / samples_per_trajectory⌋), so any index range — a shard — reproduces
//! exactly the rows a single run would write there, whatever the thread count or block size;
//! the airframe of run k comes from the stream (seed, k).
//! Pure and I/O-free; [`crate::dataset`] writes the files.

use std::ops::Range;
use std::sync::Arc;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::Distribution;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use taco_core::layout::{
    CONTROL_DT_S, HORIZON_STEPS, LOOKAHEAD_DT_S, LOOKAHEAD_POINTS, Lookahead, OBS_DIM,
};
use taco_core::{AIRFRAME_DIM, Airframe, Gains, NUM_GAINS, NUM_MEASURES, TRAINING_GAIN_BOUNDS};

use crate::airframes::AirframeSampling;
use crate::batch::{BatchSim, VehicleSetup, VehicleStatus};
use crate::dynamics::{Model, VehicleState};
use crate::error::{FieldError, SimError};
use crate::params::{GRAVITY_M_S2, VehicleParams};
use crate::traj::{
    AnyTrajectory, MinSnap, RandomPolynomial, SamplerError, Trajectory, WaypointSampler, ZigZag,
};

/// Trajectory families of the dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TrajKind {
    MinsnapConstant = 0,
    MinsnapVarying = 1,
    RandomPolynomial = 2,
    Zigzag = 3,
}

impl TrajKind {
    pub const ALL: [TrajKind; 4] = [
        Self::MinsnapConstant,
        Self::MinsnapVarying,
        Self::RandomPolynomial,
        Self::Zigzag,
    ];
}

/// Everything that defines a dataset (recorded in its manifest).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatagenConfig {
    pub seed: u64,
    /// Samples that share one trajectory (different times, states and gains).
    pub samples_per_trajectory: u64,
    /// Consecutive samples that share one initial time and state and differ only in their
    /// gains (1 for training data; many for ranking evaluations of the predictor).
    #[serde(default = "one")]
    pub gains_per_state: u64,
    /// Gain bounds [lo, hi] for kp_x, kp_y, kp_z, kv_x, kv_y, kv_z, kR, kΩ.
    pub gain_bounds: [[f64; 2]; 8],
    pub box_min_m: [f64; 3],
    pub box_max_m: [f64; 3],
    pub waypoint_spacing_m: [f64; 2],
    /// Waypoints per trajectory, inclusive range.
    pub waypoints: [usize; 2],
    /// Average speed range, m/s.
    pub speed_m_s: [f64; 2],
    /// Std of the null-space coordinates of random polynomials, m.
    pub null_space_sigma_m: f64,
    /// Uniform initial offsets: ±position (m), ±velocity (m/s), attitude angle ≤ (rad), ±body rate (rad/s).
    pub pos_offset_m: f64,
    pub vel_offset_m_s: f64,
    pub att_offset_rad: f64,
    pub rate_offset_rad_s: f64,
    /// Fraction of sample states taken from closed-loop flights (module docs); 0 = none.
    #[serde(default)]
    pub closed_loop_fraction: f64,
    /// How long each random gain set of a closed-loop flight is held, s.
    #[serde(default = "half_second")]
    pub closed_loop_gain_hold_s: f64,
    /// Closed-loop states further than this from the reference keep the perturbed state, m.
    #[serde(default = "three_metres")]
    pub closed_loop_max_pos_err_m: f64,
    /// Of each closed-loop state's `gains_per_state` samples, how many (the last ones) label
    /// perturbations of the flight's own gains instead of uniform gains (module docs); 0 =
    /// none.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub local_gains_per_state: u64,
    /// σ of those perturbations, as a fraction of each gain's bound width.
    #[serde(default = "local_std", skip_serializing_if = "is_local_std")]
    pub local_gain_std: f64,
    pub horizon_steps: u64,
    pub dt_s: f64,
    pub lookahead_dt_s: f64,
    /// The vehicle of every sample, or of none when `airframes` is set.
    pub vehicle: VehicleParams,
    /// Airframes drawn per run of samples instead of the one `vehicle` (issue #16; module
    /// docs); absent for a single-airframe dataset.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub airframes: Option<AirframeSampling>,
}

fn one() -> u64 {
    1
}

fn half_second() -> f64 {
    0.5
}

fn three_metres() -> f64 {
    3.0
}

fn local_std() -> f64 {
    0.1
}

// Datasets without local labels keep the manifests they had.
fn is_zero(v: &u64) -> bool {
    *v == 0
}

fn is_local_std(v: &f64) -> bool {
    *v == local_std()
}

impl Default for DatagenConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            samples_per_trajectory: 16,
            gains_per_state: 1,
            gain_bounds: TRAINING_GAIN_BOUNDS.0,
            box_min_m: [-2.0, -2.0, 0.5],
            box_max_m: [2.0, 2.0, 2.5],
            waypoint_spacing_m: [1.0, 2.5],
            waypoints: [4, 8],
            speed_m_s: [0.5, 3.0],
            null_space_sigma_m: 0.3,
            pos_offset_m: 0.2,
            vel_offset_m_s: 0.3,
            att_offset_rad: 0.1,
            rate_offset_rad_s: 0.5,
            closed_loop_fraction: 0.0,
            closed_loop_gain_hold_s: half_second(),
            closed_loop_max_pos_err_m: three_metres(),
            local_gains_per_state: 0,
            local_gain_std: local_std(),
            horizon_steps: u64::from(HORIZON_STEPS),
            dt_s: CONTROL_DT_S,
            lookahead_dt_s: LOOKAHEAD_DT_S,
            vehicle: VehicleParams::crazyflie(),
            airframes: None,
        }
    }
}

impl DatagenConfig {
    /// Checks every field; the error names the first offending one (`speed_m_s`,
    /// `gain_bounds[3]`, `vehicle.mass_kg`, `dt_s`, ...).
    pub fn validate(&self) -> Result<(), FieldError> {
        for (i, [lo, hi]) in self.gain_bounds.iter().enumerate() {
            if !(lo.is_finite() && hi.is_finite() && *lo >= 0.0 && lo <= hi) {
                return Err(FieldError::new(
                    format!("gain_bounds[{i}]"),
                    format!("must satisfy 0 <= lo <= hi, got [{lo}, {hi}]"),
                ));
            }
        }
        if self.samples_per_trajectory == 0 {
            return Err(FieldError::new("samples_per_trajectory", "must be >= 1"));
        }
        if self.gains_per_state == 0
            || !self
                .samples_per_trajectory
                .is_multiple_of(self.gains_per_state)
        {
            return Err(FieldError::new(
                "gains_per_state",
                format!(
                    "must be >= 1 and divide samples_per_trajectory ({}), got {}",
                    self.samples_per_trajectory, self.gains_per_state
                ),
            ));
        }
        if self.local_gains_per_state > self.gains_per_state {
            return Err(FieldError::new(
                "local_gains_per_state",
                format!(
                    "must be at most gains_per_state ({}), got {}",
                    self.gains_per_state, self.local_gains_per_state
                ),
            ));
        }
        if !(self.local_gain_std.is_finite()
            && self.local_gain_std > 0.0
            && self.local_gain_std <= 1.0)
        {
            return Err(FieldError::new(
                "local_gain_std",
                format!("must be in (0, 1], got {}", self.local_gain_std),
            ));
        }
        let [s0, s1] = self.speed_m_s;
        if !(s0 > 0.0 && s0 <= s1 && s1.is_finite()) {
            return Err(FieldError::new(
                "speed_m_s",
                format!("must satisfy 0 < lo <= hi, got [{s0}, {s1}]"),
            ));
        }
        let [w0, w1] = self.waypoints;
        if !(2..=64).contains(&w0) || w0 > w1 || w1 > 64 {
            return Err(FieldError::new(
                "waypoints",
                format!("must satisfy 2 <= lo <= hi <= 64, got [{w0}, {w1}]"),
            ));
        }
        if self.horizon_steps == 0 || self.horizon_steps > 10_000 {
            return Err(FieldError::new(
                "horizon_steps",
                format!("must be in 1..=10000, got {}", self.horizon_steps),
            ));
        }
        for (name, v) in [
            ("null_space_sigma_m", self.null_space_sigma_m),
            ("pos_offset_m", self.pos_offset_m),
            ("vel_offset_m_s", self.vel_offset_m_s),
            ("att_offset_rad", self.att_offset_rad),
            ("rate_offset_rad_s", self.rate_offset_rad_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(FieldError::new(
                    name,
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        if !(0.0..=1.0).contains(&self.closed_loop_fraction) {
            return Err(FieldError::new(
                "closed_loop_fraction",
                format!("must be in [0, 1], got {}", self.closed_loop_fraction),
            ));
        }
        if !(self.closed_loop_gain_hold_s.is_finite()
            && self.closed_loop_gain_hold_s >= self.dt_s
            && self.closed_loop_gain_hold_s <= 60.0)
        {
            return Err(FieldError::new(
                "closed_loop_gain_hold_s",
                format!(
                    "must be in [dt_s, 60], got {}",
                    self.closed_loop_gain_hold_s
                ),
            ));
        }
        if !(self.closed_loop_max_pos_err_m.is_finite() && self.closed_loop_max_pos_err_m > 0.0) {
            return Err(FieldError::new(
                "closed_loop_max_pos_err_m",
                format!(
                    "must be finite and > 0, got {}",
                    self.closed_loop_max_pos_err_m
                ),
            ));
        }
        self.sampler()?;
        if let Some(a) = &self.airframes {
            a.validate(self.gains_per_state)
                .map_err(|e| e.under("airframes"))?;
        }
        // What `Model::new` checks: the vehicle, then the control period.
        self.vehicle.validate().map_err(|e| e.under("vehicle"))?;
        if !(self.dt_s.is_finite() && self.dt_s > 0.0) {
            return Err(FieldError::new(
                "dt_s",
                format!("must be finite and > 0, got {}", self.dt_s),
            ));
        }
        if !(self.lookahead_dt_s.is_finite() && self.lookahead_dt_s > 0.0) {
            return Err(FieldError::new(
                "lookahead_dt_s",
                format!("must be finite and > 0, got {}", self.lookahead_dt_s),
            ));
        }
        Ok(())
    }

    /// The waypoint sampler of the box and spacing; an invalid one names `box_min_m`,
    /// `box_max_m` or `waypoint_spacing_m`.
    fn sampler(&self) -> Result<WaypointSampler, FieldError> {
        WaypointSampler::new(
            self.box_min_m,
            self.box_max_m,
            self.waypoint_spacing_m[0],
            self.waypoint_spacing_m[1],
        )
        .map_err(|e| {
            let field = match e {
                SamplerError::InvalidDistances { .. } => "waypoint_spacing_m",
                _ if self.box_min_m.iter().any(|v| !v.is_finite()) => "box_min_m",
                _ => "box_max_m",
            };
            FieldError::new(field, e.to_string())
        })
    }
}

/// Rows of samples, one `Vec` entry per sample (f32, the training precision).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SampleBlock {
    pub gains: Vec<[f32; 8]>,
    pub obs: Vec<[f32; OBS_DIM]>,
    /// τ(t + k Δ) − x(t), k = 0..=20, flattened as [k][axis].
    pub lookahead: Vec<[f32; LOOKAHEAD_POINTS * 3]>,
    /// x(t) − τ(t): the No-Traj model's trajectory input.
    pub pos_err: Vec<[f32; 3]>,
    pub measures: Vec<[f32; NUM_MEASURES]>,
    pub crashed: Vec<u8>,
    pub traj_kind: Vec<u8>,
    /// The airframe of each sample ([`taco_core::AIRFRAME_NAMES`]); empty unless the config
    /// samples airframes.
    pub airframe: Vec<[f32; AIRFRAME_DIM]>,
}

impl SampleBlock {
    /// Appends `other`'s rows.
    fn append(&mut self, mut other: SampleBlock) {
        self.gains.append(&mut other.gains);
        self.obs.append(&mut other.obs);
        self.lookahead.append(&mut other.lookahead);
        self.pos_err.append(&mut other.pos_err);
        self.measures.append(&mut other.measures);
        self.crashed.append(&mut other.crashed);
        self.traj_kind.append(&mut other.traj_kind);
        self.airframe.append(&mut other.airframe);
    }

    pub fn len(&self) -> usize {
        self.gains.len()
    }

    pub fn is_empty(&self) -> bool {
        self.gains.is_empty()
    }
}

const TRAJ_SALT: u64 = 0x7ac0_7a1e_c70e_0001;
const SAMPLE_SALT: u64 = 0x7ac0_5a3b_1e00_0002;
const GAIN_SALT: u64 = 0x7ac0_9a17_0000_0003;
const CLOSED_LOOP_SALT: u64 = 0x7ac0_c10d_0000_0004;
const AIRFRAME_SALT: u64 = 0x7ac0_a1f2_0000_0005;
const LOCAL_GAIN_SALT: u64 = 0x7ac0_10ca_0000_0006;

/// The airframe of run `k` of `samples_per_airframe` samples (deterministic in (seed, k)).
pub fn run_airframe(
    cfg: &DatagenConfig,
    sampling: &AirframeSampling,
    k: u64,
) -> Result<Airframe, SimError> {
    sampling
        .sample(&mut stream(cfg.seed, AIRFRAME_SALT, k))
        .map_err(|e| SimError::from(e.under("airframes")))
}

fn stream(seed: u64, salt: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ salt);
    rng.set_stream(index);
    rng
}

/// Uniform in [lo, hi) (lo itself when the range is empty).
pub(crate) fn uniform(rng: &mut impl Rng, [lo, hi]: [f64; 2]) -> f64 {
    if lo == hi {
        lo
    } else {
        rng.random_range(lo..hi)
    }
}

/// The trajectory of group `group` (deterministic in (seed, group)).
pub fn group_trajectory(
    cfg: &DatagenConfig,
    group: u64,
) -> Result<(TrajKind, AnyTrajectory), SimError> {
    let mut rng = stream(cfg.seed, TRAJ_SALT, group);
    let kind = TrajKind::ALL[rng.random_range(0..TrajKind::ALL.len())];
    let sampler = cfg.sampler()?;
    let n = rng.random_range(cfg.waypoints[0]..=cfg.waypoints[1]);
    let wp = sampler.sample(n, None, &mut rng)?;
    let speed = uniform(&mut rng, cfg.speed_m_s);
    let traj = match kind {
        TrajKind::MinsnapConstant => AnyTrajectory::from(MinSnap::with_avg_speed(&wp, speed)?),
        TrajKind::MinsnapVarying => {
            let speeds: Vec<f64> = (1..wp.len())
                .map(|_| uniform(&mut rng, cfg.speed_m_s))
                .collect();
            AnyTrajectory::from(MinSnap::with_segment_speeds(&wp, &speeds)?)
        }
        TrajKind::RandomPolynomial => {
            let ms = MinSnap::with_avg_speed(&wp, speed)?;
            AnyTrajectory::from(RandomPolynomial::sample(
                ms,
                cfg.null_space_sigma_m,
                &mut rng,
            )?)
        }
        TrajKind::Zigzag => {
            // Piecewise-linear through the same kind of waypoints at the drawn speed (DATT style:
            // velocity jumps at every corner, no acceleration feed-forward).
            let knots: Vec<[f64; 3]> = wp
                .iter()
                .map(|p| std::array::from_fn(|a| p[a] - wp[0][a]))
                .collect();
            let durations: Vec<f64> = wp
                .windows(2)
                .map(|w| ((0..3).map(|a| (w[1][a] - w[0][a]).powi(2)).sum::<f64>()).sqrt() / speed)
                .collect();
            AnyTrajectory::ZigZag(ZigZag::new(wp[0], &knots[1..], &durations)?)
        }
    };
    Ok((kind, traj))
}

/// Quaternion (x, y, z, w) of the attitude the SE(3) controller wants for acceleration `acc`
/// and zero yaw: b3 along acc + g e_z (rotorpy.md §4 step 4).
fn attitude_for(acc_world: [f64; 3]) -> UnitQuaternion<f64> {
    let f = Vector3::new(acc_world[0], acc_world[1], acc_world[2] + GRAVITY_M_S2);
    let b3 = if f.norm() > 1e-9 {
        f.normalize()
    } else {
        Vector3::z()
    };
    let b2 = b3.cross(&Vector3::x());
    let b2 = if b2.norm() > 1e-9 {
        b2.normalize()
    } else {
        Vector3::y()
    };
    let b1 = b2.cross(&b3);
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::from_columns(
        &[b1, b2, b3],
    )))
}

/// One sample's initial conditions (everything but the rollout).
struct SampleInit {
    setup: VehicleSetup<AnyTrajectory>,
    kind: TrajKind,
}

fn sample_init(
    cfg: &DatagenConfig,
    i: u64,
    kind: TrajKind,
    traj: &Arc<AnyTrajectory>,
) -> SampleInit {
    let mut rng = stream(cfg.seed, SAMPLE_SALT, i / cfg.gains_per_state);
    let duration = traj.duration_s().unwrap_or(10.0);
    let t0 = uniform(&mut rng, [0.0, (duration - 0.5).max(0.0)]);
    let r = traj.eval(t0);
    let mut sym = |a: f64| {
        if a > 0.0 {
            rng.random_range(-a..a)
        } else {
            0.0
        }
    };
    let pos = std::array::from_fn(|k| r.pos_world_m[k] + sym(cfg.pos_offset_m));
    let vel = std::array::from_fn(|k| r.vel_world_m_s[k] + sym(cfg.vel_offset_m_s));
    let omega = std::array::from_fn(|_| sym(cfg.rate_offset_rad_s));
    // Attitude: what the reference acceleration asks for, tilted by a random small rotation.
    let axis = Vector3::new(sym(1.0), sym(1.0), sym(1.0));
    let angle = if cfg.att_offset_rad > 0.0 {
        rng.random_range(0.0..cfg.att_offset_rad)
    } else {
        0.0
    };
    let tilt = if axis.norm() > 1e-9 {
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
    } else {
        UnitQuaternion::identity()
    };
    let q = tilt * attitude_for(r.acc_world_m_s2);
    let p = &cfg.vehicle;
    let thrust = p.mass_kg
        * (r.acc_world_m_s2[0].powi(2)
            + r.acc_world_m_s2[1].powi(2)
            + (r.acc_world_m_s2[2] + GRAVITY_M_S2).powi(2))
        .sqrt();
    let rotor = (thrust / (4.0 * p.k_eta))
        .sqrt()
        .clamp(p.rotor_speed_min_rad_s, p.rotor_speed_max_rad_s);
    let gains = random_gains(cfg, &mut stream(cfg.seed, GAIN_SALT, i));
    let c = q.coords; // nalgebra stores (i, j, k, w) = (x, y, z, w)
    SampleInit {
        setup: VehicleSetup {
            state: VehicleState {
                pos_world_m: pos,
                vel_world_m_s: vel,
                quat_xyzw: [c[0], c[1], c[2], c[3]],
                omega_body_rad_s: omega,
                rotor_rad_s: [rotor; 4],
            },
            gains,
            trajectory: traj.clone(),
            t0_s: t0,
        },
        kind,
    }
}

/// One closed-loop flight at a replan, as its [`GainPolicy`] sees it.
pub struct PolicyFlight<'a> {
    /// The sample state this flight produces (its identity: ⌊sample index / gains_per_state⌋).
    pub state_index: u64,
    /// 0 at take-off, then one more every `closed_loop_gain_hold_s`.
    pub replan: u64,
    /// Trajectory time of the replan, s.
    pub t_s: f64,
    pub state: VehicleState,
    /// The gains the flight flies up to this replan (`None` at take-off): a tuner's anchor,
    /// as the gain-scheduling loop sends its vehicle's current gains.
    pub gains: Option<Gains>,
    pub trajectory: &'a AnyTrajectory,
    /// The flight's own random stream (seeded by the dataset seed and `state_index`).
    pub rng: &'a mut ChaCha8Rng,
}

/// Picks the gains of the closed-loop flights at take-off and every `closed_loop_gain_hold_s`
/// (module docs). All flights of a block replanning at the same step come in one call, so a
/// policy can batch its work; its answer for a flight must depend on that flight alone.
pub trait GainPolicy {
    type Error: std::error::Error + Send + Sync + 'static;
    /// The gains of each flight, in order.
    fn choose(
        &mut self,
        cfg: &DatagenConfig,
        flights: &mut [PolicyFlight<'_>],
    ) -> Result<Vec<Gains>, Self::Error>;
    /// What the dataset manifest records about the policy (`None`: nothing, as for the
    /// default).
    fn describe(&self) -> Option<serde_json::Value> {
        None
    }
}

/// The default policy: gains uniform in the dataset's gain box at every replan.
#[derive(Debug, Clone, Copy, Default)]
pub struct RandomGains;

impl GainPolicy for RandomGains {
    type Error = std::convert::Infallible;

    fn choose(
        &mut self,
        cfg: &DatagenConfig,
        flights: &mut [PolicyFlight<'_>],
    ) -> Result<Vec<Gains>, Self::Error> {
        Ok(flights
            .iter_mut()
            .map(|f| random_gains(cfg, f.rng))
            .collect())
    }
}

/// Gains uniform in `cfg.gain_bounds`.
pub fn random_gains(cfg: &DatagenConfig, rng: &mut impl Rng) -> Gains {
    Gains::from_array(std::array::from_fn(|k| uniform(rng, cfg.gain_bounds[k])))
}

/// A Gaussian perturbation of `centre` (σ = `std` × each bound's width), clamped into
/// `bounds`; one normal draw per gain, in gain order. The local gain labels draw with it, and so
/// does the server's search (`taco_tuner`), so the labels are the candidates it compares.
pub fn perturbed_gains(
    centre: &[f64; NUM_GAINS],
    bounds: &[[f64; 2]; NUM_GAINS],
    std: f64,
    rng: &mut impl Rng,
) -> [f64; NUM_GAINS] {
    std::array::from_fn(|k| {
        let [lo, hi] = bounds[k];
        let n: f64 = rand_distr::StandardNormal.sample(rng);
        (centre[k] + n * std * (hi - lo)).clamp(lo, hi)
    })
}

/// Replaces the perturbed states of the block's closed-loop sample states (module docs) by the
/// states their closed-loop flights reach, the gains picked by `policy`. `inits[j]` is sample
/// `first + j`.
fn apply_closed_loop<P: GainPolicy>(
    cfg: &DatagenConfig,
    model: &Model,
    first: u64,
    inits: &mut [SampleInit],
    policy: &mut P,
) -> Result<(), SimError> {
    if cfg.closed_loop_fraction <= 0.0 {
        return Ok(());
    }
    let hold_steps = ((cfg.closed_loop_gain_hold_s / cfg.dt_s).round() as u64).max(1);
    // One flight per sample state (the first sample of each run of `gains_per_state`).
    struct Flight {
        state_index: u64,
        at_step: u64,
        rng: ChaCha8Rng,
        trajectory: Arc<AnyTrajectory>,
    }
    // The policy's gains for every flight at `step` (replan `step / hold_steps`).
    let replan = |policy: &mut P,
                  flights: &mut [Flight],
                  states: &[VehicleState],
                  flown: Option<&[Gains]>,
                  step: u64|
     -> Result<Vec<Gains>, SimError> {
        let mut views: Vec<PolicyFlight<'_>> = flights
            .iter_mut()
            .zip(states)
            .enumerate()
            .map(|(i, (f, st))| PolicyFlight {
                state_index: f.state_index,
                replan: step / hold_steps,
                t_s: step as f64 * cfg.dt_s,
                state: *st,
                gains: flown.map(|g| g[i]),
                trajectory: &f.trajectory,
                rng: &mut f.rng,
            })
            .collect();
        let gains = policy
            .choose(cfg, &mut views)
            .map_err(|e| SimError::Policy(Box::new(e)))?;
        if gains.len() != views.len() {
            return Err(SimError::Policy(
                format!("{} gain sets for {} flights", gains.len(), views.len()).into(),
            ));
        }
        Ok(gains)
    };
    let mut flights = Vec::new();
    let mut starts = Vec::new();
    for (j, s) in inits.iter().enumerate() {
        let i = first + j as u64;
        let state_index = i / cfg.gains_per_state;
        if !i.is_multiple_of(cfg.gains_per_state) && j != 0 {
            continue;
        }
        let mut rng = stream(cfg.seed, CLOSED_LOOP_SALT, state_index);
        if rng.random::<f64>() >= cfg.closed_loop_fraction {
            continue;
        }
        let at_step = (s.setup.t0_s / cfg.dt_s).round() as u64;
        let start = s.setup.trajectory.eval(0.0).pos_world_m;
        starts.push(VehicleState::hover_at(&cfg.vehicle, start));
        flights.push(Flight {
            state_index,
            at_step,
            rng,
            trajectory: s.setup.trajectory.clone(),
        });
    }
    if flights.is_empty() {
        return Ok(());
    }
    let mut flown = replan(policy, &mut flights, &starts, None, 0)?;
    let setups = flights
        .iter()
        .zip(starts)
        .zip(flown.iter().copied())
        .map(|((f, state), gains)| VehicleSetup {
            state,
            gains,
            trajectory: f.trajectory.clone(),
            t0_s: 0.0,
        })
        .collect();
    let mut order: Vec<usize> = (0..flights.len()).collect();
    order.sort_by_key(|&f| flights[f].at_step);
    // The state each flight reaches at its sample time and the gains it flies there.
    let mut reached: Vec<Option<(VehicleState, Gains)>> = vec![None; flights.len()];
    let mut sim = BatchSim::new(model.clone(), setups);
    let mut next = 0;
    let mut step = 0u64;
    while next < order.len() {
        while next < order.len() && flights[order[next]].at_step == step {
            let f = order[next];
            let st = sim.state(f);
            let r = sim.reference(f).pos_world_m;
            let err = (0..3)
                .map(|a| (st.pos_world_m[a] - r[a]).powi(2))
                .sum::<f64>()
                .sqrt();
            if matches!(sim.status(f), VehicleStatus::Flying)
                && err <= cfg.closed_loop_max_pos_err_m
            {
                reached[f] = Some((st, flown[f]));
            }
            next += 1;
        }
        if next == order.len() {
            break;
        }
        let until = flights[order[next]].at_step;
        // Step to the next snapshot or gain change, whichever comes first.
        let boundary = (step / hold_steps + 1) * hold_steps;
        let to = until.min(boundary);
        sim.step(to - step);
        step = to;
        if step == boundary {
            let states: Vec<VehicleState> = (0..flights.len()).map(|f| sim.state(f)).collect();
            flown = replan(policy, &mut flights, &states, Some(&flown), step)?;
            for (f, g) in flown.iter().enumerate() {
                sim.set_gains(f, g);
            }
        }
    }
    let by_state: std::collections::HashMap<u64, (u64, VehicleState, Gains)> = flights
        .iter()
        .zip(reached)
        .filter_map(|(fl, r)| r.map(|(st, g)| (fl.state_index, (fl.at_step, st, g))))
        .collect();
    let local_from = cfg.gains_per_state - cfg.local_gains_per_state;
    for (j, s) in inits.iter_mut().enumerate() {
        let i = first + j as u64;
        if let Some((at_step, st, flown)) = by_state.get(&(i / cfg.gains_per_state)) {
            s.setup.state = *st;
            s.setup.t0_s = *at_step as f64 * cfg.dt_s;
            if i % cfg.gains_per_state >= local_from {
                let rng = &mut stream(cfg.seed, LOCAL_GAIN_SALT, i);
                s.setup.gains = Gains::from_array(perturbed_gains(
                    &flown.to_array(),
                    &cfg.gain_bounds,
                    cfg.local_gain_std,
                    rng,
                ));
            }
        }
    }
    Ok(())
}

/// Generates the samples with indices in `range` (closed-loop flights with [`RandomGains`]).
pub fn generate(cfg: &DatagenConfig, range: Range<u64>) -> Result<SampleBlock, SimError> {
    generate_with(cfg, range, &mut RandomGains)
}

/// Generates the samples with indices in `range`, the closed-loop flights' gains picked by
/// `policy`.
///
/// With `airframes`, the range is cut at the runs of `samples_per_airframe` and each part is
/// generated with its run's airframe as the config's `vehicle` (what the policy sees), so a
/// shard still reproduces the rows of a single run.
pub fn generate_with<P: GainPolicy>(
    cfg: &DatagenConfig,
    range: Range<u64>,
    policy: &mut P,
) -> Result<SampleBlock, SimError> {
    cfg.validate()?;
    let Some(sampling) = &cfg.airframes else {
        return generate_one_airframe(cfg, range, policy);
    };
    let n = sampling.samples_per_airframe;
    let mut out = SampleBlock::default();
    let mut at = range.start;
    while at < range.end {
        let k = at / n;
        let end = ((k + 1) * n).min(range.end);
        let airframe = run_airframe(cfg, sampling, k)?;
        let part_cfg = DatagenConfig {
            vehicle: VehicleParams::from_airframe(&airframe),
            airframes: None,
            ..cfg.clone()
        };
        let mut part = generate_one_airframe(&part_cfg, at..end, policy)?;
        part.airframe = vec![airframe.to_array().map(|v| v as f32); part.len()];
        out.append(part);
        at = end;
    }
    Ok(out)
}

/// [`generate_with`] for one vehicle, `cfg.vehicle` (validated by the caller).
fn generate_one_airframe<P: GainPolicy>(
    cfg: &DatagenConfig,
    range: Range<u64>,
    policy: &mut P,
) -> Result<SampleBlock, SimError> {
    if range.is_empty() {
        return Ok(SampleBlock::default());
    }
    let k = cfg.samples_per_trajectory;
    let groups: Vec<u64> = (range.start / k..=(range.end - 1) / k).collect();
    let trajs: Vec<(TrajKind, Arc<AnyTrajectory>)> = groups
        .par_iter()
        .map(|&g| group_trajectory(cfg, g).map(|(kind, t)| (kind, Arc::new(t))))
        .collect::<Result<_, _>>()?;
    let first_group = groups[0];
    let mut inits: Vec<SampleInit> = range
        .clone()
        .into_par_iter()
        .map(|i| {
            let (kind, traj) = &trajs[(i / k - first_group) as usize];
            sample_init(cfg, i, *kind, traj)
        })
        .collect();
    let model = Model::new(cfg.vehicle.clone(), cfg.dt_s, Model::DEFAULT_SUBSTEPS)?;
    apply_closed_loop(cfg, &model, range.start, &mut inits, policy)?;
    let lookahead_dt = cfg.lookahead_dt_s;
    let mut out = SampleBlock::default();
    for s in &inits {
        let st = &s.setup.state;
        let r0 = s.setup.trajectory.eval(s.setup.t0_s);
        out.gains.push(s.setup.gains.to_array().map(|v| v as f32));
        let o: [f64; OBS_DIM] = [
            st.vel_world_m_s[0],
            st.vel_world_m_s[1],
            st.vel_world_m_s[2],
            st.quat_xyzw[0],
            st.quat_xyzw[1],
            st.quat_xyzw[2],
            st.quat_xyzw[3],
            st.omega_body_rad_s[0],
            st.omega_body_rad_s[1],
            st.omega_body_rad_s[2],
        ];
        out.obs.push(o.map(|v| v as f32));
        out.lookahead.push(lookahead(
            &*s.setup.trajectory,
            s.setup.t0_s,
            lookahead_dt,
            st.pos_world_m,
        ));
        out.pos_err.push(std::array::from_fn(|a| {
            (st.pos_world_m[a] - r0.pos_world_m[a]) as f32
        }));
        out.traj_kind.push(s.kind as u8);
    }
    let mut sim = BatchSim::new(model, inits.into_iter().map(|s| s.setup).collect());
    sim.step(cfg.horizon_steps);
    for m in sim.measures() {
        out.measures.push(m.c.map(|v| v as f32));
        out.crashed.push(u8::from(m.crashed));
    }
    Ok(out)
}

/// τ̄: reference positions at t + kΔ (k = 0..=20) relative to `pos_world_m`.
pub fn lookahead(
    traj: &impl Trajectory,
    t_s: f64,
    dt_s: f64,
    pos_world_m: [f64; 3],
) -> [f32; LOOKAHEAD_POINTS * 3] {
    let mut out = [0.0f32; LOOKAHEAD_POINTS * 3];
    for k in 0..LOOKAHEAD_POINTS {
        let p = traj.eval(t_s + k as f64 * dt_s).pos_world_m;
        for a in 0..3 {
            out[3 * k + a] = (p[a] - pos_world_m[a]) as f32;
        }
    }
    out
}

/// τ̄ of a vehicle at `pos_world_m` on `traj` at trajectory time `t_s`, spaced
/// [`LOOKAHEAD_DT_S`], in f64 but rounded through f32 exactly as the training data stores it
/// (what the tuner is asked about when a request names a trajectory instead of a lookahead).
pub fn query_lookahead(traj: &impl Trajectory, t_s: f64, pos_world_m: [f64; 3]) -> Lookahead {
    let flat = lookahead(traj, t_s, LOOKAHEAD_DT_S, pos_world_m);
    std::array::from_fn(|k| std::array::from_fn(|a| f64::from(flat[3 * k + a])))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sampled_airframes_tile_and_are_recorded() {
        let mut sampling = AirframeSampling::default_mixture();
        sampling.samples_per_airframe = 8;
        let cfg = DatagenConfig {
            seed: 5,
            samples_per_trajectory: 4,
            gains_per_state: 2,
            closed_loop_fraction: 0.5,
            airframes: Some(sampling.clone()),
            ..Default::default()
        };
        let all = generate(&cfg, 0..48).unwrap();
        let mut joined = generate(&cfg, 0..13).unwrap();
        joined.append(generate(&cfg, 13..48).unwrap());
        assert_eq!(all, joined);
        assert_eq!(all.airframe.len(), 48);
        // Runs of 8 share one airframe, consecutive runs differ; every one is in the bounds.
        let bounds = sampling.bounds().unwrap();
        for (k, run) in all.airframe.chunks(8).enumerate() {
            assert!(run.iter().all(|a| a == &run[0]));
            let a = run_airframe(&cfg, &sampling, k as u64).unwrap();
            bounds.check(&a).unwrap();
            assert_eq!(run[0], a.to_array().map(|v| v as f32));
        }
        assert!(all.airframe.chunks(8).any(|r| r[0] != all.airframe[0]));
        // Run 0's samples are exactly the single-airframe dataset of that vehicle.
        let single = DatagenConfig {
            vehicle: VehicleParams::from_airframe(&run_airframe(&cfg, &sampling, 0).unwrap()),
            airframes: None,
            ..cfg.clone()
        };
        let one = generate(&single, 0..8).unwrap();
        assert_eq!(one.measures, all.measures[..8]);
        assert!(one.airframe.is_empty());
        let bad = DatagenConfig {
            airframes: Some(AirframeSampling {
                samples_per_airframe: 3,
                ..sampling
            }),
            ..cfg
        };
        assert_eq!(
            bad.validate().unwrap_err().field,
            "airframes.samples_per_airframe"
        );
    }

    #[test]
    fn ranges_concatenate_to_the_whole() {
        let cfg = DatagenConfig {
            seed: 3,
            samples_per_trajectory: 5,
            ..Default::default()
        };
        let all = generate(&cfg, 0..40).unwrap();
        let a = generate(&cfg, 0..13).unwrap();
        let b = generate(&cfg, 13..40).unwrap();
        let mut joined = a.clone();
        joined.gains.extend(&b.gains);
        joined.obs.extend(&b.obs);
        joined.lookahead.extend(&b.lookahead);
        joined.pos_err.extend(&b.pos_err);
        joined.measures.extend(&b.measures);
        joined.crashed.extend(&b.crashed);
        joined.traj_kind.extend(&b.traj_kind);
        assert_eq!(all, joined);
        assert_eq!(all.len(), 40);
        let other_seed = generate(
            &DatagenConfig {
                seed: 4,
                ..cfg.clone()
            },
            0..40,
        )
        .unwrap();
        assert_ne!(all.gains, other_seed.gains);
    }

    #[test]
    fn samples_are_consistent() {
        let cfg = DatagenConfig {
            seed: 9,
            samples_per_trajectory: 2,
            ..Default::default()
        };
        let s = generate(&cfg, 0..64).unwrap();
        for i in 0..s.len() {
            for (k, g) in s.gains[i].iter().enumerate() {
                let [lo, hi] = cfg.gain_bounds[k];
                assert!((lo as f32..=hi as f32).contains(g), "gain {k} = {g}");
            }
            let q = &s.obs[i][3..7];
            assert!((q.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
            // τ̄_0 = τ(t) − x(t) = −e_p.
            for a in 0..3 {
                assert!((s.lookahead[i][a] + s.pos_err[i][a]).abs() < 1e-6);
                assert!(s.pos_err[i][a].abs() <= cfg.pos_offset_m as f32 + 1e-6);
            }
            // Every measure is finite; all but the commanded thrust (index 5) are norms.
            let m = &s.measures[i];
            assert!(m.iter().all(|v| v.is_finite()), "{m:?}");
            assert!(
                m.iter().enumerate().all(|(k, v)| k == 5 || *v >= 0.0),
                "{m:?}"
            );
        }
        // All four trajectory families appear, and most samples fly.
        for kind in TrajKind::ALL {
            assert!(s.traj_kind.contains(&(kind as u8)), "{kind:?} missing");
        }
        assert!(s.crashed.iter().filter(|&&c| c == 1).count() < s.len() / 4);
    }

    #[test]
    fn gains_per_state_shares_the_state() {
        let cfg = DatagenConfig {
            seed: 5,
            samples_per_trajectory: 8,
            gains_per_state: 4,
            ..Default::default()
        };
        let s = generate(&cfg, 0..16).unwrap();
        for i in 0..16 {
            let first = i / 4 * 4;
            assert_eq!(s.obs[i], s.obs[first]);
            assert_eq!(s.lookahead[i], s.lookahead[first]);
            if i != first {
                assert_ne!(s.gains[i], s.gains[first]);
            }
        }
        assert_ne!(s.obs[0], s.obs[4]);
    }

    /// Flies the nominal gains, except for flights whose state index is odd after take-off,
    /// which fly the gain box's upper corner: a policy that depends on the flight only.
    struct Scripted {
        calls: usize,
        seen: Vec<(u64, u64)>,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("scripted")]
    struct Never;

    impl GainPolicy for Scripted {
        type Error = Never;
        fn choose(
            &mut self,
            cfg: &DatagenConfig,
            flights: &mut [PolicyFlight<'_>],
        ) -> Result<Vec<Gains>, Never> {
            self.calls += 1;
            Ok(flights
                .iter()
                .map(|f| {
                    self.seen.push((f.state_index, f.replan));
                    assert!((f.t_s - f.replan as f64 * cfg.closed_loop_gain_hold_s).abs() < 1e-9);
                    let answer = |replan: u64| {
                        if replan > 0 && f.state_index % 2 == 1 {
                            Gains::from_array(cfg.gain_bounds.map(|[_, hi]| hi))
                        } else {
                            Gains::NOMINAL
                        }
                    };
                    // The flight reports the gains of the previous replan (none at take-off).
                    match f.replan {
                        0 => assert_eq!(f.gains, None),
                        r => assert_eq!(f.gains, Some(answer(r - 1)), "replan {r}"),
                    }
                    answer(f.replan)
                })
                .collect())
        }
        fn describe(&self) -> Option<serde_json::Value> {
            Some(serde_json::json!({"policy": "scripted"}))
        }
    }

    #[test]
    fn a_gain_policy_flies_the_closed_loop_flights_and_shards_still_tile() {
        let cfg = DatagenConfig {
            seed: 5,
            samples_per_trajectory: 8,
            gains_per_state: 2,
            closed_loop_fraction: 1.0,
            ..Default::default()
        };
        let n = 64;
        let mut p = Scripted {
            calls: 0,
            seen: Vec::new(),
        };
        let all = generate_with(&cfg, 0..n, &mut p).unwrap();
        assert!(
            p.calls > 1,
            "the policy is asked at take-off and at every replan"
        );
        assert!(p.seen.iter().any(|&(_, r)| r == 0) && p.seen.iter().any(|&(_, r)| r > 2));
        let mut q = Scripted {
            calls: 0,
            seen: Vec::new(),
        };
        let a = generate_with(&cfg, 0..21, &mut q).unwrap();
        let b = generate_with(&cfg, 21..n, &mut q).unwrap();
        assert_eq!(&all.obs[..21], &a.obs[..]);
        assert_eq!(&all.obs[21..], &b.obs[..]);
        assert_eq!(&all.measures[21..], &b.measures[..]);
        // Other gains, other visited states; the sample gains themselves stay random.
        let random = generate(&cfg, 0..n).unwrap();
        assert_eq!(all.gains, random.gains);
        let differ = (0..n as usize)
            .filter(|&i| all.obs[i] != random.obs[i])
            .count();
        assert!(differ > n as usize / 2, "{differ} of {n} states differ");
        // The default policy through the generic entry point is the default generator.
        assert_eq!(generate_with(&cfg, 0..n, &mut RandomGains).unwrap(), random);
    }

    #[test]
    fn local_gain_labels_perturb_the_flown_gains_and_tile_across_shards() {
        struct Nominal;
        impl GainPolicy for Nominal {
            type Error = Never;
            fn choose(
                &mut self,
                _: &DatagenConfig,
                flights: &mut [PolicyFlight<'_>],
            ) -> Result<Vec<Gains>, Never> {
                Ok(vec![Gains::NOMINAL; flights.len()])
            }
        }
        let cfg = DatagenConfig {
            closed_loop_fraction: 1.0,
            gains_per_state: 8,
            local_gains_per_state: 3,
            local_gain_std: 0.02,
            ..Default::default()
        };
        let all = generate_with(&cfg, 0..64, &mut Nominal).unwrap();
        let nominal = Gains::NOMINAL.to_array();
        // Within 6 σ of the flown (nominal) gains on every axis: the 3 local labels of each
        // state; the 5 uniform ones are not (with σ = 2 % of the box).
        let near = |g: &[f32; 8]| {
            (0..8).all(|k| {
                let [lo, hi] = cfg.gain_bounds[k];
                (f64::from(g[k]) - nominal[k]).abs() <= 6.0 * 0.02 * (hi - lo) + 1e-4 * hi
            })
        };
        // A state whose flight crashed or strayed keeps its perturbed state and uniform labels.
        let mut closed_loop = 0;
        for (s, group) in all.gains.chunks(8).enumerate() {
            let flags: Vec<bool> = group.iter().map(near).collect();
            assert!(flags[..5].iter().all(|f| !f), "state {s}: {group:?}");
            assert!(flags[5..].iter().all(|f| *f) || flags[5..].iter().all(|f| !f));
            closed_loop += usize::from(flags[5]);
        }
        assert!(closed_loop >= 5, "{closed_loop} of 8 states closed-loop");
        // The local labels differ from each other and from the centre.
        assert_ne!(all.gains[5], all.gains[6]);
        assert!(
            all.gains[5]
                .iter()
                .zip(nominal)
                .any(|(a, b)| f64::from(*a) != b)
        );
        // Shards reproduce the single run, cut inside a state's run of samples.
        let mut parts = generate_with(&cfg, 0..29, &mut Nominal).unwrap();
        parts.append(generate_with(&cfg, 29..64, &mut Nominal).unwrap());
        assert_eq!(parts.gains, all.gains);
        assert_eq!(parts.measures, all.measures);
        // Without closed-loop states every label stays uniform.
        let open = DatagenConfig {
            closed_loop_fraction: 0.0,
            ..cfg.clone()
        };
        let o = generate_with(&open, 0..64, &mut Nominal).unwrap();
        assert!(o.gains.iter().filter(|g| near(g)).count() < 4);
        for (f, bad) in [
            (
                "local_gains_per_state",
                DatagenConfig {
                    local_gains_per_state: 9,
                    ..cfg.clone()
                },
            ),
            (
                "local_gain_std",
                DatagenConfig {
                    local_gain_std: 0.0,
                    ..cfg.clone()
                },
            ),
        ] {
            assert_eq!(bad.validate().unwrap_err().field, f);
        }
    }

    #[test]
    fn a_policy_that_miscounts_or_fails_is_an_error() {
        struct Short;
        impl GainPolicy for Short {
            type Error = Never;
            fn choose(
                &mut self,
                _: &DatagenConfig,
                flights: &mut [PolicyFlight<'_>],
            ) -> Result<Vec<Gains>, Never> {
                Ok(vec![Gains::NOMINAL; flights.len().saturating_sub(1)])
            }
        }
        struct Failing;
        impl GainPolicy for Failing {
            type Error = Never;
            fn choose(
                &mut self,
                _: &DatagenConfig,
                _: &mut [PolicyFlight<'_>],
            ) -> Result<Vec<Gains>, Never> {
                Err(Never)
            }
        }
        let cfg = DatagenConfig {
            closed_loop_fraction: 1.0,
            ..Default::default()
        };
        let e = generate_with(&cfg, 0..8, &mut Short).unwrap_err();
        assert!(matches!(e, SimError::Policy(_)), "{e}");
        assert!(e.to_string().contains("gain sets for"), "{e}");
        let e = generate_with(&cfg, 0..8, &mut Failing).unwrap_err();
        assert_eq!(e.to_string(), "gain policy: scripted");
        // Without closed-loop states the policy is never asked.
        let open = DatagenConfig {
            closed_loop_fraction: 0.0,
            ..Default::default()
        };
        assert!(generate_with(&open, 0..8, &mut Failing).is_ok());
    }

    #[test]
    fn closed_loop_states_come_from_flights_and_tile() {
        let cfg = DatagenConfig {
            seed: 11,
            samples_per_trajectory: 8,
            gains_per_state: 2,
            closed_loop_fraction: 1.0,
            ..Default::default()
        };
        let n = 96;
        let all = generate(&cfg, 0..n).unwrap();
        // Shards cut inside a state (odd boundary) reproduce the whole.
        let a = generate(&cfg, 0..37).unwrap();
        let b = generate(&cfg, 37..n).unwrap();
        assert_eq!(&all.obs[..37], &a.obs[..]);
        assert_eq!(&all.obs[37..], &b.obs[..]);
        assert_eq!(&all.measures[37..], &b.measures[..]);
        // The states are not the perturbed ones: positions leave the ±pos_offset box, and
        // samples of one state share it.
        let perturbed = generate(
            &DatagenConfig {
                closed_loop_fraction: 0.0,
                ..cfg.clone()
            },
            0..n,
        )
        .unwrap();
        let same = (0..n as usize)
            .filter(|&i| all.obs[i] == perturbed.obs[i])
            .count();
        assert!(same < n as usize / 4, "{same} of {n} states unchanged");
        let far = (0..n as usize)
            .filter(|&i| {
                all.pos_err[i]
                    .iter()
                    .any(|e| e.abs() > cfg.pos_offset_m as f32)
            })
            .count();
        assert!(far > 0, "no closed-loop state left the perturbation box");
        for i in (0..n as usize).step_by(2) {
            assert_eq!(all.obs[i], all.obs[i + 1]);
            assert_eq!(all.pos_err[i], all.pos_err[i + 1]);
            let e = all.pos_err[i].iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!(e <= cfg.closed_loop_max_pos_err_m as f32 + 1e-4, "{e}");
            let q = &all.obs[i][3..7];
            assert!((q.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-5);
        }
        // A fraction of 0 leaves the default datasets bit for bit unchanged.
        let cfg0 = DatagenConfig {
            closed_loop_fraction: 0.0,
            ..cfg.clone()
        };
        let def = DatagenConfig {
            seed: 11,
            samples_per_trajectory: 8,
            gains_per_state: 2,
            ..Default::default()
        };
        assert_eq!(
            generate(&cfg0, 0..16).unwrap(),
            generate(&def, 0..16).unwrap()
        );
        let half = generate(
            &DatagenConfig {
                closed_loop_fraction: 0.5,
                ..cfg.clone()
            },
            0..n,
        )
        .unwrap();
        let from_flights = (0..n as usize)
            .filter(|&i| half.obs[i] != perturbed.obs[i])
            .count();
        assert!((16..=80).contains(&from_flights), "{from_flights}");
    }

    #[test]
    fn bad_config_is_refused() {
        let cfg = DatagenConfig {
            gain_bounds: [[1.0, 0.5]; 8],
            ..Default::default()
        };
        match generate(&cfg, 0..4) {
            Err(SimError::Invalid(e)) => assert_eq!(e.field, "gain_bounds[0]", "{e}"),
            other => panic!("expected SimError::Invalid, got {other:?}"),
        }
        type Edit = fn(&mut DatagenConfig);
        let cases: [(&str, Edit); 13] = [
            ("speed_m_s", |c| c.speed_m_s = [0.0, 1.0]),
            ("closed_loop_fraction", |c| c.closed_loop_fraction = 1.5),
            ("closed_loop_gain_hold_s", |c| {
                c.closed_loop_gain_hold_s = 0.0
            }),
            ("closed_loop_max_pos_err_m", |c| {
                c.closed_loop_max_pos_err_m = f64::NAN
            }),
            ("samples_per_trajectory", |c| c.samples_per_trajectory = 0),
            ("gains_per_state", |c| c.gains_per_state = 3),
            ("waypoints", |c| c.waypoints = [1, 4]),
            ("horizon_steps", |c| c.horizon_steps = 0),
            ("att_offset_rad", |c| c.att_offset_rad = -0.1),
            ("box_min_m", |c| c.box_min_m[1] = f64::NAN),
            ("box_max_m", |c| c.box_max_m[2] = 0.0),
            ("waypoint_spacing_m", |c| c.waypoint_spacing_m = [2.0, 1.0]),
            ("vehicle.mass_kg", |c| c.vehicle.mass_kg = 0.0),
        ];
        for (field, edit) in cases {
            let mut cfg = DatagenConfig::default();
            edit(&mut cfg);
            let e = cfg.validate().unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        let cfg = DatagenConfig {
            dt_s: -0.01,
            closed_loop_gain_hold_s: 0.5,
            ..Default::default()
        };
        assert_eq!(cfg.validate().unwrap_err().field, "dt_s");
        let cfg = DatagenConfig {
            lookahead_dt_s: 0.0,
            ..Default::default()
        };
        assert_eq!(cfg.validate().unwrap_err().field, "lookahead_dt_s");
        assert!(
            DatagenConfig {
                speed_m_s: [0.0, 1.0],
                ..Default::default()
            }
            .validate()
            .unwrap_err()
            .to_string()
            .contains("speed_m_s: must satisfy 0 < lo <= hi, got [0, 1]")
        );
    }

    #[test]
    fn a_sampler_that_gives_up_is_a_trajectory_error() {
        // Spacing the 0.1 m box cannot hold: every draw is rejected.
        let cfg = DatagenConfig {
            box_min_m: [0.0; 3],
            box_max_m: [0.1; 3],
            waypoint_spacing_m: [1.0, 2.0],
            ..Default::default()
        };
        cfg.validate().unwrap();
        assert!(matches!(
            group_trajectory(&cfg, 0),
            Err(SimError::Trajectory(crate::traj::TrajError::Sampler(
                SamplerError::Exhausted { index: 1, .. }
            )))
        ));
    }
}
