//! Batched closed-loop rollouts: many vehicles, each with its own gains, state, trajectory and
//! start time, stepped in SIMD chunks of [`LANES`] and in parallel over chunks with rayon.
//!
//! Every vehicle's arithmetic depends only on its own lane, so results are bit-identical for a
//! given input whatever the thread count or batch size. A vehicle whose position error exceeds
//! [`CRASH_POS_ERR_M`] or whose state turns non-finite is marked crashed and stops stepping.

use std::sync::Arc;

use rayon::prelude::*;

use taco_core::Gains;

use crate::control::{CommandX4, GainsX4, ReferenceX4, se3_control};
use crate::dynamics::{Model, StateX4, VehicleState};
use crate::lanes::{LANES, V, mask, norm3, set_lane, splat};
use crate::measures::{MeasureAccX4, PerfMeasures};
use crate::traj::{FlatOutput, PolyPiece, Trajectory};

/// Position error beyond which a vehicle counts as crashed, m.
pub const CRASH_POS_ERR_M: f64 = 5.0;

/// Why a vehicle stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CrashReason {
    PositionError,
    NonFinite,
}

/// Status of one vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VehicleStatus {
    Flying,
    /// Crashed at the start of global step `at_step`; its state is frozen there.
    Crashed {
        at_step: u64,
        reason: CrashReason,
    },
}

/// Everything that defines one vehicle of a batch.
#[derive(Debug, Clone)]
pub struct VehicleSetup<Tr> {
    pub state: VehicleState,
    pub gains: Gains,
    pub trajectory: Arc<Tr>,
    /// Trajectory time of the batch's step 0, s.
    pub t0_s: f64,
}

#[derive(Debug, Clone)]
struct Chunk<Tr> {
    state: StateX4,
    gains: GainsX4,
    traj: [Option<Arc<Tr>>; LANES],
    t0_s: [f64; LANES],
    status: [VehicleStatus; LANES],
    acc: MeasureAccX4,
    /// Steps taken in the current measurement window.
    window_steps: u32,
}

impl<Tr: Trajectory> Chunk<Tr> {
    fn live(&self) -> [bool; LANES] {
        std::array::from_fn(|l| self.traj[l].is_some() && self.status[l] == VehicleStatus::Flying)
    }

    fn flat(&self, l: usize, step: u64, dt_s: f64) -> FlatOutput {
        match &self.traj[l] {
            Some(tr) => tr.eval(self.t0_s[l] + step as f64 * dt_s),
            None => FlatOutput::default(),
        }
    }

    #[inline]
    fn reference(&self, step: u64, dt_s: f64) -> ReferenceX4 {
        let t: [f64; LANES] = std::array::from_fn(|l| self.t0_s[l] + step as f64 * dt_s);
        let pieces: [Option<PolyPiece<'_>>; LANES] =
            std::array::from_fn(|l| self.traj[l].as_ref().and_then(|tr| tr.poly_piece(t[l])));
        // Polynomial lanes in SIMD (the same arithmetic as `PolyPiece::control_reference`),
        // the others one by one.
        let [x, y, z, yaw] = poly_lanes(&pieces);
        let mut pos = [x[0], y[0], z[0]];
        let mut vel = [x[1], y[1], z[1]];
        let mut acc = [x[2], y[2], z[2]];
        let mut yaw_ang = [yaw[0], yaw[1]];
        for l in 0..LANES {
            if pieces[l].is_none()
                && let Some(tr) = &self.traj[l]
            {
                let f = tr.eval_control(t[l]);
                set_lane(&mut pos, l, f.pos_world_m);
                set_lane(&mut vel, l, f.vel_world_m_s);
                set_lane(&mut acc, l, f.acc_world_m_s2);
                set_lane(&mut yaw_ang, l, [f.yaw_rad, f.yaw_rate_rad_s]);
            }
        }
        let [yaw_rad, yaw_rate] = yaw_ang;
        // cos/sin are costly and most references have zero yaw.
        let (cos_yaw, sin_yaw) = if yaw_rad.simd_eq(splat(0.0)).all() {
            (splat(1.0), splat(0.0))
        } else {
            let sc = yaw_rad.to_array().map(f64::sin_cos);
            (V::new(sc.map(|v| v.1)), V::new(sc.map(|v| v.0)))
        };
        ReferenceX4 {
            pos,
            vel,
            acc,
            cos_yaw,
            sin_yaw,
            yaw_rate,
        }
    }

    /// Runs `n` closed-loop steps starting at global step `step0`.
    fn run(&mut self, model: &Model, step0: u64, n: u64) {
        let crash_sq = splat(CRASH_POS_ERR_M * CRASH_POS_ERR_M);
        for step in step0..step0 + n {
            let live = self.live();
            if !live.iter().any(|&b| b) {
                return;
            }
            let r = self.reference(step, model.dt_s);
            let cmd: CommandX4 = se3_control(model, &self.gains, &self.state, &r);
            let e = &cmd.pos_err_m;
            let err_sq = e[0] * e[0] + e[1] * e[1] + e[2] * e[2];
            let finite = self.state.finite_mask().to_bitmask();
            let far = err_sq.simd_gt(crash_sq).to_bitmask();
            let mut ok = live;
            for l in 0..LANES {
                if !live[l] {
                    continue;
                }
                let reason = if finite & (1 << l) == 0 {
                    Some(CrashReason::NonFinite)
                } else if far & (1 << l) != 0 {
                    Some(CrashReason::PositionError)
                } else {
                    None
                };
                if let Some(reason) = reason {
                    self.status[l] = VehicleStatus::Crashed {
                        at_step: step,
                        reason,
                    };
                    ok[l] = false;
                }
            }
            let m = mask(ok);
            if self.window_steps > 0 {
                self.acc
                    .add_state(m, &cmd.pos_err_m, &cmd.vel_err_m_s, &self.state.omega_body);
            }
            self.acc.add_command(m, cmd.thrust_n, &cmd.moment_body_nm);
            let next = model.step(&self.state, &cmd.rotor_rad_s);
            self.state = StateX4::select(m, &next, &self.state);
            self.window_steps += 1;
        }
    }
}

/// [`PolyPiece::control_reference`] of up to [`LANES`] pieces at once (empty lanes give zeros):
/// value, first and second derivative of x, y, z and yaw.
#[inline(always)]
fn poly_lanes(pieces: &[Option<PolyPiece<'_>>; LANES]) -> [[V; 3]; 4] {
    let t = V::new(std::array::from_fn(|l| pieces[l].map_or(0.0, |p| p.tau_s)));
    let two = splat(2.0);
    let axis = |a: usize| {
        let (mut p, mut d1, mut d2) = (splat(0.0), splat(0.0), splat(0.0));
        for j in (0..8).rev() {
            let c = V::new(std::array::from_fn(|l| {
                pieces[l].map_or(0.0, |p| p.coeffs[a][j])
            }));
            d2 = d2.mul_add(t, two * d1);
            d1 = d1.mul_add(t, p);
            p = p.mul_add(t, c);
        }
        [p, d1, d2]
    };
    [axis(0), axis(1), axis(2), axis(3)]
}

/// A batch of vehicles flown in closed loop with the SE(3) controller.
#[derive(Debug, Clone)]
pub struct BatchSim<Tr> {
    model: Model,
    chunks: Vec<Chunk<Tr>>,
    len: usize,
    step: u64,
}

impl<Tr: Trajectory> BatchSim<Tr> {
    /// Builds a batch. The model fixes the vehicle parameters, dt and the integrator.
    pub fn new(model: Model, vehicles: Vec<VehicleSetup<Tr>>) -> Self {
        let len = vehicles.len();
        let mut chunks = Vec::with_capacity(len.div_ceil(LANES));
        let mut it = vehicles.into_iter();
        let pad = VehicleState::hover_at(&model.params, [0.0; 3]);
        loop {
            let lanes: Vec<VehicleSetup<Tr>> = it.by_ref().take(LANES).collect();
            if lanes.is_empty() {
                break;
            }
            let states: [VehicleState; LANES] =
                std::array::from_fn(|l| lanes.get(l).map_or(pad, |v| v.state));
            let gains: [Gains; LANES] =
                std::array::from_fn(|l| lanes.get(l).map_or(Gains::NOMINAL, |v| v.gains));
            chunks.push(Chunk {
                state: StateX4::from_lanes(&states),
                gains: GainsX4::from_lanes(&gains),
                traj: std::array::from_fn(|l| lanes.get(l).map(|v| v.trajectory.clone())),
                t0_s: std::array::from_fn(|l| lanes.get(l).map_or(0.0, |v| v.t0_s)),
                status: [VehicleStatus::Flying; LANES],
                acc: MeasureAccX4::default(),
                window_steps: 0,
            });
        }
        Self {
            model,
            chunks,
            len,
            step: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    pub fn model(&self) -> &Model {
        &self.model
    }

    /// Global steps taken since construction.
    pub fn steps_taken(&self) -> u64 {
        self.step
    }

    /// Time of the batch clock, s (vehicle `i` is at trajectory time `t0_s[i]` + this).
    pub fn time_s(&self) -> f64 {
        self.step as f64 * self.model.dt_s
    }

    /// Advances every flying vehicle by `n` control steps, in parallel over chunks.
    pub fn step(&mut self, n: u64)
    where
        Tr: Send + Sync,
    {
        let (model, step0) = (&self.model, self.step);
        if self.chunks.len() == 1 {
            self.chunks[0].run(model, step0, n);
        } else {
            self.chunks
                .par_iter_mut()
                .with_min_len(4)
                .for_each(|c| c.run(model, step0, n));
        }
        self.step += n;
    }

    fn at(&self, i: usize) -> (&Chunk<Tr>, usize) {
        assert!(
            i < self.len,
            "vehicle index {i} out of range for a batch of {}",
            self.len
        );
        (&self.chunks[i / LANES], i % LANES)
    }

    fn at_mut(&mut self, i: usize) -> (&mut Chunk<Tr>, usize) {
        assert!(
            i < self.len,
            "vehicle index {i} out of range for a batch of {}",
            self.len
        );
        (&mut self.chunks[i / LANES], i % LANES)
    }

    pub fn state(&self, i: usize) -> VehicleState {
        let (c, l) = self.at(i);
        c.state.lane(l)
    }

    pub fn status(&self, i: usize) -> VehicleStatus {
        let (c, l) = self.at(i);
        c.status[l]
    }

    pub fn gains(&self, i: usize) -> Gains {
        let (c, l) = self.at(i);
        c.gains.lane(l)
    }

    /// Changes the reference of vehicle `i` from the next step on, its clock unchanged
    /// (receding-horizon trajectory adaptation).
    pub fn set_trajectory(&mut self, i: usize, trajectory: Arc<Tr>) {
        let (c, l) = self.at_mut(i);
        c.traj[l] = Some(trajectory);
    }

    /// Changes the gains of vehicle `i` from the next step on (gain scheduling).
    pub fn set_gains(&mut self, i: usize, g: &Gains) {
        let (c, l) = self.at_mut(i);
        c.gains.set_lane(l, g);
    }

    /// Trajectory time of vehicle `i` now, s.
    pub fn vehicle_time_s(&self, i: usize) -> f64 {
        let (c, l) = self.at(i);
        c.t0_s[l] + self.time_s()
    }

    /// The reference of vehicle `i` at its current time.
    pub fn reference(&self, i: usize) -> FlatOutput {
        let (c, l) = self.at(i);
        c.flat(l, self.step, self.model.dt_s)
    }

    pub fn trajectory(&self, i: usize) -> &Arc<Tr> {
        let (c, l) = self.at(i);
        c.traj[l].as_ref().expect("index checked")
    }

    /// Starts a new measurement window for every vehicle.
    pub fn reset_measures(&mut self) {
        for c in &mut self.chunks {
            c.acc = MeasureAccX4::default();
            c.window_steps = 0;
        }
    }

    /// Measures of every vehicle over the window since the last [`reset_measures`](Self::reset_measures)
    /// (see [`crate::measures`] for the definitions).
    pub fn measures(&self) -> Vec<PerfMeasures> {
        let dt = self.model.dt_s;
        let mut out = Vec::with_capacity(self.len);
        for c in &self.chunks {
            // The window's last state x_{n+H} enters the state means and the terminal error.
            let live = c.live();
            let r = c.reference(self.step, dt);
            let ex: [V; 3] = std::array::from_fn(|k| c.state.pos[k] - r.pos[k]);
            let ev: [V; 3] = std::array::from_fn(|k| c.state.vel[k] - r.vel[k]);
            let mut acc = c.acc;
            if c.window_steps > 0 {
                acc.add_state(mask(live), &ex, &ev, &c.state.omega_body);
            }
            let term = norm3(&ex).to_array();
            for (l, &term_l) in term.iter().enumerate() {
                if c.traj[l].is_none() {
                    break;
                }
                let crashed = c.status[l] != VehicleStatus::Flying
                    || !c.state.lane(l).is_finite()
                    || !term_l.is_finite()
                    || term_l > CRASH_POS_ERR_M;
                // A diverged vehicle is scored by the crash threshold, never by NaN.
                let term_l = if term_l.is_finite() {
                    term_l
                } else {
                    CRASH_POS_ERR_M
                };
                out.push(acc.lane(l, term_l, crashed));
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bench::random_gains;
    use crate::params::VehicleParams;
    use crate::traj::{AnyTrajectory, Hover, MinSnap, WaypointSampler};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn random_batch(n: usize, seed: u64) -> Vec<VehicleSetup<AnyTrajectory>> {
        let p = VehicleParams::crazyflie();
        let sampler = WaypointSampler::new([-2.0, -2.0, 0.5], [2.0, 2.0, 2.0], 0.8, 1.5).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| {
                let wp = sampler.sample(4, None, &mut rng).unwrap();
                let ms = MinSnap::with_avg_speed(&wp, 1.0).unwrap();
                VehicleSetup {
                    state: VehicleState::hover_at(&p, wp[0]),
                    gains: random_gains(&mut rng),
                    trajectory: Arc::new(AnyTrajectory::from(ms)),
                    t0_s: 0.0,
                }
            })
            .collect()
    }

    fn model() -> Model {
        Model::new(VehicleParams::crazyflie(), 0.01, 1).unwrap()
    }

    #[test]
    fn batched_equals_single_and_ignores_thread_count() {
        let setups = random_batch(13, 7);
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let mut sim = BatchSim::new(model(), setups.clone());
                sim.step(150);
                (0..sim.len()).map(|i| sim.state(i)).collect::<Vec<_>>()
            })
        };
        let one = run(1);
        let two = run(2);
        assert_eq!(one, two, "thread count changed the result");
        // Each vehicle alone (a chunk with one live lane) gives the same bits.
        for (i, s) in setups.iter().enumerate() {
            let mut sim = BatchSim::new(model(), vec![s.clone()]);
            sim.step(150);
            assert_eq!(
                sim.state(0),
                one[i],
                "vehicle {i} differs between single and batched"
            );
        }
    }

    #[test]
    fn measures_of_a_perfect_hover() {
        let p = VehicleParams::crazyflie();
        let traj = Arc::new(AnyTrajectory::Hover(Hover {
            pos_world_m: [0.0, 0.0, 1.0],
        }));
        let setup = VehicleSetup {
            state: VehicleState::hover_at(&p, [0.0, 0.0, 1.0]),
            gains: Gains::NOMINAL,
            trajectory: traj,
            t0_s: 0.0,
        };
        let mut sim = BatchSim::new(model(), vec![setup]);
        sim.step(100);
        let m = sim.measures()[0];
        assert!(!m.crashed);
        assert_eq!(m.steps, 100);
        for k in [0, 1, 2, 3, 4, 6, 7] {
            assert!(m.c[k].abs() < 1e-9, "measure {k} = {}", m.c[k]);
        }
        assert!((m.c[5] - p.mass_kg * crate::params::GRAVITY_M_S2).abs() < 1e-12);
    }

    #[test]
    fn measures_follow_their_definition() {
        // Recompute c by hand from a single-step rollout and compare with the accumulator.
        let setups = random_batch(3, 11);
        let h = 40;
        let mut sim = BatchSim::new(model(), setups.clone());
        sim.step(25);
        sim.reset_measures();
        let mut probe = sim.clone();
        let mut sums = [[0.0f64; 8]; 3];
        for k in 0..h {
            for (i, sum) in sums.iter_mut().enumerate() {
                // Command terms at x_k.
                let s = probe.state(i);
                let r = probe.reference(i);
                let st = StateX4::from_lanes(&[s; LANES]);
                let g = GainsX4::from_lanes(&[probe.gains(i); LANES]);
                let rr = ReferenceX4 {
                    pos: r.pos_world_m.map(splat),
                    vel: r.vel_world_m_s.map(splat),
                    acc: r.acc_world_m_s2.map(splat),
                    cos_yaw: splat(r.yaw_rad.cos()),
                    sin_yaw: splat(r.yaw_rad.sin()),
                    yaw_rate: splat(r.yaw_rate_rad_s),
                };
                let c = se3_control(probe.model(), &g, &st, &rr);
                sum[5] += c.thrust_n.to_array()[0];
                sum[6] += norm3(&c.moment_body_nm).to_array()[0];
                let _ = k;
            }
            probe.step(1);
            for (i, sum) in sums.iter_mut().enumerate() {
                let s = probe.state(i);
                let r = probe.reference(i);
                let e: [f64; 3] = std::array::from_fn(|a| s.pos_world_m[a] - r.pos_world_m[a]);
                let ev: [f64; 3] = std::array::from_fn(|a| s.vel_world_m_s[a] - r.vel_world_m_s[a]);
                for a in 0..3 {
                    sum[a] += e[a].abs();
                }
                sum[3] += ev.iter().map(|v| v * v).sum::<f64>().sqrt();
                sum[4] += s.omega_body_rad_s.iter().map(|v| v * v).sum::<f64>().sqrt();
                sum[7] = e.iter().map(|v| v * v).sum::<f64>().sqrt();
            }
        }
        sim.step(h);
        let got = sim.measures();
        for i in 0..3 {
            assert!(!got[i].crashed);
            for k in 0..8 {
                let want = if k == 7 {
                    sums[i][7]
                } else {
                    sums[i][k] / h as f64
                };
                assert!(
                    (got[i].c[k] - want).abs() <= 1e-12 * want.abs().max(1e-3),
                    "vehicle {i} measure {k}: {} vs {want}",
                    got[i].c[k]
                );
            }
        }
    }

    #[test]
    fn divergence_is_flagged_not_nan() {
        let p = VehicleParams::crazyflie();
        let far = Arc::new(AnyTrajectory::Hover(Hover {
            pos_world_m: [0.0, 0.0, 1.0],
        }));
        let mut nan_state = VehicleState::hover_at(&p, [0.0, 0.0, 1.0]);
        nan_state.pos_world_m[0] = f64::NAN;
        let setups = vec![
            // 6 m away from its reference: crashes at once.
            VehicleSetup {
                state: VehicleState::hover_at(&p, [6.0, 0.0, 1.0]),
                gains: Gains::NOMINAL,
                trajectory: far.clone(),
                t0_s: 0.0,
            },
            VehicleSetup {
                state: nan_state,
                gains: Gains::NOMINAL,
                trajectory: far.clone(),
                t0_s: 0.0,
            },
            // A healthy vehicle beside them keeps flying.
            VehicleSetup {
                state: VehicleState::hover_at(&p, [0.0, 0.0, 1.0]),
                gains: Gains::NOMINAL,
                trajectory: far,
                t0_s: 0.0,
            },
        ];
        let mut sim = BatchSim::new(model(), setups);
        sim.step(50);
        assert_eq!(
            sim.status(0),
            VehicleStatus::Crashed {
                at_step: 0,
                reason: CrashReason::PositionError
            }
        );
        assert_eq!(
            sim.status(1),
            VehicleStatus::Crashed {
                at_step: 0,
                reason: CrashReason::NonFinite
            }
        );
        assert_eq!(sim.status(2), VehicleStatus::Flying);
        // A crashed vehicle stops stepping: its state is frozen where it crashed.
        assert_eq!(sim.state(0).pos_world_m, [6.0, 0.0, 1.0]);
        let m = sim.measures();
        assert!(m[0].crashed && m[1].crashed && !m[2].crashed);
        for v in &m[..2] {
            assert!(v.c.iter().all(|c| c.is_finite()), "{v:?}");
        }
    }
}
