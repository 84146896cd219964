//! The receding-horizon controller: one SQP real-time iteration per control step (Diehl,
//! Bock & Schlöder 2005; acados' `SQP_RTI` in `data_driven_mpc`) on the multiple-shooting
//! problem of [`crate::qp`], warm-started by shifting the previous solution in time.
//!
//! Each call to [`Mpc::control`] at time t:
//! 1. shifts the previous iterate (x̄, ū) to the nodes t + k·h (linear interpolation of the
//!    states, the inputs piecewise constant as the model holds them; past the old horizon the
//!    last node is held) and puts the measured state at node 0. Without a usable previous
//!    solution (first call, time going backwards or jumping past the horizon) the reference
//!    itself is the initial guess and `cold_start_iterations` SQP iterations are run instead of
//!    `sqp_iterations`;
//! 2. evaluates the references at the nodes ([`crate::reference`]) and puts every reference
//!    quaternion in the hemisphere of the iterate's quaternion at that node (q and −q are the
//!    same attitude, but the cost ‖q − q_ref‖² is not sign-invariant; `data_driven_mpc`
//!    removes such flips with `undo_quaternion_flip`);
//! 3. linearises the RK4-discretised model along (x̄, ū) and solves the QP with Clarabel;
//! 4. applies the first input ū₀ as rotor speed commands √(f/k_η), clipped to the limits.
//!
//! A failed QP (Clarabel status other than solved/almost solved, non-finite data) never
//! panics: the controller keeps the shifted previous iterate, so it applies the previous
//! solution's input for this instant (the reference thrust on a cold start), and counts it.

use std::time::Instant;

use taco_sim::dynamics::VehicleState;
use taco_sim::params::VehicleParams;
use taco_sim::traj::Trajectory;

use taco_core::FieldError;

use crate::MpcError;
use crate::config::MpcConfig;
use crate::model::{
    InputVec, NominalModel, StateVec, align_quat, normalise_quat, quat_of, state_vec,
};
use crate::qp::{NodeData, QpWorkspace};
use crate::reference::node_reference;

/// What one control step produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MpcStep {
    /// Rotor speed commands, rad/s, within the vehicle's limits.
    pub rotor_cmd_rad_s: [f64; 4],
    /// The rotor thrusts those commands ask for, N.
    pub rotor_thrust_n: [f64; 4],
    /// Wall-clock time of the whole step (shift, references, linearisation, QP), s.
    pub solve_time_s: f64,
    /// SQP iterations run (1 when warm with the default settings).
    pub sqp_iterations: u32,
    /// Clarabel interior-point iterations, summed over the SQP iterations.
    pub qp_iterations: u32,
    /// The QP failed and the previous solution's input was applied.
    pub fallback: bool,
    /// A previous solution was shifted into this step's initial guess.
    pub warm_started: bool,
}

/// The MPC of one vehicle. Holds the previous solution between calls.
#[derive(Debug, Clone)]
pub struct Mpc {
    cfg: MpcConfig,
    params: VehicleParams,
    model: NominalModel,
    qp: QpWorkspace,
    /// Iterate: states at nodes 0..=N and inputs on intervals 0..N.
    x_bar: Vec<StateVec>,
    u_bar: Vec<InputVec>,
    x_ref: Vec<StateVec>,
    u_ref: Vec<InputVec>,
    /// Time of the last solution, s (`None`: no solution to shift).
    last_t_s: Option<f64>,
    qp_failures: u64,
    steps: u64,
}

impl Mpc {
    /// Builds the controller for a vehicle (validating both arguments).
    pub fn new(params: &VehicleParams, cfg: MpcConfig) -> Result<Self, MpcError> {
        cfg.validate()?;
        params.validate().map_err(MpcError::InvalidParams)?;
        if params.rotor_speed_max_rad_s <= 0.0 {
            return Err(MpcError::InvalidParams(FieldError::new(
                "rotor_speed_max_rad_s",
                format!("must be > 0, got {}", params.rotor_speed_max_rad_s),
            )));
        }
        let mut model = NominalModel::new(params);
        if cfg.model_rotor_drag {
            model = model.with_rotor_drag(params);
        }
        let n = cfg.nodes;
        let qp = QpWorkspace::new(
            n,
            model.discrete_a_pattern(),
            cfg.q_diag(),
            cfg.terminal_cost_scale,
            cfg.r_thrust,
            model.input_min(),
            cfg.qp_max_iter,
            cfg.qp_tol,
            cfg.qp_iterative_refinement,
        );
        Ok(Self {
            params: params.clone(),
            model,
            qp,
            x_bar: vec![StateVec::zeros(); n + 1],
            u_bar: vec![InputVec::zeros(); n],
            x_ref: vec![StateVec::zeros(); n + 1],
            u_ref: vec![InputVec::zeros(); n],
            last_t_s: None,
            qp_failures: 0,
            steps: 0,
            cfg,
        })
    }

    pub fn config(&self) -> &MpcConfig {
        &self.cfg
    }

    /// The prediction model.
    pub fn model(&self) -> &NominalModel {
        &self.model
    }

    /// Control steps whose QP failed (the previous input was applied instead).
    pub fn qp_failures(&self) -> u64 {
        self.qp_failures
    }

    /// Control steps taken.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Forgets the previous solution (the next call cold-starts).
    pub fn reset(&mut self) {
        self.last_t_s = None;
    }

    /// Predicted positions at the nodes of the last solution, world frame, m.
    pub fn predicted_pos_world_m(&self) -> Vec<[f64; 3]> {
        self.x_bar.iter().map(|x| [x[0], x[1], x[2]]).collect()
    }

    /// Planned rotor thrusts on the intervals of the last solution, N.
    pub fn planned_rotor_thrust_n(&self) -> Vec<[f64; 4]> {
        let s = self.model.max_rotor_thrust_n;
        self.u_bar
            .iter()
            .map(|u| std::array::from_fn(|i| u[i] * s))
            .collect()
    }

    /// Shifts the previous iterate to the nodes t_s + k·h; false when there is none to shift.
    fn shift(&mut self, t_s: f64) -> bool {
        let Some(t_prev) = self.last_t_s else {
            return false;
        };
        let delta = t_s - t_prev;
        let h = self.cfg.node_dt_s();
        let n = self.cfg.nodes;
        if !(delta >= 0.0 && delta < self.cfg.horizon_s) {
            return false;
        }
        if delta == 0.0 {
            return true;
        }
        let old_x = self.x_bar.clone();
        let old_u = self.u_bar.clone();
        for k in 0..=n {
            let s = (delta + k as f64 * h) / h;
            let j = s.floor() as usize;
            if j >= n {
                self.x_bar[k] = old_x[n];
                if k < n {
                    self.u_bar[k] = old_u[n - 1];
                }
            } else {
                let fr = s - j as f64;
                let mut b = old_x[j + 1];
                align_quat(&mut b, &quat_of(&old_x[j]));
                let mut x = old_x[j] * (1.0 - fr) + b * fr;
                normalise_quat(&mut x);
                self.x_bar[k] = x;
                if k < n {
                    self.u_bar[k] = old_u[j];
                }
            }
        }
        true
    }

    /// One SQP-RTI step at trajectory time `t_s` from the measured `state`: returns the rotor
    /// speed commands to hold until the next call.
    pub fn control<T: Trajectory + ?Sized>(
        &mut self,
        state: &VehicleState,
        traj: &T,
        t_s: f64,
    ) -> Result<MpcStep, MpcError> {
        let t0 = Instant::now();
        if !state.is_finite() || !t_s.is_finite() {
            return Err(MpcError::NonFiniteState);
        }
        let n = self.cfg.nodes;
        let h = self.cfg.node_dt_s();
        let mut x_meas = state_vec(state);
        normalise_quat(&mut x_meas);
        let (mass, f_max, u_min) = (
            self.model.mass_kg,
            self.model.max_rotor_thrust_n,
            self.model.input_min(),
        );
        for k in 0..=n {
            let r = node_reference(
                &traj.eval(t_s + k as f64 * h),
                mass,
                f_max,
                u_min,
                self.cfg.attitude_reference,
            );
            self.x_ref[k] = r.x;
            if k < n {
                self.u_ref[k] = r.u;
            }
        }
        let warm = self.shift(t_s);
        if warm {
            align_quat(&mut x_meas, &quat_of(&self.x_bar[0]));
        } else {
            // The reference is the initial guess; its quaternions follow the measured one.
            let mut q_prev = quat_of(&x_meas);
            for k in 0..=n {
                align_quat(&mut self.x_ref[k], &q_prev);
                q_prev = quat_of(&self.x_ref[k]);
                self.x_bar[k] = self.x_ref[k];
            }
            self.u_bar.copy_from_slice(&self.u_ref);
        }
        self.x_bar[0] = x_meas;
        for k in 0..=n {
            let q = quat_of(&self.x_bar[k]);
            align_quat(&mut self.x_ref[k], &q);
        }
        let iterations = if warm {
            self.cfg.sqp_iterations
        } else {
            self.cfg.cold_start_iterations
        };
        let mut fallback = false;
        let mut qp_iterations = 0;
        let mut sqp_iterations = 0;
        let steps = self.cfg.rk4_steps_per_node;
        for _ in 0..iterations {
            let nodes: Vec<NodeData> = (0..n)
                .map(|k| {
                    let (xn, a, b) =
                        self.model
                            .rk4_with_sensitivities(&self.x_bar[k], &self.u_bar[k], h, steps);
                    NodeData {
                        a,
                        b,
                        gap: xn - self.x_bar[k + 1],
                    }
                })
                .collect();
            sqp_iterations += 1;
            match self.qp.solve(
                &self.x_bar,
                &self.u_bar,
                &self.x_ref,
                &self.u_ref,
                &x_meas,
                &nodes,
            ) {
                Ok(sol) => {
                    qp_iterations += sol.iterations;
                    for k in 0..=n {
                        self.x_bar[k] += sol.dx[k];
                        if k > 0 {
                            normalise_quat(&mut self.x_bar[k]);
                        }
                    }
                    for k in 0..n {
                        self.u_bar[k] += sol.du[k];
                        self.u_bar[k].apply(|u| *u = u.clamp(u_min, 1.0));
                    }
                    self.x_bar[0] = x_meas;
                }
                Err(_) => {
                    fallback = true;
                    break;
                }
            }
        }
        if fallback {
            self.qp_failures += 1;
        }
        self.last_t_s = Some(t_s);
        self.steps += 1;
        let u0 = self.u_bar[0];
        let p = &self.params;
        let rotor_cmd_rad_s: [f64; 4] = std::array::from_fn(|i| {
            let f = u0[i].clamp(u_min, 1.0) * f_max;
            (f / p.k_eta)
                .sqrt()
                .clamp(p.rotor_speed_min_rad_s, p.rotor_speed_max_rad_s)
        });
        let rotor_thrust_n = rotor_cmd_rad_s.map(|w| p.k_eta * w * w);
        Ok(MpcStep {
            rotor_cmd_rad_s,
            rotor_thrust_n,
            solve_time_s: t0.elapsed().as_secs_f64(),
            sqp_iterations,
            qp_iterations,
            fallback,
            warm_started: warm,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::dynamics::{Model, StateX4};
    use taco_sim::lanes::{LANES, splat};
    use taco_sim::traj::Hover;

    fn setup() -> (VehicleParams, Mpc, Hover) {
        let p = VehicleParams::crazyflie();
        let mpc = Mpc::new(&p, MpcConfig::paper()).unwrap();
        (
            p,
            mpc,
            Hover {
                pos_world_m: [0.0, 0.0, 1.0],
            },
        )
    }

    #[test]
    fn commands_and_plans_respect_the_rotor_limits() {
        // A 2 m lateral, 2 m downward step saturates the rotors: every command and every planned thrust stays within
        // [k_η Ω_min², k_η Ω_max²], and both bounds are reached.
        let (p, mut mpc, hover) = setup();
        let model = Model::new(p.clone(), 0.01, Model::DEFAULT_SUBSTEPS).unwrap();
        let mut s = StateX4::from_lanes(&[VehicleState::hover_at(&p, [2.0, 0.0, 3.0]); LANES]);
        let f_max = p.k_eta * p.rotor_speed_max_rad_s.powi(2);
        let (mut hit_max, mut hit_min) = (false, false);
        let mut lo = f64::INFINITY;
        for k in 0..150 {
            let st = mpc.control(&s.lane(0), &hover, k as f64 * 0.01).unwrap();
            assert!(!st.fallback);
            for w in st.rotor_cmd_rad_s {
                assert!(
                    w.is_finite()
                        && (p.rotor_speed_min_rad_s..=p.rotor_speed_max_rad_s).contains(&w)
                );
                hit_max |= w > p.rotor_speed_max_rad_s - 1.0;
                hit_min |= w < p.rotor_speed_min_rad_s + 1.0;
                lo = lo.min(w);
            }
            for f in mpc.planned_rotor_thrust_n().into_iter().flatten() {
                assert!((0.0..=f_max * (1.0 + 1e-12)).contains(&f), "{f}");
            }
            s = model.step(&s, &st.rotor_cmd_rad_s.map(splat));
        }
        assert!(
            hit_max && hit_min,
            "the test should saturate both bounds: {hit_max} {lo}"
        );
    }

    #[test]
    fn qp_failure_falls_back_to_the_previous_input() {
        let (p, mut mpc, hover) = setup();
        let s = VehicleState::hover_at(&p, [0.2, 0.0, 1.0]);
        let first = mpc.control(&s, &hover, 0.0).unwrap();
        assert!(!first.fallback && !first.warm_started && first.sqp_iterations == 5);
        // From now on Clarabel gets one iteration: every QP ends at MaxIterations.
        let mut cfg = mpc.cfg.clone();
        cfg.qp_max_iter = 1;
        mpc.qp = Mpc::new(&p, cfg).unwrap().qp;
        let planned = mpc.u_bar[0];
        let second = mpc.control(&s, &hover, 0.01).unwrap();
        assert!(second.fallback && second.warm_started);
        assert_eq!(mpc.qp_failures(), 1);
        // The previous solution's first input (the shifted plan's input at t = 0.01 s).
        for i in 0..4 {
            let w = (planned[i] * mpc.model.max_rotor_thrust_n / p.k_eta).sqrt();
            assert!((second.rotor_cmd_rad_s[i] - w).abs() < 1e-9);
        }
        // A cold start without any solution falls back to the reference thrust (hover).
        let mut cfg = MpcConfig::paper();
        cfg.qp_max_iter = 1;
        let mut cold = Mpc::new(&p, cfg).unwrap();
        let st = cold.control(&s, &hover, 0.0).unwrap();
        assert!(st.fallback && cold.qp_failures() == 1);
        for w in st.rotor_cmd_rad_s {
            assert!((w - p.hover_rotor_speed_rad_s()).abs() < 1e-6);
        }
    }

    #[test]
    fn quaternion_sign_does_not_matter() {
        let (p, mut a, hover) = setup();
        let mut b = a.clone();
        let n = (0.1f64 * 0.1 + 0.05 * 0.05 + 0.2 * 0.2 + 0.97 * 0.97).sqrt();
        let mut s = VehicleState::hover_at(&p, [0.3, -0.2, 1.1]);
        s.quat_xyzw = [0.1 / n, -0.05 / n, 0.2 / n, 0.97 / n];
        s.omega_body_rad_s = [0.5, -0.3, 0.2];
        let mut s_neg = s;
        s_neg.quat_xyzw = s.quat_xyzw.map(|c| -c);
        for k in 0..3 {
            let t = k as f64 * 0.01;
            let ca = a.control(&s, &hover, t).unwrap();
            let cb = b.control(&s_neg, &hover, t).unwrap();
            for i in 0..4 {
                assert!(
                    (ca.rotor_cmd_rad_s[i] - cb.rotor_cmd_rad_s[i]).abs() < 1e-3,
                    "{ca:?} vs {cb:?}"
                );
            }
        }
    }

    #[test]
    fn controller_can_move_between_threads() {
        fn send_sync<T: Send + Sync>() {}
        send_sync::<Mpc>();
    }

    #[test]
    fn warm_start_shifts_and_time_jumps_cold_start() {
        let (p, mut mpc, hover) = setup();
        let s = VehicleState::hover_at(&p, [0.2, 0.0, 1.0]);
        assert!(!mpc.control(&s, &hover, 1.0).unwrap().warm_started);
        assert!(mpc.control(&s, &hover, 1.01).unwrap().warm_started);
        // Same time again: the iterate is reused as it is.
        assert!(mpc.control(&s, &hover, 1.01).unwrap().warm_started);
        // Backwards in time or past the horizon: cold start.
        assert!(!mpc.control(&s, &hover, 0.5).unwrap().warm_started);
        assert!(!mpc.control(&s, &hover, 2.0).unwrap().warm_started);
        mpc.reset();
        assert!(!mpc.control(&s, &hover, 2.01).unwrap().warm_started);
        let mut nan = s;
        nan.omega_body_rad_s[2] = f64::INFINITY;
        assert!(matches!(
            mpc.control(&nan, &hover, 2.02),
            Err(MpcError::NonFiniteState)
        ));
        assert_eq!(mpc.steps(), 6);
    }
}
