//! Vehicle parameters (RotorPy's `crazyflie_params.py`, see `shared/docs/rotorpy.md` §3) and
//! the thrust/moment ↔ rotor-thrust allocation. Parameters are plain data, kept apart from the
//! state and from the stepping functions.

use nalgebra::{Matrix4, Vector4};
use serde::{Deserialize, Serialize};
use taco_core::FieldError;
use taco_core::airframe::{self, Airframe};

pub use taco_core::airframe::GRAVITY_M_S2;

/// Physical parameters of a quadrotor with four rotors whose axes are the body +z axis.
///
/// Inertia is diagonal (the Crazyflie's products of inertia are zero).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VehicleParams {
    pub mass_kg: f64,
    /// Diagonal of the inertia tensor about the centre of mass, body frame, kg·m².
    pub inertia_body_kg_m2: [f64; 3],
    /// Rotor hub positions relative to the centre of mass, body frame, m (z must be 0).
    pub rotor_pos_body_m: [[f64; 3]; 4],
    /// Sign of each rotor's yaw reaction moment (+1 / −1).
    pub rotor_dir: [f64; 4],
    /// Thrust coefficient: T = k_eta Ω², N/(rad/s)².
    pub k_eta: f64,
    /// Yaw-moment coefficient: Q = k_m Ω², N·m/(rad/s)².
    pub k_m: f64,
    /// Rotor drag ("H force") coefficient in the rotor plane, kg/rad.
    pub k_d: f64,
    /// Rotor drag (induced inflow) coefficient along the rotor axis, kg/rad.
    pub k_z: f64,
    /// Translational lift coefficient (0 for the Crazyflie 2.0).
    pub k_h: f64,
    /// Blade-flapping moment coefficient (0 for the Crazyflie 2.0).
    pub k_flap: f64,
    /// Parasitic drag coefficients at the centre of mass, body axes, N/(m/s)².
    pub c_d_body: [f64; 3],
    /// First-order motor time constant, s.
    pub tau_m_s: f64,
    pub rotor_speed_min_rad_s: f64,
    pub rotor_speed_max_rad_s: f64,
    /// Rotor drag and friends on (RotorPy's `aero = True`).
    pub aero: bool,
}

impl VehicleParams {
    /// Crazyflie 2.0 as in RotorPy v2.0.x, the release TACO was built on (τ_m = 5 ms).
    pub fn crazyflie() -> Self {
        Self::from_airframe(&airframe::CRAZYFLIE)
    }

    /// Crazyflie 2.0 with RotorPy 3.0's slower motor (τ_m = 72 ms).
    pub fn crazyflie_rotorpy3() -> Self {
        Self::from_airframe(&airframe::CRAZYFLIE_ROTORPY3)
    }

    /// Crazyflie Brushless with propeller guards (RotorPy 3.0; golden trace in
    /// `shared/reference/rotorpy-airframes/`): 44 g, 50 ms motors.
    pub fn crazyflie_brushless() -> Self {
        Self::from_airframe(&airframe::CRAZYFLIE_BRUSHLESS)
    }

    /// AscTec Hummingbird (RotorPy 3.0; golden trace in `shared/reference/rotorpy-airframes/`):
    /// 0.5 kg, 0.17 m arms, translational lift and parasitic drag.
    pub fn hummingbird() -> Self {
        Self::from_airframe(&airframe::HUMMINGBIRD)
    }

    /// Looks a preset up by name (one of [`taco_core::airframe::PRESETS`]).
    pub fn preset(name: &str) -> Option<Self> {
        airframe::preset(name).map(|a| Self::from_airframe(&a))
    }

    /// [`Self::preset`], or an error naming `field` that lists the known presets
    /// ([`taco_core::airframe::preset_named`]).
    pub fn preset_named(name: &str, field: &str) -> Result<Self, FieldError> {
        airframe::preset_named(name, field).map(|a| Self::from_airframe(&a))
    }

    /// The X quadrotor of an airframe (the layout of [`taco_core::airframe`]: rotors on the
    /// diagonals, yaw directions +1, −1, +1, −1), aerodynamics on, no blade flapping, rotor
    /// speeds from 0.
    pub fn from_airframe(a: &Airframe) -> Self {
        let d = a.arm_length_m / std::f64::consts::SQRT_2;
        Self {
            mass_kg: a.mass_kg,
            inertia_body_kg_m2: [a.ixx_kg_m2, a.iyy_kg_m2, a.izz_kg_m2],
            rotor_pos_body_m: [[d, d, 0.0], [d, -d, 0.0], [-d, -d, 0.0], [-d, d, 0.0]],
            rotor_dir: [1.0, -1.0, 1.0, -1.0],
            k_eta: a.k_eta_n_s2,
            k_m: a.k_m_n_m_s2,
            k_d: a.k_d_kg,
            k_z: a.k_z_kg,
            k_h: a.k_h_kg_m,
            k_flap: 0.0,
            c_d_body: [a.c_dx_n_s2_m2, a.c_dy_n_s2_m2, a.c_dz_n_s2_m2],
            tau_m_s: a.tau_m_s,
            rotor_speed_min_rad_s: 0.0,
            rotor_speed_max_rad_s: a.rotor_speed_max_rad_s,
            aero: true,
        }
    }

    /// The airframe parameters of this vehicle, `None` if it is not of the airframe family
    /// (another rotor layout or directions, blade flapping, a minimum rotor speed, aerodynamics
    /// off).
    pub fn airframe(&self) -> Option<Airframe> {
        let [x, y, _] = self.rotor_pos_body_m[0];
        let arm = x.hypot(y);
        let a = Airframe {
            mass_kg: self.mass_kg,
            ixx_kg_m2: self.inertia_body_kg_m2[0],
            iyy_kg_m2: self.inertia_body_kg_m2[1],
            izz_kg_m2: self.inertia_body_kg_m2[2],
            arm_length_m: arm,
            k_eta_n_s2: self.k_eta,
            k_m_n_m_s2: self.k_m,
            k_d_kg: self.k_d,
            k_z_kg: self.k_z,
            k_h_kg_m: self.k_h,
            c_dx_n_s2_m2: self.c_d_body[0],
            c_dy_n_s2_m2: self.c_d_body[1],
            c_dz_n_s2_m2: self.c_d_body[2],
            tau_m_s: self.tau_m_s,
            rotor_speed_max_rad_s: self.rotor_speed_max_rad_s,
        };
        let x_layout = Self::from_airframe(&a);
        let same_layout = self
            .rotor_pos_body_m
            .iter()
            .flatten()
            .zip(x_layout.rotor_pos_body_m.iter().flatten())
            .all(|(u, v)| (u - v).abs() <= 1e-12 * arm);
        (same_layout
            && self.rotor_dir == x_layout.rotor_dir
            && self.k_flap == 0.0
            && self.rotor_speed_min_rad_s == 0.0
            && self.aero)
            .then_some(a)
    }

    /// Rotor speed at which the four rotors carry the weight, rad/s (1788.55 for the CF 2.0).
    pub fn hover_rotor_speed_rad_s(&self) -> f64 {
        (self.mass_kg * GRAVITY_M_S2 / (4.0 * self.k_eta)).sqrt()
    }

    /// Checks that the parameters describe a physical vehicle; the error names the first
    /// offending field (`mass_kg`, `inertia_body_kg_m2[1]`, `tau_m_s`, ...).
    pub fn validate(&self) -> Result<(), FieldError> {
        let pos = |name: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(FieldError::new(
                    name,
                    format!("must be finite and > 0, got {v}"),
                ))
            }
        };
        let nonneg = |name: &str, v: f64| {
            if v.is_finite() && v >= 0.0 {
                Ok(())
            } else {
                Err(FieldError::new(
                    name,
                    format!("must be finite and >= 0, got {v}"),
                ))
            }
        };
        pos("mass_kg", self.mass_kg)?;
        for (i, j) in self.inertia_body_kg_m2.iter().enumerate() {
            pos(&format!("inertia_body_kg_m2[{i}]"), *j)?;
        }
        pos("k_eta", self.k_eta)?;
        pos("tau_m_s", self.tau_m_s)?;
        for (name, v) in [
            ("k_m", self.k_m),
            ("k_d", self.k_d),
            ("k_z", self.k_z),
            ("k_h", self.k_h),
            ("k_flap", self.k_flap),
        ] {
            nonneg(name, v)?;
        }
        nonneg("rotor_speed_min_rad_s", self.rotor_speed_min_rad_s)?;
        if !(self.rotor_speed_max_rad_s.is_finite()
            && self.rotor_speed_max_rad_s > self.rotor_speed_min_rad_s)
        {
            return Err(FieldError::new(
                "rotor_speed_max_rad_s",
                format!(
                    "must be finite and above the minimum ({}), got {}",
                    self.rotor_speed_min_rad_s, self.rotor_speed_max_rad_s
                ),
            ));
        }
        for (i, r) in self.rotor_pos_body_m.iter().enumerate() {
            if r.iter().any(|v| !v.is_finite()) {
                return Err(FieldError::new(
                    format!("rotor_pos_body_m[{i}]"),
                    format!("must be finite, got {r:?}"),
                ));
            }
        }
        for (i, r) in self.rotor_pos_body_m.iter().enumerate() {
            if r[2] != 0.0 {
                return Err(FieldError::new(
                    format!("rotor_pos_body_m[{i}]"),
                    format!(
                        "rotor hubs must lie in the body x-y plane (z = 0), got z = {}",
                        r[2]
                    ),
                ));
            }
        }
        if self.thrust_moment_to_rotor_thrust().is_none() {
            return Err(FieldError::new(
                "rotor_pos_body_m",
                "rotor layout gives a singular allocation matrix",
            ));
        }
        Ok(())
    }

    /// The 4×4 matrix mapping rotor thrusts f to (T, Mx, My, Mz): rows
    /// `[1; y_i; −x_i; s_i k_m/k_eta]` (RotorPy's `f_to_TM`).
    pub fn rotor_thrust_to_thrust_moment(&self) -> Matrix4<f64> {
        let k = self.k_m / self.k_eta;
        let mut m = Matrix4::zeros();
        for i in 0..4 {
            let [x, y, _] = self.rotor_pos_body_m[i];
            m[(0, i)] = 1.0;
            m[(1, i)] = y;
            m[(2, i)] = -x;
            m[(3, i)] = self.rotor_dir[i] * k;
        }
        m
    }

    /// Inverse allocation (RotorPy's `TM_to_f`), `None` if the layout is singular.
    pub fn thrust_moment_to_rotor_thrust(&self) -> Option<Matrix4<f64>> {
        self.rotor_thrust_to_thrust_moment().try_inverse()
    }

    /// Collective thrust (N) and body moments (N·m) produced by rotor speeds at zero airspeed.
    pub fn thrust_moment_from_rotor_speeds(&self, rotor_rad_s: [f64; 4]) -> (f64, [f64; 3]) {
        let f = Vector4::from_fn(|i, _| self.k_eta * rotor_rad_s[i] * rotor_rad_s[i]);
        let tm = self.rotor_thrust_to_thrust_moment() * f;
        (tm[0], [tm[1], tm[2], tm[3]])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crazyflie_hover_speed_matches_rotorpy() {
        let p = VehicleParams::crazyflie();
        assert!((p.hover_rotor_speed_rad_s() - 1788.55).abs() < 0.01);
        p.validate().unwrap();
    }

    #[test]
    fn airframes_round_trip_and_the_crazyflie_is_unchanged() {
        // The Crazyflie 2.0 exactly as it was written out before the airframe family (its
        // golden traces and every dataset depend on these bits).
        let a = 0.043 / std::f64::consts::SQRT_2;
        let cf = VehicleParams::crazyflie();
        assert_eq!(
            cf.rotor_pos_body_m,
            [[a, a, 0.0], [a, -a, 0.0], [-a, -a, 0.0], [-a, a, 0.0]]
        );
        assert_eq!(cf.inertia_body_kg_m2, [1.43e-5, 1.43e-5, 2.89e-5]);
        assert_eq!(
            (cf.k_eta, cf.k_d, cf.k_z, cf.tau_m_s),
            (2.3e-8, 1.02506e-6, 7.553e-7, 0.005)
        );
        for (name, _) in airframe::PRESETS {
            let p = VehicleParams::preset(name).unwrap();
            let back = VehicleParams::from_airframe(&p.airframe().unwrap());
            assert_eq!(back.rotor_dir, p.rotor_dir);
            for (u, v) in back
                .rotor_pos_body_m
                .iter()
                .flatten()
                .zip(p.rotor_pos_body_m.iter().flatten())
            {
                assert!((u - v).abs() < 1e-15, "{name}");
            }
        }
        let mut odd = VehicleParams::crazyflie();
        odd.rotor_dir = [1.0, 1.0, -1.0, -1.0];
        assert!(odd.airframe().is_none());
        let mut plus = VehicleParams::crazyflie();
        plus.rotor_pos_body_m = [
            [0.043, 0.0, 0.0],
            [0.0, -0.043, 0.0],
            [-0.043, 0.0, 0.0],
            [0.0, 0.043, 0.0],
        ];
        assert!(plus.airframe().is_none());
    }

    #[test]
    fn every_preset_hovers_within_its_rotor_limits() {
        // Hover rotor speeds from T = 4 k_eta Ω² = m g: RotorPy's hummingbird hovers at
        // 469.2 rad/s (the golden scenario's initial rotor speeds).
        for (name, _) in airframe::PRESETS {
            let p = VehicleParams::preset(name).unwrap();
            p.validate().unwrap();
            let w = p.hover_rotor_speed_rad_s();
            assert!(w < 0.8 * p.rotor_speed_max_rad_s, "{name}: hover at {w}");
            let (t, m) = p.thrust_moment_from_rotor_speeds([w; 4]);
            assert!(
                (t - p.mass_kg * GRAVITY_M_S2).abs() < 1e-12 * t.max(1.0),
                "{name}"
            );
            assert!(m.iter().all(|v| v.abs() < 1e-15), "{name}: {m:?}");
        }
        let hb = VehicleParams::hummingbird().hover_rotor_speed_rad_s();
        assert!((hb - 469.2).abs() < 0.1, "{hb}");
        assert_eq!(
            VehicleParams::preset("crazyflie_brushless"),
            VehicleParams::preset("crazyflie-brushless")
        );
        assert!(VehicleParams::preset("typhoon").is_none());
    }

    #[test]
    fn allocation_matches_rotorpy_doc() {
        // shared/docs/rotorpy.md §3: f_i = 0.25 T + a_i 8.2221719 Mx + b_i 8.2221719 My + c_i 7.3717949 Mz
        let inv = VehicleParams::crazyflie()
            .thrust_moment_to_rotor_thrust()
            .unwrap();
        let signs = [
            [1.0, -1.0, 1.0],
            [-1.0, -1.0, -1.0],
            [-1.0, 1.0, 1.0],
            [1.0, 1.0, -1.0],
        ];
        for (i, s) in signs.iter().enumerate() {
            assert!((inv[(i, 0)] - 0.25).abs() < 1e-12);
            assert!((inv[(i, 1)] - s[0] * 8.2221719).abs() < 1e-6);
            assert!((inv[(i, 2)] - s[1] * 8.2221719).abs() < 1e-6);
            assert!((inv[(i, 3)] - s[2] * 7.3717949).abs() < 1e-6);
        }
    }

    #[test]
    fn validate_rejects_bad_values() {
        type Edit = fn(&mut VehicleParams);
        let cases: [(&str, Edit); 9] = [
            ("mass_kg", |p| p.mass_kg = f64::NAN),
            ("tau_m_s", |p| p.tau_m_s = 0.0),
            ("inertia_body_kg_m2[1]", |p| p.inertia_body_kg_m2[1] = -1.0),
            ("k_eta", |p| p.k_eta = f64::INFINITY),
            ("k_d", |p| p.k_d = -1e-9),
            ("rotor_speed_min_rad_s", |p| p.rotor_speed_min_rad_s = -1.0),
            ("rotor_speed_max_rad_s", |p| p.rotor_speed_max_rad_s = 0.0),
            ("rotor_pos_body_m[2]", |p| p.rotor_pos_body_m[2][2] = 0.01),
            ("rotor_pos_body_m", |p| {
                p.rotor_pos_body_m = [[0.03, 0.0, 0.0]; 4]
            }),
        ];
        for (field, edit) in cases {
            let mut p = VehicleParams::crazyflie();
            edit(&mut p);
            let e = p.validate().unwrap_err();
            assert_eq!(e.field, field, "{e}");
        }
        let mut p = VehicleParams::crazyflie();
        p.mass_kg = f64::NAN;
        assert_eq!(
            p.validate().unwrap_err().to_string(),
            "mass_kg: must be finite and > 0, got NaN"
        );
    }
}
