//! MPC settings. The defaults are `data_driven_mpc`'s simplified-simulator experiment
//! (`shared/docs/peers.md` §1.7; Torrente et al. 2021 §VI): horizon T = 1 s with N = 10
//! shooting nodes, Q = diag(10 ×3 position, 0.1 ×3 attitude, 0.05 ×3 velocity, 0.05 ×3 body
//! rate), R = 0.1 per (normalised) rotor thrust, no terminal cost for trajectory tracking, one
//! SQP iteration per control step (real-time iteration).

use taco_core::FieldError;

use crate::MpcError;
use crate::reference::AttitudeReference;

/// Everything that defines the controller apart from the vehicle.
#[derive(Debug, Clone, PartialEq)]
pub struct MpcConfig {
    /// Prediction horizon, s.
    pub horizon_s: f64,
    /// Shooting intervals N over the horizon (node spacing horizon_s / nodes).
    pub nodes: usize,
    /// State weights on position (world x, y, z), per m².
    pub q_pos: [f64; 3],
    /// State weights on the quaternion's vector part (x, y, z). The scalar part gets their mean,
    /// as `data_driven_mpc` expands the 3 attitude weights to 4 quaternion entries.
    pub q_att: [f64; 3],
    /// State weights on velocity (world), per (m/s)².
    pub q_vel: [f64; 3],
    /// State weights on body rates, per (rad/s)².
    pub q_rate: [f64; 3],
    /// Input weights on the rotor thrusts normalised by the maximum rotor thrust (u ∈ [0, 1]).
    pub r_thrust: [f64; 4],
    /// Multiplies Q at the last node (0: no terminal cost, `data_driven_mpc`'s tracking mode).
    pub terminal_cost_scale: f64,
    /// RK4 steps per shooting interval (1 = acados' ERK default).
    pub rk4_steps_per_node: u32,
    /// SQP iterations per control step once warm (1 = real-time iteration).
    pub sqp_iterations: u32,
    /// SQP iterations on the first call (or after a reset), when there is no previous solution
    /// to shift.
    pub cold_start_iterations: u32,
    /// Clarabel's iteration limit per QP.
    pub qp_max_iter: u32,
    /// Clarabel's gap and feasibility tolerances (absolute = relative).
    pub qp_tol: f64,
    /// Clarabel's iterative refinement of the KKT solves. Off by default: with tolerance 1e-6
    /// the closed-loop errors agree with it on to 4 digits and the steps are ~35% faster.
    pub qp_iterative_refinement: bool,
    /// Attitude/body-rate reference construction.
    pub attitude_reference: AttitudeReference,
    /// Add the simulator's rotor drag, linearised at hover speed, to the prediction model
    /// (off: `data_driven_mpc`'s nominal model without its learned drag correction).
    pub model_rotor_drag: bool,
}

impl Default for MpcConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl MpcConfig {
    /// The baseline of the paper's Table II (data_driven_mpc defaults).
    pub fn paper() -> Self {
        Self {
            horizon_s: 1.0,
            nodes: 10,
            q_pos: [10.0; 3],
            q_att: [0.1; 3],
            q_vel: [0.05; 3],
            q_rate: [0.05; 3],
            r_thrust: [0.1; 4],
            terminal_cost_scale: 0.0,
            rk4_steps_per_node: 1,
            sqp_iterations: 1,
            cold_start_iterations: 5,
            qp_max_iter: 100,
            qp_tol: 1e-6,
            qp_iterative_refinement: false,
            attitude_reference: AttitudeReference::Flatness,
            model_rotor_drag: false,
        }
    }

    /// Node spacing, s.
    pub fn node_dt_s(&self) -> f64 {
        self.horizon_s / self.nodes as f64
    }

    /// Diagonal of the 13-state weight, in model-state order (p, q xyzw, v, ω).
    pub fn q_diag(&self) -> [f64; 13] {
        let qa = &self.q_att;
        let qw = (qa[0] + qa[1] + qa[2]) / 3.0;
        let mut d = [0.0; 13];
        d[0..3].copy_from_slice(&self.q_pos);
        d[3..6].copy_from_slice(qa);
        d[6] = qw;
        d[7..10].copy_from_slice(&self.q_vel);
        d[10..13].copy_from_slice(&self.q_rate);
        d
    }

    /// Rejects settings the controller cannot run with, naming the field.
    pub fn validate(&self) -> Result<(), MpcError> {
        let bad =
            |field: &str, why: String| Err(MpcError::InvalidConfig(FieldError::new(field, why)));
        if !(self.horizon_s.is_finite() && self.horizon_s > 0.0) {
            return bad(
                "horizon_s",
                format!("must be finite and > 0, got {}", self.horizon_s),
            );
        }
        if self.nodes == 0 || self.nodes > 200 {
            return bad("nodes", format!("must be in 1..=200, got {}", self.nodes));
        }
        for (field, w) in [
            ("q_pos", &self.q_pos[..]),
            ("q_att", &self.q_att[..]),
            ("q_vel", &self.q_vel[..]),
            ("q_rate", &self.q_rate[..]),
        ] {
            if let Some(v) = w.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
                return bad(field, format!("weights must be finite and >= 0, got {v}"));
            }
        }
        if let Some(v) = self.r_thrust.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
            return bad(
                "r_thrust",
                format!(
                    "input weights must be finite and > 0 (the QP must be strictly convex in u), got {v}"
                ),
            );
        }
        if !(self.terminal_cost_scale.is_finite() && self.terminal_cost_scale >= 0.0) {
            return bad(
                "terminal_cost_scale",
                format!("must be finite and >= 0, got {}", self.terminal_cost_scale),
            );
        }
        if self.rk4_steps_per_node == 0 {
            return bad("rk4_steps_per_node", "must be >= 1".into());
        }
        if self.sqp_iterations == 0 {
            return bad("sqp_iterations", "must be >= 1".into());
        }
        if self.cold_start_iterations == 0 {
            return bad("cold_start_iterations", "must be >= 1".into());
        }
        if self.qp_max_iter == 0 {
            return bad("qp_max_iter", "must be >= 1".into());
        }
        if !(self.qp_tol.is_finite() && self.qp_tol > 0.0 && self.qp_tol < 1.0) {
            return bad(
                "qp_tol",
                format!("must be finite and in (0, 1), got {}", self.qp_tol),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_defaults_are_valid_and_expand_the_attitude_weight() {
        let c = MpcConfig::paper();
        c.validate().unwrap();
        assert_eq!(c.node_dt_s(), 0.1);
        let d = c.q_diag();
        assert_eq!(&d[..3], &[10.0; 3]);
        assert!((d[6] - 0.1).abs() < 1e-15);
        assert_eq!(&d[10..], &[0.05; 3]);
    }

    #[test]
    fn bad_configs_are_rejected_with_the_field_name() {
        type Edit = fn(&mut MpcConfig);
        let cases: Vec<(&str, Edit)> = vec![
            ("horizon_s", |c| c.horizon_s = 0.0),
            ("horizon_s", |c| c.horizon_s = f64::NAN),
            ("nodes", |c| c.nodes = 0),
            ("q_pos", |c| c.q_pos[1] = -1.0),
            ("q_att", |c| c.q_att[0] = f64::INFINITY),
            ("q_rate", |c| c.q_rate[2] = f64::NAN),
            ("r_thrust", |c| c.r_thrust[3] = 0.0),
            ("terminal_cost_scale", |c| c.terminal_cost_scale = -0.5),
            ("rk4_steps_per_node", |c| c.rk4_steps_per_node = 0),
            ("sqp_iterations", |c| c.sqp_iterations = 0),
            ("cold_start_iterations", |c| c.cold_start_iterations = 0),
            ("qp_max_iter", |c| c.qp_max_iter = 0),
            ("qp_tol", |c| c.qp_tol = 0.0),
        ];
        for (field, edit) in cases {
            let mut c = MpcConfig::paper();
            edit(&mut c);
            match c.validate() {
                Err(MpcError::InvalidConfig(e)) => assert_eq!(e.field, field, "{e}"),
                other => panic!("{field}: expected InvalidConfig, got {other:?}"),
            }
        }
    }
}
