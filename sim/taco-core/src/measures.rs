//! The 8 performance measures c over the next H control steps (paper §IV-A): their order,
//! names and units. What they are and how they are computed is `taco_sim::measures`; the
//! predictor outputs them in this order.

/// Number of performance measures.
pub const NUM_MEASURES: usize = 8;

/// Names of the measures, in order (each ends in its unit).
pub const MEASURE_NAMES: [&str; NUM_MEASURES] = [
    "mean_abs_pos_err_x_m",
    "mean_abs_pos_err_y_m",
    "mean_abs_pos_err_z_m",
    "mean_vel_err_m_s",
    "mean_body_rate_rad_s",
    "mean_thrust_n",
    "mean_moment_nm",
    "terminal_pos_err_m",
];

/// Units of the measures, in order.
pub const MEASURE_UNITS: [&str; NUM_MEASURES] = ["m", "m", "m", "m/s", "rad/s", "N", "N*m", "m"];

/// The cost weights w of the shipped models (`default_cost_weights` of models/*.json, which a
/// test checks): position errors and the terminal error count fully, velocity error 0.1, body
/// rate 0.01, the commands nothing. The oracles score flights with the same J.
pub const DEFAULT_COST_WEIGHTS: [f64; NUM_MEASURES] = [1.0, 1.0, 1.0, 0.1, 0.01, 0.0, 0.0, 1.0];

/// The scalar cost J = wᵀc the search minimises (paper §IV-B).
pub fn cost(weights: &[f64; NUM_MEASURES], c: &[f32; NUM_MEASURES]) -> f64 {
    weights.iter().zip(c).map(|(w, c)| w * f64::from(*c)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cost_is_the_weighted_sum() {
        let w = [1.0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
        let c = [1.0, 0.5, 9.0, 9.0, 9.0, 9.0, 9.0, 3.0];
        assert_eq!(cost(&w, &c), -1.0);
    }

    #[test]
    fn names_end_in_their_units() {
        for (n, u) in MEASURE_NAMES.iter().zip(MEASURE_UNITS) {
            let suffix = match u {
                "m" => "_m",
                "m/s" => "_m_s",
                "rad/s" => "_rad_s",
                "N" => "_n",
                "N*m" => "_nm",
                other => panic!("unit {other}"),
            };
            assert!(n.ends_with(suffix), "{n} vs {u}");
        }
    }
}
