//! The 8 gains g of the geometric SE(3) controller (Lee, Leok & McClamroch 2010, in RotorPy's
//! form) that TACO tunes: their order, names and units, RotorPy's nominal values and the box
//! the predictor was trained on.

use serde::{Deserialize, Serialize};

use crate::error::FieldError;

/// Number of controller gains.
pub const NUM_GAINS: usize = 8;

/// Gain names in gain order, as the API, the model metadata and every file spell them.
pub const GAIN_NAMES: [&str; NUM_GAINS] = [
    "kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "k_r", "k_omega",
];

/// Units of the gains, in gain order (kp per unit mass, kR and kΩ multiply the inertia).
pub const GAIN_UNITS: [&str; NUM_GAINS] = [
    "1/s^2", "1/s^2", "1/s^2", "1/s", "1/s", "1/s", "1/s^2", "1/s",
];

/// The training box of the predictor, OCCAM's bounds (Sanghvi et al. 2024) and TACO's default
/// sampling box: kp, kv ∈ [0.5, 20] (x, y), [0.5, 30] (z); kR ∈ [200, 600]; kΩ ∈ [30, 60].
pub const TRAINING_GAIN_BOUNDS: GainBounds = GainBounds([
    [0.5, 20.0],
    [0.5, 20.0],
    [0.5, 30.0],
    [0.5, 20.0],
    [0.5, 20.0],
    [0.5, 30.0],
    [200.0, 600.0],
    [30.0, 60.0],
]);

/// The 8 controller gains g = [kp_x, kp_y, kp_z, kv_x, kv_y, kv_z, kR, kΩ].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Gains {
    /// Position gain per axis, 1/s² (force per unit mass per metre of error).
    pub kp: [f64; 3],
    /// Velocity gain per axis, 1/s.
    pub kv: [f64; 3],
    /// Attitude gain, 1/s² (multiplies the inertia). RotorPy's files call it `kR`.
    #[serde(alias = "kR")]
    pub k_r: f64,
    /// Body-rate gain, 1/s (multiplies the inertia). RotorPy's files call it `kOmega`.
    #[serde(alias = "kOmega")]
    pub k_omega: f64,
}

impl Gains {
    /// RotorPy's default SE3 gains (v1.x–v2.1), the paper's "Nominal".
    pub const NOMINAL: Gains = Gains {
        kp: [6.5, 6.5, 15.0],
        kv: [4.0, 4.0, 9.0],
        k_r: 544.0,
        k_omega: 46.64,
    };

    /// In gain order ([`GAIN_NAMES`]).
    pub fn to_array(&self) -> [f64; NUM_GAINS] {
        let [px, py, pz] = self.kp;
        let [vx, vy, vz] = self.kv;
        [px, py, pz, vx, vy, vz, self.k_r, self.k_omega]
    }

    /// From gain order ([`GAIN_NAMES`]).
    pub fn from_array(g: [f64; NUM_GAINS]) -> Self {
        let [px, py, pz, vx, vy, vz, k_r, k_omega] = g;
        Self {
            kp: [px, py, pz],
            kv: [vx, vy, vz],
            k_r,
            k_omega,
        }
    }

    /// All gains finite and non-negative; the error names the gain.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (name, v) in GAIN_NAMES.iter().zip(self.to_array()) {
            if !(v.is_finite() && v >= 0.0) {
                return Err(FieldError::new(
                    *name,
                    format!("must be finite and >= 0, got {v}"),
                ));
            }
        }
        Ok(())
    }
}

/// `kp_x,kp_y,kp_z,kv_x,kv_y,kv_z,k_r,k_omega`: 8 comma-separated numbers, each finite and
/// ≥ 0 (the command lines' `--gains`).
impl std::str::FromStr for Gains {
    type Err = FieldError;

    fn from_str(s: &str) -> Result<Self, FieldError> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let values: [&str; NUM_GAINS] = parts.try_into().map_err(|p: Vec<&str>| {
            FieldError::new(
                "gains",
                format!(
                    "expected {NUM_GAINS} comma-separated gains ({}), got {}",
                    GAIN_NAMES.join(","),
                    p.len()
                ),
            )
        })?;
        let mut g = [0.0; NUM_GAINS];
        for ((v, text), name) in g.iter_mut().zip(values).zip(GAIN_NAMES) {
            *v = text
                .parse()
                .map_err(|_| FieldError::new(name, format!("`{text}` is not a number")))?;
        }
        let g = Self::from_array(g);
        g.validate()?;
        Ok(g)
    }
}

impl Default for Gains {
    fn default() -> Self {
        Self::NOMINAL
    }
}

/// A box of gains, [lo, hi] per gain in gain order.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GainBounds(pub [[f64; 2]; NUM_GAINS]);

impl GainBounds {
    /// Every bound finite with lo ≤ hi; the error names `[i]`.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (i, [lo, hi]) in self.0.iter().enumerate() {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(FieldError::new(
                    format!("[{i}]"),
                    format!("need finite lo <= hi, got [{lo}, {hi}]"),
                ));
            }
        }
        Ok(())
    }

    /// hi − lo of gain `k`.
    pub fn width(&self, k: usize) -> f64 {
        self.0[k][1] - self.0[k][0]
    }

    /// Whether every gain of `g` lies inside the box.
    pub fn contains(&self, g: &[f64; NUM_GAINS]) -> bool {
        g.iter()
            .zip(&self.0)
            .all(|(v, [lo, hi])| lo <= v && v <= hi)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn array_round_trip_and_order() {
        let g = Gains::from_array([1., 2., 3., 4., 5., 6., 7., 8.]);
        assert_eq!(g.kp, [1., 2., 3.]);
        assert_eq!(g.kv, [4., 5., 6.]);
        assert_eq!((g.k_r, g.k_omega), (7., 8.));
        assert_eq!(Gains::from_array(g.to_array()), g);
    }

    #[test]
    fn validation_names_the_gain() {
        let mut g = Gains::NOMINAL;
        assert!(g.validate().is_ok());
        g.k_omega = f64::NAN;
        assert_eq!(g.validate().unwrap_err().field, "k_omega");
        g.k_omega = 1.0;
        g.kv[1] = -1.0;
        assert_eq!(g.validate().unwrap_err().field, "kv_y");
    }

    #[test]
    fn gains_parse_from_a_list() {
        let g: Gains = "1, 2,3,4,5,6,7,8".parse().unwrap();
        assert_eq!(g.to_array(), [1., 2., 3., 4., 5., 6., 7., 8.]);
        assert_eq!("1,2,3".parse::<Gains>().unwrap_err().field, "gains");
        assert_eq!("1,2,3,4,5,6,x,8".parse::<Gains>().unwrap_err().field, "k_r");
        assert_eq!(
            "1,2,3,4,5,6,7,-8".parse::<Gains>().unwrap_err().field,
            "k_omega"
        );
    }

    #[test]
    fn rotorpy_spelling_is_accepted() {
        let g: Gains =
            serde_json::from_str(r#"{"kp":[1,2,3],"kv":[4,5,6],"kR":7,"kOmega":8}"#).unwrap();
        assert_eq!(g.to_array(), [1., 2., 3., 4., 5., 6., 7., 8.]);
        let s = serde_json::to_string(&g).unwrap();
        assert!(
            s.contains("\"k_r\":7.0") && s.contains("\"k_omega\":8.0"),
            "{s}"
        );
    }

    #[test]
    fn training_box_holds_the_nominal_gains() {
        assert!(TRAINING_GAIN_BOUNDS.validate().is_ok());
        assert!(TRAINING_GAIN_BOUNDS.contains(&Gains::NOMINAL.to_array()));
        assert_eq!(
            GainBounds([[1.0, 0.0]; NUM_GAINS])
                .validate()
                .unwrap_err()
                .field,
            "[0]"
        );
    }
}
