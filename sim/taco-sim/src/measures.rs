//! The TACO performance measures c ∈ ℝ⁸ over a horizon of H control steps (paper §IV-A):
//! what the learned predictor F̂(g, o, τ̄) is trained to output.
//!
//! Exact definition, for a window that starts at step n (state x_n, reference r(t_n)) and runs
//! H steps of dt:
//!
//! | index | name | definition |
//! |---|---|---|
//! | 0–2 | `mean_abs_pos_err_{x,y,z}_m` | (1/H) Σ_{k=n+1}^{n+H} \|x_k − r(t_k)\| per axis |
//! | 3 | `mean_vel_err_m_s` | (1/H) Σ_{k=n+1}^{n+H} ‖v_k − ṙ(t_k)‖ |
//! | 4 | `mean_body_rate_rad_s` | (1/H) Σ_{k=n+1}^{n+H} ‖ω_k‖ |
//! | 5 | `mean_thrust_n` | (1/H) Σ_{k=n}^{n+H−1} u1_k, the commanded collective thrust |
//! | 6 | `mean_moment_nm` | (1/H) Σ_{k=n}^{n+H−1} ‖u2_k‖, the commanded body moment |
//! | 7 | `terminal_pos_err_m` | ‖x_{n+H} − r(t_{n+H})‖ |
//!
//! State terms use the H states the window produces (not the initial one, which no gain
//! affects); command terms use the H commands applied. A vehicle that crashes inside the window
//! (position error > 5 m or a non-finite state) has its means taken over the steps before the
//! crash, a terminal error of at least 5 m (exactly 5 m where its state is non-finite), and is
//! flagged `crashed`: no measure is ever NaN.

use taco_core::NUM_MEASURES;

use crate::lanes::{V, norm3, splat};

/// Measures of one vehicle over a window.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerfMeasures {
    pub c: [f64; NUM_MEASURES],
    /// Steps of the window actually flown (H unless the vehicle crashed).
    pub steps: u32,
    pub crashed: bool,
}

/// Running sums of [`LANES`](crate::lanes::LANES) vehicles.
#[derive(Debug, Clone, Copy)]
pub(crate) struct MeasureAccX4 {
    abs_pos_err: [V; 3],
    vel_err: V,
    body_rate: V,
    thrust: V,
    moment: V,
    n_state: V,
    n_cmd: V,
}

impl Default for MeasureAccX4 {
    fn default() -> Self {
        let z = splat(0.0);
        Self {
            abs_pos_err: [z; 3],
            vel_err: z,
            body_rate: z,
            thrust: z,
            moment: z,
            n_state: z,
            n_cmd: z,
        }
    }
}

impl MeasureAccX4 {
    /// Adds the state terms of lanes in `live`.
    #[inline(always)]
    pub fn add_state(&mut self, live: V, pos_err: &[V; 3], vel_err: &[V; 3], omega: &[V; 3]) {
        let z = splat(0.0);
        for (sum, e) in self.abs_pos_err.iter_mut().zip(pos_err) {
            *sum += live.select(e.abs(), z);
        }
        self.vel_err += live.select(norm3(vel_err), z);
        self.body_rate += live.select(norm3(omega), z);
        self.n_state += live.select(splat(1.0), z);
    }

    /// Adds the command terms of lanes in `live`.
    #[inline(always)]
    pub fn add_command(&mut self, live: V, thrust: V, moment: &[V; 3]) {
        let z = splat(0.0);
        self.thrust += live.select(thrust, z);
        self.moment += live.select(norm3(moment), z);
        self.n_cmd += live.select(splat(1.0), z);
    }

    /// Means of lane `l` plus the terminal error. Lanes with no samples give zeros.
    pub fn lane(&self, l: usize, terminal_pos_err_m: f64, crashed: bool) -> PerfMeasures {
        let a = |v: V| v.to_array()[l];
        let ns = a(self.n_state).max(1.0);
        let nc = a(self.n_cmd).max(1.0);
        PerfMeasures {
            c: [
                a(self.abs_pos_err[0]) / ns,
                a(self.abs_pos_err[1]) / ns,
                a(self.abs_pos_err[2]) / ns,
                a(self.vel_err) / ns,
                a(self.body_rate) / ns,
                a(self.thrust) / nc,
                a(self.moment) / nc,
                terminal_pos_err_m,
            ],
            steps: a(self.n_cmd) as u32,
            crashed,
        }
    }
}
