//! The scalar cost J = wᵀc of predicted measures.

use crate::contract::NUM_OUTPUTS;

/// J = wᵀc, accumulated in f64.
pub fn cost(weights: &[f64; NUM_OUTPUTS], c: &[f32; NUM_OUTPUTS]) -> f64 {
    weights.iter().zip(c).map(|(w, c)| w * f64::from(*c)).sum()
}

/// J = wᵀc for each row of `cs`.
pub fn costs(weights: &[f64; NUM_OUTPUTS], cs: &[[f32; NUM_OUTPUTS]]) -> Vec<f64> {
    cs.iter().map(|c| cost(weights, c)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cost_is_the_dot_product() {
        let w = [1.0, 2.0, 0.0, 0.5, 0.0, 0.0, 10.0, -1.0];
        let c = [1.0f32, 1.0, 5.0, 2.0, 3.0, 4.0, 0.25, 1.5];
        assert_eq!(cost(&w, &c), 1.0 + 2.0 + 1.0 + 2.5 - 1.5);
        assert_eq!(costs(&w, &[c, [0.0; 8]]), vec![5.0, 0.0]);
    }
}
