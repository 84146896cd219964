//! Families of airframes that a multi-airframe dataset samples (issue #16): a Crazyflie owner
//! adds a bigger battery or a deck, changes propellers or motors, or flies the Brushless; a
//! ground station may also serve a much larger vehicle. A family varies the parameters of one
//! preset ([`taco_core::airframe::PRESETS`]) within documented ranges; a sampling mixes
//! families by weight. Pure and deterministic: airframe `k` of a dataset depends only on the
//! seed and `k`.
//!
//! A payload of mass m_p is modelled as carried like the vehicle's own mass (its inertia grows
//! by the same factor, (m + m_p) / m) — a battery or deck near the centre of mass, not a
//! pendulum; the rotors' thrust and drag coefficients are unchanged by it.

use rand::Rng;
use serde::{Deserialize, Serialize};
use taco_core::FieldError;
use taco_core::airframe::{self, Airframe};

use crate::datagen::uniform;

/// One family: a preset and the ranges its parameters are drawn from (uniform in each range;
/// `scale` ranges multiply the preset's value).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AirframeFamily {
    /// The preset the family varies (a name of [`taco_core::airframe::PRESETS`]).
    pub base: String,
    /// Relative probability of the family within the sampling.
    pub weight: f64,
    /// Payload added to the preset's mass, kg.
    pub payload_kg: [f64; 2],
    /// Scale of the three inertias (after the payload's factor), one draw for all three.
    pub inertia_scale: [f64; 2],
    pub arm_scale: [f64; 2],
    /// Scale of the thrust coefficient k_eta (propellers, battery sag).
    pub k_eta_scale: [f64; 2],
    /// Scale of the yaw-moment coefficient k_m.
    pub k_m_scale: [f64; 2],
    /// Scale of all the drag and lift terms (k_d, k_z, k_h, c_D: guards, decks).
    pub drag_scale: [f64; 2],
    /// Motor time constant, s (absolute: the presets' own values span 5–72 ms).
    pub tau_m_s: [f64; 2],
    pub rotor_speed_max_scale: [f64; 2],
}

/// Which airframes a dataset's samples fly: consecutive runs of `samples_per_airframe` samples
/// share one airframe drawn from the weighted `families`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AirframeSampling {
    pub samples_per_airframe: u64,
    pub families: Vec<AirframeFamily>,
}

fn check_range(name: &str, [lo, hi]: [f64; 2], min: f64) -> Result<(), FieldError> {
    if lo.is_finite() && hi.is_finite() && lo >= min && lo <= hi {
        Ok(())
    } else {
        Err(FieldError::new(
            name,
            format!("must satisfy {min} <= lo <= hi (finite), got [{lo}, {hi}]"),
        ))
    }
}

impl AirframeFamily {
    /// A family of `base` with no variation (every draw is the preset).
    pub fn fixed(base: &str) -> Self {
        Self {
            base: base.into(),
            weight: 1.0,
            payload_kg: [0.0; 2],
            inertia_scale: [1.0; 2],
            arm_scale: [1.0; 2],
            k_eta_scale: [1.0; 2],
            k_m_scale: [1.0; 2],
            drag_scale: [1.0; 2],
            tau_m_s: {
                let t = airframe::preset(base).map_or(0.005, |a| a.tau_m_s);
                [t, t]
            },
            rotor_speed_max_scale: [1.0; 2],
        }
    }

    /// The preset this family varies; an unknown name is an error naming `base`.
    pub fn base_airframe(&self) -> Result<Airframe, FieldError> {
        airframe::preset_named(&self.base, "base")
    }

    /// Every range ordered and finite, the scales > 0, the payload ≥ 0; the error names the
    /// field.
    pub fn validate(&self) -> Result<(), FieldError> {
        self.base_airframe()?;
        if !(self.weight.is_finite() && self.weight > 0.0) {
            return Err(FieldError::new(
                "weight",
                format!("must be finite and > 0, got {}", self.weight),
            ));
        }
        check_range("payload_kg", self.payload_kg, 0.0)?;
        for (name, r) in [
            ("inertia_scale", self.inertia_scale),
            ("arm_scale", self.arm_scale),
            ("k_eta_scale", self.k_eta_scale),
            ("k_m_scale", self.k_m_scale),
            ("drag_scale", self.drag_scale),
            ("rotor_speed_max_scale", self.rotor_speed_max_scale),
            ("tau_m_s", self.tau_m_s),
        ] {
            check_range(name, r, f64::MIN_POSITIVE)?;
        }
        Ok(())
    }

    /// One airframe of the family (the ranges in field order, one draw each).
    pub fn sample(&self, rng: &mut impl Rng) -> Result<Airframe, FieldError> {
        self.compose(|r| uniform(rng, r))
    }

    /// The corners of the family's box that bound every parameter (lowest and highest of each
    /// parameter), as two airframes.
    fn extremes(&self) -> Result<[Airframe; 2], FieldError> {
        Ok([self.compose(|r| r[0])?, self.compose(|r| r[1])?])
    }

    /// The airframe with each range's value given by `pick` (called in field order: payload,
    /// inertia, arm, k_eta, k_m, drag, τ_m, rotor speed).
    fn compose(&self, mut pick: impl FnMut([f64; 2]) -> f64) -> Result<Airframe, FieldError> {
        // The payload's factor on the inertias as in `Airframe::with_payload`, written out so
        // that the product keeps the bits the datasets were generated with.
        let b = self.base_airframe()?;
        let payload = pick(self.payload_kg);
        let inertia = (b.mass_kg + payload) / b.mass_kg * pick(self.inertia_scale);
        let arm = pick(self.arm_scale);
        let k_eta = pick(self.k_eta_scale);
        let k_m = pick(self.k_m_scale);
        let drag = pick(self.drag_scale);
        let tau = pick(self.tau_m_s);
        let speed = pick(self.rotor_speed_max_scale);
        Ok(Airframe {
            mass_kg: b.mass_kg + payload,
            ixx_kg_m2: b.ixx_kg_m2 * inertia,
            iyy_kg_m2: b.iyy_kg_m2 * inertia,
            izz_kg_m2: b.izz_kg_m2 * inertia,
            arm_length_m: b.arm_length_m * arm,
            k_eta_n_s2: b.k_eta_n_s2 * k_eta,
            k_m_n_m_s2: b.k_m_n_m_s2 * k_m,
            k_d_kg: b.k_d_kg * drag,
            k_z_kg: b.k_z_kg * drag,
            k_h_kg_m: b.k_h_kg_m * drag,
            c_dx_n_s2_m2: b.c_dx_n_s2_m2 * drag,
            c_dy_n_s2_m2: b.c_dy_n_s2_m2 * drag,
            c_dz_n_s2_m2: b.c_dz_n_s2_m2 * drag,
            tau_m_s: tau,
            rotor_speed_max_rad_s: b.rotor_speed_max_rad_s * speed,
        })
    }
}

impl AirframeSampling {
    /// The documented default mixture (models/README.md, "Airframes"): the Crazyflie 2.0 with
    /// 0–15 g of payload (0–50 % of its 30 g), other propellers (k_eta ±5 %, k_m ±10 %), decks
    /// and guards (drag ×0.7–1.5) and motors from RotorPy 2's 5 ms to RotorPy 3's 72 ms; the
    /// Crazyflie Brushless with the same payloads; the Hummingbird with 0–250 g (0–50 %).
    pub fn default_mixture() -> Self {
        let family =
            |base: &str, weight: f64, payload_kg: [f64; 2], tau_m_s: [f64; 2]| AirframeFamily {
                weight,
                payload_kg,
                inertia_scale: [0.9, 1.2],
                arm_scale: [0.95, 1.05],
                k_eta_scale: [0.95, 1.05],
                k_m_scale: [0.9, 1.1],
                drag_scale: [0.7, 1.5],
                tau_m_s,
                rotor_speed_max_scale: [0.97, 1.03],
                ..AirframeFamily::fixed(base)
            };
        Self {
            samples_per_airframe: 1024,
            families: vec![
                family("crazyflie", 0.5, [0.0, 0.015], [0.005, 0.075]),
                family("crazyflie-brushless", 0.3, [0.0, 0.015], [0.03, 0.07]),
                family("hummingbird", 0.2, [0.0, 0.25], [0.005, 0.03]),
            ],
        }
    }

    /// At least one family, each valid; `samples_per_airframe` ≥ 1 and a multiple of
    /// `gains_per_state` (the samples of one state share its airframe). The error names the
    /// field (`families[1].payload_kg`).
    pub fn validate(&self, gains_per_state: u64) -> Result<(), FieldError> {
        if self.samples_per_airframe == 0
            || !self.samples_per_airframe.is_multiple_of(gains_per_state)
        {
            return Err(FieldError::new(
                "samples_per_airframe",
                format!(
                    "must be >= 1 and a multiple of gains_per_state ({gains_per_state}), got {}",
                    self.samples_per_airframe
                ),
            ));
        }
        if self.families.is_empty() {
            return Err(FieldError::new("families", "must name at least one family"));
        }
        for (i, f) in self.families.iter().enumerate() {
            f.validate()
                .map_err(|e| e.under(&format!("families[{i}]")))?;
        }
        Ok(())
    }

    /// One airframe: a family by weight, then its parameters.
    pub fn sample(&self, rng: &mut impl Rng) -> Result<Airframe, FieldError> {
        let total: f64 = self.families.iter().map(|f| f.weight).sum();
        let mut u = rng.random_range(0.0..total);
        let mut pick = &self.families[self.families.len() - 1];
        for f in &self.families {
            if u < f.weight {
                pick = f;
                break;
            }
            u -= f.weight;
        }
        pick.sample(rng)
    }

    /// Bounds holding every airframe the sampling can draw: a model trained on it states these
    /// as its admissible ranges.
    pub fn bounds(&self) -> Result<taco_core::AirframeBounds, FieldError> {
        let mut frames = Vec::new();
        for (i, f) in self.families.iter().enumerate() {
            frames.extend(
                f.extremes()
                    .map_err(|e| e.under(&format!("families[{i}]")))?,
            );
        }
        taco_core::AirframeBounds::enclosing(&frames)
            .ok_or_else(|| FieldError::new("families", "must name at least one family"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn default_mixture_draws_inside_its_bounds_and_flies() {
        let s = AirframeSampling::default_mixture();
        s.validate(1).unwrap();
        let bounds = s.bounds().unwrap();
        bounds.validate().unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut heavy = 0;
        for _ in 0..2000 {
            let a = s.sample(&mut rng).unwrap();
            bounds.check(&a).unwrap();
            let p = crate::params::VehicleParams::from_airframe(&a);
            p.validate().unwrap();
            assert_eq!(p.airframe().unwrap().mass_kg, a.mass_kg);
            // Every drawn vehicle can hover with margin (thrust-to-weight above 1.1).
            assert!(a.thrust_to_weight() > 1.1, "{a:?}");
            heavy += usize::from(a.mass_kg > 0.3);
        }
        // The Hummingbird's weight is 0.2 of the mixture.
        assert!((300..500).contains(&heavy), "{heavy}");
        // The presets themselves are inside the ranges.
        for name in ["crazyflie", "crazyflie-brushless", "hummingbird"] {
            bounds.check(&airframe::preset(name).unwrap()).unwrap();
        }
    }

    #[test]
    fn a_fixed_family_is_its_preset() {
        let f = AirframeFamily::fixed("hummingbird");
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(f.sample(&mut rng).unwrap(), airframe::HUMMINGBIRD);
    }

    #[test]
    fn bad_samplings_name_the_field() {
        let mut s = AirframeSampling::default_mixture();
        s.families[1].payload_kg = [0.02, 0.01];
        assert_eq!(s.validate(1).unwrap_err().field, "families[1].payload_kg");
        let mut s = AirframeSampling::default_mixture();
        s.families[0].base = "typhoon".into();
        assert_eq!(s.validate(1).unwrap_err().field, "families[0].base");
        let mut s = AirframeSampling::default_mixture();
        s.families[2].k_eta_scale = [0.0, 1.0];
        assert_eq!(s.validate(1).unwrap_err().field, "families[2].k_eta_scale");
        let mut s = AirframeSampling::default_mixture();
        s.samples_per_airframe = 100;
        assert_eq!(s.validate(8).unwrap_err().field, "samples_per_airframe");
        s.families.clear();
        s.samples_per_airframe = 64;
        assert_eq!(s.validate(8).unwrap_err().field, "families");
    }
}
