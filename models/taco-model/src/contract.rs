//! The fixed model contract: the input and output layouts, and the constants of the dataset the
//! predictor was trained on. A model whose metadata disagrees with any of these is refused.

/// Metadata format tag.
pub const FORMAT: &str = "taco-model/1";
/// Name of the ONNX input tensor.
pub const INPUT_NAME: &str = "x";
/// Name of the ONNX output tensor.
pub const OUTPUT_NAME: &str = "c";

/// Gradient graph (`grad_onnx`): name of the cost-weight input, f32 `[batch, 8]` (the other
/// input is [`INPUT_NAME`], f32 `[batch, D]`).
pub const GRAD_WEIGHTS_NAME: &str = "w";
/// Gradient graph: name of the cost output J = Σ w·c, f32 `[batch]` (the measures are output
/// as [`OUTPUT_NAME`], f32 `[batch, 8]`).
pub const GRAD_COST_NAME: &str = "cost";
/// Gradient graph: name of the gradient output ∂J/∂x, f32 `[batch, D]`.
pub const GRAD_DX_NAME: &str = "dcost_dx";

/// Number of controller gains g.
pub const NUM_GAINS: usize = 8;
/// Observation o = [v (3, world, m/s), q (4, x y z w, world_from_body), ω (3, body, rad/s)].
pub const OBS_DIM: usize = 10;
/// Lookahead points of τ̄: τ(t + k·Δ) − x(t) for k = 0..=20.
pub const LOOKAHEAD_POINTS: usize = 21;
/// Δ between lookahead points, s.
pub const LOOKAHEAD_DT_S: f64 = 0.05;
/// Control steps H of the window the measures are taken over.
pub const HORIZON_STEPS: u32 = 100;
/// Control step, s.
pub const DT_S: f64 = 0.01;
/// Quaternion order of the observation.
pub const QUATERNION_ORDER: &str = "xyzw";
/// Number of performance measures c.
pub const NUM_OUTPUTS: usize = 8;

/// Input width of the Full model: g (8) + o (10) + τ̄ (21 × 3).
pub const FULL_INPUT_DIM: usize = NUM_GAINS + OBS_DIM + 3 * LOOKAHEAD_POINTS;
/// Input width of the No-Traj model: g (8) + o (10) + position error (3).
pub const NOTRAJ_INPUT_DIM: usize = NUM_GAINS + OBS_DIM + 3;

/// Gain names (the first 8 inputs of both models).
pub const GAIN_NAMES: [&str; NUM_GAINS] = [
    "kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "kR", "kOmega",
];

/// Observation names (inputs 8..18 of both models).
pub const OBS_NAMES: [&str; OBS_DIM] = [
    "vx_world_m_s",
    "vy_world_m_s",
    "vz_world_m_s",
    "qx",
    "qy",
    "qz",
    "qw",
    "wx_body_rad_s",
    "wy_body_rad_s",
    "wz_body_rad_s",
];

/// Input layout of the Full model.
pub const FULL_INPUT_LAYOUT: [&str; FULL_INPUT_DIM] = [
    "kp_x",
    "kp_y",
    "kp_z",
    "kv_x",
    "kv_y",
    "kv_z",
    "kR",
    "kOmega",
    "vx_world_m_s",
    "vy_world_m_s",
    "vz_world_m_s",
    "qx",
    "qy",
    "qz",
    "qw",
    "wx_body_rad_s",
    "wy_body_rad_s",
    "wz_body_rad_s",
    "tau0_x",
    "tau0_y",
    "tau0_z",
    "tau1_x",
    "tau1_y",
    "tau1_z",
    "tau2_x",
    "tau2_y",
    "tau2_z",
    "tau3_x",
    "tau3_y",
    "tau3_z",
    "tau4_x",
    "tau4_y",
    "tau4_z",
    "tau5_x",
    "tau5_y",
    "tau5_z",
    "tau6_x",
    "tau6_y",
    "tau6_z",
    "tau7_x",
    "tau7_y",
    "tau7_z",
    "tau8_x",
    "tau8_y",
    "tau8_z",
    "tau9_x",
    "tau9_y",
    "tau9_z",
    "tau10_x",
    "tau10_y",
    "tau10_z",
    "tau11_x",
    "tau11_y",
    "tau11_z",
    "tau12_x",
    "tau12_y",
    "tau12_z",
    "tau13_x",
    "tau13_y",
    "tau13_z",
    "tau14_x",
    "tau14_y",
    "tau14_z",
    "tau15_x",
    "tau15_y",
    "tau15_z",
    "tau16_x",
    "tau16_y",
    "tau16_z",
    "tau17_x",
    "tau17_y",
    "tau17_z",
    "tau18_x",
    "tau18_y",
    "tau18_z",
    "tau19_x",
    "tau19_y",
    "tau19_z",
    "tau20_x",
    "tau20_y",
    "tau20_z",
];

/// Input layout of the No-Traj model.
pub const NOTRAJ_INPUT_LAYOUT: [&str; NOTRAJ_INPUT_DIM] = [
    "kp_x",
    "kp_y",
    "kp_z",
    "kv_x",
    "kv_y",
    "kv_z",
    "kR",
    "kOmega",
    "vx_world_m_s",
    "vy_world_m_s",
    "vz_world_m_s",
    "qx",
    "qy",
    "qz",
    "qw",
    "wx_body_rad_s",
    "wy_body_rad_s",
    "wz_body_rad_s",
    "ex_world_m",
    "ey_world_m",
    "ez_world_m",
];

/// Output names (the measures of `taco_sim::measures::MEASURE_NAMES`, in order).
pub const OUTPUT_NAMES: [&str; NUM_OUTPUTS] = [
    "mean_abs_pos_err_x_m",
    "mean_abs_pos_err_y_m",
    "mean_abs_pos_err_z_m",
    "mean_vel_err_m_s",
    "mean_body_rate_rad_s",
    "mean_thrust_n",
    "mean_moment_nm",
    "terminal_pos_err_m",
];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_follow_the_naming_rule() {
        let mut full: Vec<String> = GAIN_NAMES
            .iter()
            .chain(&OBS_NAMES)
            .map(|s| s.to_string())
            .collect();
        let mut notraj = full.clone();
        for k in 0..LOOKAHEAD_POINTS {
            for a in ["x", "y", "z"] {
                full.push(format!("tau{k}_{a}"));
            }
        }
        notraj.extend(["ex_world_m", "ey_world_m", "ez_world_m"].map(String::from));
        assert_eq!(full, FULL_INPUT_LAYOUT);
        assert_eq!(notraj, NOTRAJ_INPUT_LAYOUT);
        assert_eq!(FULL_INPUT_DIM, 81);
        assert_eq!(NOTRAJ_INPUT_DIM, 21);
    }
}
