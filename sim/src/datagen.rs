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
//! Determinism: sample `i` draws from its own RNG stream (seed, i) and its trajectory from the
//! stream (seed, ⌊i / samples_per_trajectory⌋), so any index range — a shard — reproduces
//! exactly the rows a single run would write there, whatever the thread count or block size.
//! Pure and I/O-free; [`crate::dataset`] writes the files.

use std::ops::Range;
use std::sync::Arc;

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::batch::{BatchSim, VehicleSetup, VehicleStatus};
use crate::bench::GAIN_BOUNDS;
use crate::control::Gains;
use crate::dynamics::{Model, VehicleState};
use crate::measures::NUM_MEASURES;
use crate::params::{GRAVITY_M_S2, VehicleParams};
use crate::traj::{AnyTrajectory, MinSnap, RandomPolynomial, Trajectory, WaypointSampler, ZigZag};

/// Lookahead points: τ(t + k·0.05 s) for k = 0..=20 (1 s), relative to the current position.
pub const LOOKAHEAD_POINTS: usize = 21;
/// Observation o = [v (3, world), q (4, x y z w), ω (3, body)].
pub const OBS_DIM: usize = 10;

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
    pub horizon_steps: u64,
    pub dt_s: f64,
    pub lookahead_dt_s: f64,
    pub vehicle: VehicleParams,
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

impl Default for DatagenConfig {
    fn default() -> Self {
        Self {
            seed: 0,
            samples_per_trajectory: 16,
            gains_per_state: 1,
            gain_bounds: GAIN_BOUNDS.map(|(lo, hi)| [lo, hi]),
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
            horizon_steps: 100,
            dt_s: 0.01,
            lookahead_dt_s: 0.05,
            vehicle: VehicleParams::crazyflie(),
        }
    }
}

impl DatagenConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (i, [lo, hi]) in self.gain_bounds.iter().enumerate() {
            if !(lo.is_finite() && hi.is_finite() && *lo >= 0.0 && lo <= hi) {
                return Err(format!(
                    "gain_bounds[{i}] must satisfy 0 <= lo <= hi, got [{lo}, {hi}]"
                ));
            }
        }
        if self.samples_per_trajectory == 0 {
            return Err("samples_per_trajectory must be >= 1".into());
        }
        if self.gains_per_state == 0
            || !self
                .samples_per_trajectory
                .is_multiple_of(self.gains_per_state)
        {
            return Err("gains_per_state must be >= 1 and divide samples_per_trajectory".into());
        }
        let [s0, s1] = self.speed_m_s;
        if !(s0 > 0.0 && s0 <= s1 && s1.is_finite()) {
            return Err(format!(
                "speed_m_s must satisfy 0 < lo <= hi, got [{s0}, {s1}]"
            ));
        }
        let [w0, w1] = self.waypoints;
        if !(2..=64).contains(&w0) || w0 > w1 || w1 > 64 {
            return Err(format!(
                "waypoints must satisfy 2 <= lo <= hi <= 64, got [{w0}, {w1}]"
            ));
        }
        if self.horizon_steps == 0 || self.horizon_steps > 10_000 {
            return Err("horizon_steps must be in 1..=10000".into());
        }
        for (name, v) in [
            ("null_space_sigma_m", self.null_space_sigma_m),
            ("pos_offset_m", self.pos_offset_m),
            ("vel_offset_m_s", self.vel_offset_m_s),
            ("att_offset_rad", self.att_offset_rad),
            ("rate_offset_rad_s", self.rate_offset_rad_s),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("{name} must be finite and >= 0, got {v}"));
            }
        }
        if !(0.0..=1.0).contains(&self.closed_loop_fraction) {
            return Err(format!(
                "closed_loop_fraction must be in [0, 1], got {}",
                self.closed_loop_fraction
            ));
        }
        if !(self.closed_loop_gain_hold_s.is_finite()
            && self.closed_loop_gain_hold_s >= self.dt_s
            && self.closed_loop_gain_hold_s <= 60.0)
        {
            return Err(format!(
                "closed_loop_gain_hold_s must be in [dt_s, 60], got {}",
                self.closed_loop_gain_hold_s
            ));
        }
        if !(self.closed_loop_max_pos_err_m.is_finite() && self.closed_loop_max_pos_err_m > 0.0) {
            return Err(format!(
                "closed_loop_max_pos_err_m must be finite and > 0, got {}",
                self.closed_loop_max_pos_err_m
            ));
        }
        WaypointSampler::new(
            self.box_min_m,
            self.box_max_m,
            self.waypoint_spacing_m[0],
            self.waypoint_spacing_m[1],
        )
        .map_err(|e| e.to_string())?;
        Model::new(self.vehicle.clone(), self.dt_s, 1)?;
        if !(self.lookahead_dt_s.is_finite() && self.lookahead_dt_s > 0.0) {
            return Err("lookahead_dt_s must be > 0".into());
        }
        Ok(())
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
}

impl SampleBlock {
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

fn stream(seed: u64, salt: u64, index: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ salt);
    rng.set_stream(index);
    rng
}

fn uniform(rng: &mut impl Rng, [lo, hi]: [f64; 2]) -> f64 {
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
) -> Result<(TrajKind, AnyTrajectory), String> {
    let mut rng = stream(cfg.seed, TRAJ_SALT, group);
    let kind = TrajKind::ALL[rng.random_range(0..TrajKind::ALL.len())];
    let sampler = WaypointSampler::new(
        cfg.box_min_m,
        cfg.box_max_m,
        cfg.waypoint_spacing_m[0],
        cfg.waypoint_spacing_m[1],
    )
    .map_err(|e| e.to_string())?;
    let n = rng.random_range(cfg.waypoints[0]..=cfg.waypoints[1]);
    let wp = sampler
        .sample(n, None, &mut rng)
        .map_err(|e| e.to_string())?;
    let speed = uniform(&mut rng, cfg.speed_m_s);
    let traj = match kind {
        TrajKind::MinsnapConstant => {
            AnyTrajectory::from(MinSnap::with_avg_speed(&wp, speed).map_err(|e| e.to_string())?)
        }
        TrajKind::MinsnapVarying => {
            let speeds: Vec<f64> = (1..wp.len())
                .map(|_| uniform(&mut rng, cfg.speed_m_s))
                .collect();
            AnyTrajectory::from(
                MinSnap::with_segment_speeds(&wp, &speeds).map_err(|e| e.to_string())?,
            )
        }
        TrajKind::RandomPolynomial => {
            let ms = MinSnap::with_avg_speed(&wp, speed).map_err(|e| e.to_string())?;
            AnyTrajectory::from(
                RandomPolynomial::sample(ms, cfg.null_space_sigma_m, &mut rng)
                    .map_err(|e| e.to_string())?,
            )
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
            AnyTrajectory::ZigZag(
                ZigZag::new(wp[0], &knots[1..], &durations).map_err(|e| e.to_string())?,
            )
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
    let mut gain_rng = stream(cfg.seed, GAIN_SALT, i);
    let gains = Gains::from_array(std::array::from_fn(|k| {
        uniform(&mut gain_rng, cfg.gain_bounds[k])
    }));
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

/// Replaces the perturbed states of the block's closed-loop sample states (module docs) by the
/// states their closed-loop flights reach. `inits[j]` is sample `first + j`.
fn apply_closed_loop(
    cfg: &DatagenConfig,
    model: &Model,
    first: u64,
    inits: &mut [SampleInit],
) -> Result<(), String> {
    if cfg.closed_loop_fraction <= 0.0 {
        return Ok(());
    }
    let hold_steps = ((cfg.closed_loop_gain_hold_s / cfg.dt_s).round() as u64).max(1);
    // One flight per sample state (the first sample of each run of `gains_per_state`).
    struct Flight {
        state_index: u64,
        at_step: u64,
        rng: ChaCha8Rng,
    }
    let mut flights = Vec::new();
    let mut setups = Vec::new();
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
        let gains = Gains::from_array(std::array::from_fn(|k| {
            uniform(&mut rng, cfg.gain_bounds[k])
        }));
        setups.push(VehicleSetup {
            state: VehicleState::hover_at(&cfg.vehicle, start),
            gains,
            trajectory: s.setup.trajectory.clone(),
            t0_s: 0.0,
        });
        flights.push(Flight {
            state_index,
            at_step,
            rng,
        });
    }
    if flights.is_empty() {
        return Ok(());
    }
    let mut order: Vec<usize> = (0..flights.len()).collect();
    order.sort_by_key(|&f| flights[f].at_step);
    let mut reached: Vec<Option<VehicleState>> = vec![None; flights.len()];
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
                reached[f] = Some(st);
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
            for (f, fl) in flights.iter_mut().enumerate() {
                let g = Gains::from_array(std::array::from_fn(|k| {
                    uniform(&mut fl.rng, cfg.gain_bounds[k])
                }));
                sim.set_gains(f, &g);
            }
        }
    }
    let by_state: std::collections::HashMap<u64, (u64, VehicleState)> = flights
        .iter()
        .zip(reached)
        .filter_map(|(fl, st)| st.map(|st| (fl.state_index, (fl.at_step, st))))
        .collect();
    for (j, s) in inits.iter_mut().enumerate() {
        let i = first + j as u64;
        if let Some((at_step, st)) = by_state.get(&(i / cfg.gains_per_state)) {
            s.setup.state = *st;
            s.setup.t0_s = *at_step as f64 * cfg.dt_s;
        }
    }
    Ok(())
}

/// Generates the samples with indices in `range`.
pub fn generate(cfg: &DatagenConfig, range: Range<u64>) -> Result<SampleBlock, String> {
    cfg.validate()?;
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
    apply_closed_loop(cfg, &model, range.start, &mut inits)?;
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

#[cfg(test)]
mod tests {
    use super::*;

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
        assert!(generate(&cfg, 0..4).unwrap_err().contains("gain_bounds[0]"));
        let cfg = DatagenConfig {
            speed_m_s: [0.0, 1.0],
            ..Default::default()
        };
        assert!(cfg.validate().unwrap_err().contains("speed_m_s"));
        let cfg = DatagenConfig {
            closed_loop_fraction: 1.5,
            ..Default::default()
        };
        assert!(cfg.validate().unwrap_err().contains("closed_loop_fraction"));
        let cfg = DatagenConfig {
            closed_loop_gain_hold_s: 0.0,
            ..Default::default()
        };
        assert!(
            cfg.validate()
                .unwrap_err()
                .contains("closed_loop_gain_hold_s")
        );
    }
}
