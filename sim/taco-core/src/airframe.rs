//! The airframe a vehicle flies (issue #16): the physical parameters of an X-configuration
//! quadrotor as RotorPy's parameter files give them (`quad_params`, shared/docs/rotorpy.md §3),
//! in one fixed order. A multi-airframe predictor takes them as inputs after the gains, the
//! datasets record them per sample (`airframe.npy`), a request may give them per vehicle, and
//! a model's metadata states the ranges it was trained on ([`AirframeBounds`]).
//!
//! The X layout: rotor i at `arm_length_m`·(±1/√2, ±1/√2, 0) in the order (+,+), (+,−),
//! (−,−), (−,+) with yaw directions +1, −1, +1, −1 (RotorPy's Crazyflie, Crazyflie Brushless
//! and Hummingbird files); blade flapping and a minimum rotor speed above 0 are not part of
//! the family (all three presets have them 0).

use serde::{Deserialize, Serialize};

use crate::error::FieldError;

/// Standard gravity, m/s² (RotorPy's value; the simulator's and every thrust-to-weight ratio).
pub const GRAVITY_M_S2: f64 = 9.81;

/// Number of airframe parameters.
pub const AIRFRAME_DIM: usize = 15;

/// Parameter names in order, as the model metadata, the datasets and the API spell them
/// (the unit is the suffix).
pub const AIRFRAME_NAMES: [&str; AIRFRAME_DIM] = [
    "mass_kg",
    "ixx_kg_m2",
    "iyy_kg_m2",
    "izz_kg_m2",
    "arm_length_m",
    "k_eta_n_s2",
    "k_m_n_m_s2",
    "k_d_kg",
    "k_z_kg",
    "k_h_kg_m",
    "c_dx_n_s2_m2",
    "c_dy_n_s2_m2",
    "c_dz_n_s2_m2",
    "tau_m_s",
    "rotor_speed_max_rad_s",
];

/// Which parameters must be strictly positive (the others may be 0: the drag and lift terms).
const POSITIVE: [bool; AIRFRAME_DIM] = [
    true, true, true, true, true, true, true, false, false, false, false, false, false, true, true,
];

/// One airframe's parameters; each field is named as in [`AIRFRAME_NAMES`] (name and unit).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Airframe {
    pub mass_kg: f64,
    /// Diagonal of the inertia tensor about the centre of mass, body frame.
    pub ixx_kg_m2: f64,
    pub iyy_kg_m2: f64,
    pub izz_kg_m2: f64,
    /// Distance of each rotor hub from the centre of mass.
    pub arm_length_m: f64,
    /// Thrust coefficient k_eta: T = k_eta Ω², N/(rad/s)².
    pub k_eta_n_s2: f64,
    /// Yaw-moment coefficient k_m: Q = k_m Ω², N·m/(rad/s)².
    pub k_m_n_m_s2: f64,
    /// Rotor drag in the rotor plane, kg/rad.
    pub k_d_kg: f64,
    /// Rotor drag along the rotor axis, kg/rad.
    pub k_z_kg: f64,
    /// Translational lift coefficient.
    pub k_h_kg_m: f64,
    /// Parasitic drag at the centre of mass, body axes, N/(m/s)².
    pub c_dx_n_s2_m2: f64,
    pub c_dy_n_s2_m2: f64,
    pub c_dz_n_s2_m2: f64,
    /// First-order motor time constant.
    pub tau_m_s: f64,
    pub rotor_speed_max_rad_s: f64,
}

impl Airframe {
    /// In parameter order ([`AIRFRAME_NAMES`]).
    pub fn to_array(&self) -> [f64; AIRFRAME_DIM] {
        let Self {
            mass_kg,
            ixx_kg_m2,
            iyy_kg_m2,
            izz_kg_m2,
            arm_length_m,
            k_eta_n_s2,
            k_m_n_m_s2,
            k_d_kg,
            k_z_kg,
            k_h_kg_m,
            c_dx_n_s2_m2,
            c_dy_n_s2_m2,
            c_dz_n_s2_m2,
            tau_m_s,
            rotor_speed_max_rad_s,
        } = *self;
        [
            mass_kg,
            ixx_kg_m2,
            iyy_kg_m2,
            izz_kg_m2,
            arm_length_m,
            k_eta_n_s2,
            k_m_n_m_s2,
            k_d_kg,
            k_z_kg,
            k_h_kg_m,
            c_dx_n_s2_m2,
            c_dy_n_s2_m2,
            c_dz_n_s2_m2,
            tau_m_s,
            rotor_speed_max_rad_s,
        ]
    }

    /// From parameter order ([`AIRFRAME_NAMES`]).
    pub fn from_array(a: [f64; AIRFRAME_DIM]) -> Self {
        let [
            mass_kg,
            ixx_kg_m2,
            iyy_kg_m2,
            izz_kg_m2,
            arm_length_m,
            k_eta_n_s2,
            k_m_n_m_s2,
            k_d_kg,
            k_z_kg,
            k_h_kg_m,
            c_dx_n_s2_m2,
            c_dy_n_s2_m2,
            c_dz_n_s2_m2,
            tau_m_s,
            rotor_speed_max_rad_s,
        ] = a;
        Self {
            mass_kg,
            ixx_kg_m2,
            iyy_kg_m2,
            izz_kg_m2,
            arm_length_m,
            k_eta_n_s2,
            k_m_n_m_s2,
            k_d_kg,
            k_z_kg,
            k_h_kg_m,
            c_dx_n_s2_m2,
            c_dy_n_s2_m2,
            c_dz_n_s2_m2,
            tau_m_s,
            rotor_speed_max_rad_s,
        }
    }

    /// Every parameter finite, the masses, inertias, lengths, coefficients of thrust and yaw,
    /// the time constant and the speed limit > 0, the drag and lift terms ≥ 0; the error names
    /// the parameter ([`AIRFRAME_NAMES`]).
    pub fn validate(&self) -> Result<(), FieldError> {
        for ((name, v), positive) in AIRFRAME_NAMES.iter().zip(self.to_array()).zip(POSITIVE) {
            let ok = v.is_finite() && if positive { v > 0.0 } else { v >= 0.0 };
            if !ok {
                let need = if positive { "> 0" } else { ">= 0" };
                return Err(FieldError::new(
                    *name,
                    format!("must be finite and {need}, got {v}"),
                ));
            }
        }
        Ok(())
    }

    /// The airframe carrying a payload of `payload_kg` like its own mass (a battery or deck
    /// near the centre of mass): the mass grows by it and the inertias by the same factor
    /// (m + m_p) / m; the rotors are unchanged.
    pub fn with_payload(&self, payload_kg: f64) -> Self {
        let f = (self.mass_kg + payload_kg) / self.mass_kg;
        Self {
            mass_kg: self.mass_kg + payload_kg,
            ixx_kg_m2: self.ixx_kg_m2 * f,
            iyy_kg_m2: self.iyy_kg_m2 * f,
            izz_kg_m2: self.izz_kg_m2 * f,
            ..*self
        }
    }

    /// Parses `PRESET` or `PRESET+PAYLOAD_KG` (`crazyflie+0.012`: the Crazyflie 2.0 with 12 g
    /// of payload, [`Airframe::with_payload`]); the error says what is wrong.
    pub fn parse_spec(spec: &str) -> Result<Self, FieldError> {
        let (name, payload) = match spec.split_once('+') {
            Some((n, p)) => (n, Some(p)),
            None => (spec, None),
        };
        let base = preset_named(name.trim(), "airframe")?;
        let Some(p) = payload else { return Ok(base) };
        let kg: f64 = p.trim().trim_end_matches("kg").parse().map_err(|_| {
            FieldError::new("airframe", format!("payload {p:?} is not a number of kg"))
        })?;
        if !(kg.is_finite() && kg >= 0.0) {
            return Err(FieldError::new(
                "airframe",
                format!("payload must be finite and >= 0 kg, got {kg}"),
            ));
        }
        Ok(base.with_payload(kg))
    }

    /// Ratio of the rotors' full thrust to the weight, 4 k_eta Ω_max² / (m g).
    pub fn thrust_to_weight(&self) -> f64 {
        4.0 * self.k_eta_n_s2 * self.rotor_speed_max_rad_s.powi(2) / (self.mass_kg * GRAVITY_M_S2)
    }
}

/// RotorPy's Crazyflie 2.0 (`crazyflie_params.py` of the v2.0.x releases TACO was built on,
/// τ_m = 5 ms): 30 g, 43 mm arms.
pub const CRAZYFLIE: Airframe = Airframe {
    mass_kg: 0.03,
    ixx_kg_m2: 1.43e-5,
    iyy_kg_m2: 1.43e-5,
    izz_kg_m2: 2.89e-5,
    arm_length_m: 0.043,
    k_eta_n_s2: 2.3e-8,
    k_m_n_m_s2: 7.8e-10,
    k_d_kg: 1.02506e-6,
    k_z_kg: 7.553e-7,
    k_h_kg_m: 0.0,
    c_dx_n_s2_m2: 0.0,
    c_dy_n_s2_m2: 0.0,
    c_dz_n_s2_m2: 0.0,
    tau_m_s: 0.005,
    rotor_speed_max_rad_s: 2500.0,
};

/// The airframe of a vehicle that names none: the Crazyflie 2.0 (TACO's vehicle).
pub const DEFAULT: Airframe = CRAZYFLIE;

/// The Crazyflie 2.0 with RotorPy 3.0's slower motor (τ_m = 72 ms).
pub const CRAZYFLIE_ROTORPY3: Airframe = Airframe {
    tau_m_s: 0.072,
    ..CRAZYFLIE
};

/// The Crazyflie Brushless with propeller guards (RotorPy 3.0's
/// `crazyflie_brushless_params`): 44 g, 50 ms motors, translational lift.
pub const CRAZYFLIE_BRUSHLESS: Airframe = Airframe {
    mass_kg: 0.044,
    ixx_kg_m2: 3.3e-5,
    iyy_kg_m2: 3.6e-5,
    izz_kg_m2: 5.9e-5,
    arm_length_m: 0.043,
    k_eta_n_s2: 4.052e-8,
    k_m_n_m_s2: 7.8e-10,
    k_d_kg: 5.09e-6,
    k_z_kg: 1.19e-5,
    k_h_kg_m: 1.11e-3,
    c_dx_n_s2_m2: 0.0,
    c_dy_n_s2_m2: 0.0,
    c_dz_n_s2_m2: 0.0,
    tau_m_s: 0.050,
    rotor_speed_max_rad_s: 3100.0,
};

/// The AscTec Hummingbird (RotorPy 3.0's `hummingbird_params`): 0.5 kg, 0.17 m arms,
/// translational lift and parasitic drag.
pub const HUMMINGBIRD: Airframe = Airframe {
    mass_kg: 0.5,
    ixx_kg_m2: 3.65e-3,
    iyy_kg_m2: 3.68e-3,
    izz_kg_m2: 7.03e-3,
    arm_length_m: 0.17,
    k_eta_n_s2: 5.57e-6,
    k_m_n_m_s2: 1.36e-7,
    k_d_kg: 1.19e-4,
    k_z_kg: 2.32e-4,
    k_h_kg_m: 3.39e-3,
    c_dx_n_s2_m2: 0.5e-2,
    c_dy_n_s2_m2: 0.5e-2,
    c_dz_n_s2_m2: 1e-2,
    tau_m_s: 0.005,
    rotor_speed_max_rad_s: 1500.0,
};

/// The named airframes, canonical name first: what a request, a scenario or `--preset` may
/// name ([`preset`]).
pub const PRESETS: [(&str, Airframe); 4] = [
    ("crazyflie", CRAZYFLIE),
    ("crazyflie-rotorpy3", CRAZYFLIE_ROTORPY3),
    ("crazyflie-brushless", CRAZYFLIE_BRUSHLESS),
    ("hummingbird", HUMMINGBIRD),
];

/// The airframe of a preset name (one of [`PRESETS`]; `_` and `-` are the same; `crazyflie2`
/// and `cf2` also name the Crazyflie 2.0, `cf-brushless` the Brushless).
pub fn preset(name: &str) -> Option<Airframe> {
    let canonical = match name.replace('_', "-").as_str() {
        "crazyflie2" | "cf2" => "crazyflie".to_string(),
        "cf-brushless" => "crazyflie-brushless".to_string(),
        other => other.to_string(),
    };
    PRESETS
        .iter()
        .find(|(n, _)| *n == canonical)
        .map(|(_, a)| *a)
}

/// [`preset`], or an error naming `field` that lists the known presets.
pub fn preset_named(name: &str, field: &str) -> Result<Airframe, FieldError> {
    preset(name).ok_or_else(|| {
        FieldError::new(
            field,
            format!(
                "unknown preset {name:?} (known: {})",
                PRESETS.map(|(n, _)| n).join(", ")
            ),
        )
    })
}

/// The admissible range of every airframe parameter, [lo, hi] in [`AIRFRAME_NAMES`] order: a
/// multi-airframe model's training ranges, which its metadata states and a request's airframe
/// must lie in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AirframeBounds(pub [[f64; 2]; AIRFRAME_DIM]);

impl AirframeBounds {
    /// Every bound finite with lo ≤ hi; the error names the parameter.
    pub fn validate(&self) -> Result<(), FieldError> {
        for (name, [lo, hi]) in AIRFRAME_NAMES.iter().zip(self.0) {
            if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                return Err(FieldError::new(
                    *name,
                    format!("need finite lo <= hi, got [{lo}, {hi}]"),
                ));
            }
        }
        Ok(())
    }

    /// The airframe is physical ([`Airframe::validate`]) and every parameter lies in its
    /// range; the error names the first one that does not.
    pub fn check(&self, a: &Airframe) -> Result<(), FieldError> {
        a.validate()?;
        for ((name, v), [lo, hi]) in AIRFRAME_NAMES.iter().zip(a.to_array()).zip(self.0) {
            if !(lo <= v && v <= hi) {
                return Err(FieldError::new(
                    *name,
                    format!("{v} is outside the model's range [{lo}, {hi}]"),
                ));
            }
        }
        Ok(())
    }

    /// The smallest bounds holding every airframe of `frames` (`None` for none).
    pub fn enclosing<'a>(frames: impl IntoIterator<Item = &'a Airframe>) -> Option<Self> {
        let mut out: Option<[[f64; 2]; AIRFRAME_DIM]> = None;
        for f in frames {
            let a = f.to_array();
            let b = out.get_or_insert_with(|| a.map(|v| [v, v]));
            for (r, v) in b.iter_mut().zip(a) {
                r[0] = r[0].min(v);
                r[1] = r[1].max(v);
            }
        }
        out.map(Self)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cf2() -> Airframe {
        CRAZYFLIE
    }

    #[test]
    fn presets_are_physical_and_found_by_name() {
        for (name, a) in PRESETS {
            a.validate().unwrap();
            assert_eq!(preset(name), Some(a));
            assert_eq!(preset(&name.replace('-', "_")), Some(a));
            assert!(a.thrust_to_weight() > 1.5, "{name}");
        }
        assert_eq!(preset("cf2"), Some(CRAZYFLIE));
        assert_eq!(preset("cf_brushless"), Some(CRAZYFLIE_BRUSHLESS));
        assert_eq!(preset("typhoon"), None);
    }

    #[test]
    fn array_round_trip_and_names() {
        let a = cf2();
        assert_eq!(Airframe::from_array(a.to_array()), a);
        assert_eq!(a.to_array()[4], 0.043);
        assert_eq!(AIRFRAME_NAMES[13], "tau_m_s");
        assert!((a.thrust_to_weight() - 1.954).abs() < 1e-3);
    }

    #[test]
    fn validate_names_the_parameter() {
        let mut a = cf2();
        a.validate().unwrap();
        a.k_h_kg_m = -1.0;
        assert_eq!(a.validate().unwrap_err().field, "k_h_kg_m");
        let mut a = cf2();
        a.izz_kg_m2 = f64::NAN;
        assert_eq!(a.validate().unwrap_err().field, "izz_kg_m2");
        let mut a = cf2();
        a.k_d_kg = 0.0; // drag may be off
        a.validate().unwrap();
        a.tau_m_s = 0.0;
        assert_eq!(a.validate().unwrap_err().field, "tau_m_s");
    }

    #[test]
    fn payloads_and_specs() {
        let a = CRAZYFLIE.with_payload(0.012);
        assert!((a.mass_kg - 0.042).abs() < 1e-15);
        assert!((a.ixx_kg_m2 - 1.43e-5 * 1.4).abs() < 1e-18);
        assert_eq!(a.k_eta_n_s2, CRAZYFLIE.k_eta_n_s2);
        assert_eq!(Airframe::parse_spec("crazyflie+0.012").unwrap(), a);
        assert_eq!(Airframe::parse_spec("crazyflie + 0.012kg").unwrap(), a);
        assert_eq!(Airframe::parse_spec("hummingbird").unwrap(), HUMMINGBIRD);
        for bad in ["typhoon", "crazyflie+x", "crazyflie+-0.01", "crazyflie+inf"] {
            assert_eq!(
                Airframe::parse_spec(bad).unwrap_err().field,
                "airframe",
                "{bad}"
            );
        }
    }

    #[test]
    fn bounds_check_and_enclose() {
        let a = cf2();
        let mut heavy = a;
        heavy.mass_kg = 0.045;
        let b = AirframeBounds::enclosing([&a, &heavy]).unwrap();
        b.validate().unwrap();
        assert_eq!(b.0[0], [0.03, 0.045]);
        assert_eq!(b.0[1], [1.43e-5, 1.43e-5]);
        b.check(&a).unwrap();
        b.check(&heavy).unwrap();
        let mut over = a;
        over.mass_kg = 0.05;
        let e = b.check(&over).unwrap_err();
        assert_eq!(e.field, "mass_kg");
        assert!(e.msg.contains("outside"), "{e}");
        let mut bad = b;
        bad.0[5] = [1.0, 0.0];
        assert_eq!(bad.validate().unwrap_err().field, "k_eta_n_s2");
        assert!(AirframeBounds::enclosing(std::iter::empty()).is_none());
    }
}
