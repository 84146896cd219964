//! The MPC's state and input references at the shooting nodes, from the trajectory's flat
//! outputs by differential flatness (Mellinger & Kumar 2011, §III): `data_driven_mpc` tracks a
//! full 13-state reference (position, attitude, velocity, body rates) plus reference thrusts,
//! and the trajectories here only carry the flat outputs (x, y, z, ψ and derivatives).
//!
//! - thrust direction b₃ = (a + g e_z)/‖a + g e_z‖, collective thrust T = m‖a + g e_z‖;
//! - attitude from b₃ and the reference yaw ψ: b₂ = b₃ × (cos ψ, sin ψ, 0) normalised,
//!   b₁ = b₂ × b₃, R = [b₁ b₂ b₃] (the same construction as the SE(3) controller's R_d);
//! - body rates from the jerk j: h = (m/T)(j − (b₃·j) b₃), ω = (−h·b₂, h·b₁, ψ̇ e_z·b₃);
//! - reference input: T/4 on each rotor (the moments needed for the reference angular
//!   acceleration are left out; with R = 0.1 the input reference is a weak regulariser).

use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use taco_sim::params::GRAVITY_M_S2;
use taco_sim::traj::FlatOutput;

use crate::model::{IDX_OMEGA, IDX_POS, IDX_QUAT, IDX_VEL, InputVec, StateVec};

/// Reference state and normalised input of one node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NodeReference {
    pub x: StateVec,
    pub u: InputVec,
}

/// How the attitude and body-rate references are built.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum AttitudeReference {
    /// Differential flatness from acceleration, jerk and yaw (the default).
    #[default]
    Flatness,
    /// Level attitude with the reference yaw, zero body rates (position/velocity-only tracking).
    Hover,
}

/// Reference of one node from the flat outputs `f`, for a vehicle of `mass_kg` whose rotors
/// give at most `max_rotor_thrust_n` each. The input reference is clipped to `[u_min, 1]`.
pub fn node_reference(
    f: &FlatOutput,
    mass_kg: f64,
    max_rotor_thrust_n: f64,
    u_min: f64,
    mode: AttitudeReference,
) -> NodeReference {
    let acc = Vector3::from(f.acc_world_m_s2) + Vector3::z() * GRAVITY_M_S2;
    let acc_norm = acc.norm();
    let (b3, thrust_n) = if acc_norm > 1e-6 {
        (acc / acc_norm, mass_kg * acc_norm)
    } else {
        (Vector3::z(), 0.0)
    };
    let (sin_yaw, cos_yaw) = f.yaw_rad.sin_cos();
    let mut x = StateVec::zeros();
    let (q, omega) = match mode {
        AttitudeReference::Flatness => {
            let c1 = Vector3::new(cos_yaw, sin_yaw, 0.0);
            let mut b2 = b3.cross(&c1);
            if b2.norm() < 1e-9 {
                // Thrust along the yaw heading (±90° pitch): any b2 ⟂ b3 will do.
                b2 = b3.cross(&Vector3::z());
            }
            let b2 = b2.normalize();
            let b1 = b2.cross(&b3);
            let r = Matrix3::from_columns(&[b1, b2, b3]);
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
            let omega = if thrust_n > 0.0 {
                let j = Vector3::from(f.jerk_world_m_s3);
                let h = (j - b3 * b3.dot(&j)) * (mass_kg / thrust_n);
                Vector3::new(-h.dot(&b2), h.dot(&b1), f.yaw_rate_rad_s * b3.z)
            } else {
                Vector3::zeros()
            };
            (q, omega)
        }
        AttitudeReference::Hover => (
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), f.yaw_rad),
            Vector3::zeros(),
        ),
    };
    for k in 0..3 {
        x[IDX_POS + k] = f.pos_world_m[k];
        x[IDX_VEL + k] = f.vel_world_m_s[k];
        x[IDX_OMEGA + k] = omega[k];
    }
    let c = q.into_inner().coords; // i, j, k, w
    for k in 0..4 {
        x[IDX_QUAT + k] = c[k];
    }
    let u = (thrust_n / (4.0 * max_rotor_thrust_n)).clamp(u_min, 1.0);
    NodeReference {
        x,
        u: InputVec::repeat(u),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hover_reference_is_level_with_hover_thrust() {
        let f = FlatOutput {
            pos_world_m: [1.0, 2.0, 3.0],
            ..FlatOutput::default()
        };
        for mode in [AttitudeReference::Flatness, AttitudeReference::Hover] {
            let r = node_reference(&f, 0.03, 0.14375, 0.0, mode);
            assert_eq!(&r.x.as_slice()[IDX_POS..IDX_POS + 3], &[1.0, 2.0, 3.0]);
            let q = &r.x.as_slice()[IDX_QUAT..IDX_QUAT + 4];
            assert!((q[3] - 1.0).abs() < 1e-12 && q[..3].iter().all(|c| c.abs() < 1e-12));
            let u = 0.03 * GRAVITY_M_S2 / 4.0 / 0.14375;
            assert!(r.u.iter().all(|v| (v - u).abs() < 1e-12));
        }
    }

    #[test]
    fn flatness_tilts_the_thrust_along_the_acceleration_and_yaws() {
        let f = FlatOutput {
            acc_world_m_s2: [GRAVITY_M_S2, 0.0, 0.0],
            yaw_rad: 0.5,
            ..FlatOutput::default()
        };
        let r = node_reference(&f, 0.03, 0.14375, 0.0, AttitudeReference::Flatness);
        let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
            r.x[IDX_QUAT + 3],
            r.x[IDX_QUAT],
            r.x[IDX_QUAT + 1],
            r.x[IDX_QUAT + 2],
        ));
        let b3 = q * Vector3::z();
        let s = std::f64::consts::FRAC_1_SQRT_2;
        assert!((b3 - Vector3::new(s, 0.0, s)).norm() < 1e-12, "{b3}");
        // The body x axis lies in the plane of b3 and the yaw heading, towards the heading.
        let b1 = q * Vector3::x();
        let c1 = Vector3::new(0.5f64.cos(), 0.5f64.sin(), 0.0);
        assert!(b1.dot(&b3.cross(&c1)).abs() < 1e-12 && b1.dot(&c1) > 0.0);
        // T = m g √2 shared by four rotors.
        let u = 0.03 * GRAVITY_M_S2 * 2f64.sqrt() / 4.0 / 0.14375;
        assert!((r.u[0] - u).abs() < 1e-12);
    }

    #[test]
    fn flatness_body_rates_follow_the_jerk() {
        // Hovering attitude, lateral jerk j_x: the thrust vector tilts towards +x, i.e. a
        // positive pitch rate q = j_x / g.
        let f = FlatOutput {
            jerk_world_m_s3: [1.0, 0.0, 0.0],
            yaw_rate_rad_s: 0.3,
            ..FlatOutput::default()
        };
        let r = node_reference(&f, 0.03, 0.14375, 0.0, AttitudeReference::Flatness);
        let w = &r.x.as_slice()[IDX_OMEGA..IDX_OMEGA + 3];
        assert!(w[0].abs() < 1e-12);
        assert!((w[1] - 1.0 / GRAVITY_M_S2).abs() < 1e-12);
        assert!((w[2] - 0.3).abs() < 1e-12);
    }
}
