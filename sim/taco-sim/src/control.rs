//! The geometric SE(3) tracking controller (Lee, Leok & McClamroch 2010) in RotorPy's form
//! (`SE3Control`, `shared/docs/rotorpy.md` §4): position gains per unit mass, attitude gains
//! multiplied by the inertia, rotor-speed commands through the inverse allocation. These 8 gains
//! are what TACO tunes.

use crate::dynamics::{Model, StateX4, rotation_columns};
use crate::lanes::{LANES, V, cross3, dot3, gather, lane, set_lane, splat};
use crate::params::GRAVITY_M_S2;
use taco_core::Gains;

/// Gains of [`LANES`] vehicles.
#[derive(Debug, Clone, Copy)]
pub struct GainsX4 {
    pub kp: [V; 3],
    pub kv: [V; 3],
    pub k_r: V,
    pub k_omega: V,
}

impl GainsX4 {
    /// Lanes in the order of [`Gains::to_array`].
    fn to_vector(self) -> [V; 8] {
        let [px, py, pz] = self.kp;
        let [vx, vy, vz] = self.kv;
        [px, py, pz, vx, vy, vz, self.k_r, self.k_omega]
    }

    fn from_vector(a: [V; 8]) -> Self {
        Self {
            kp: [a[0], a[1], a[2]],
            kv: [a[3], a[4], a[5]],
            k_r: a[6],
            k_omega: a[7],
        }
    }

    pub fn from_lanes(g: &[Gains; LANES]) -> Self {
        Self::from_vector(gather(|l| g[l].to_array()))
    }

    pub fn lane(&self, l: usize) -> Gains {
        Gains::from_array(lane(&self.to_vector(), l))
    }

    pub fn set_lane(&mut self, l: usize, g: &Gains) {
        let mut a = self.to_vector();
        set_lane(&mut a, l, g.to_array());
        *self = Self::from_vector(a);
    }
}

/// The part of the reference the controller uses (RotorPy ignores jerk and snap).
#[derive(Debug, Clone, Copy)]
pub struct ReferenceX4 {
    pub pos: [V; 3],
    pub vel: [V; 3],
    pub acc: [V; 3],
    pub cos_yaw: V,
    pub sin_yaw: V,
    pub yaw_rate: V,
}

/// Controller output for [`LANES`] vehicles.
#[derive(Debug, Clone, Copy)]
pub struct CommandX4 {
    /// Rotor speed commands after the motor limits, rad/s.
    pub rotor_rad_s: [V; 4],
    /// Commanded collective thrust u1 = F_des · R e_z, N.
    pub thrust_n: V,
    /// Commanded body moment u2, N·m.
    pub moment_body_nm: [V; 3],
    /// Position error x − x_r, m.
    pub pos_err_m: [V; 3],
    /// Velocity error v − v_r, m/s.
    pub vel_err_m_s: [V; 3],
}

/// One evaluation of the SE(3) controller (rotorpy.md §4, steps 1–8).
#[inline(always)]
pub fn se3_control(model: &Model, gains: &GainsX4, s: &StateX4, r: &ReferenceX4) -> CommandX4 {
    let p = &model.params;
    let mass = splat(p.mass_kg);
    let ex: [V; 3] = std::array::from_fn(|k| s.pos[k] - r.pos[k]);
    let ev: [V; 3] = std::array::from_fn(|k| s.vel[k] - r.vel[k]);
    // F_des = m (−K_p e_x − K_d e_v + a_r + g e_z)
    let mut f_des: [V; 3] =
        std::array::from_fn(|k| mass * (r.acc[k] - gains.kp[k] * ex[k] - gains.kv[k] * ev[k]));
    f_des[2] += mass * splat(GRAVITY_M_S2);
    let rot = rotation_columns(&s.quat_xyzw);
    let thrust = dot3(&f_des, &rot[2]);
    // Desired attitude: b3_d along F_des, b1_d from the yaw.
    let inv_f = splat(1.0) / dot3(&f_des, &f_des).sqrt();
    let b3d = f_des.map(|c| c * inv_f);
    let c1 = [r.cos_yaw, r.sin_yaw, splat(0.0)];
    let b2 = cross3(&b3d, &c1);
    let inv_b2 = splat(1.0) / dot3(&b2, &b2).sqrt();
    let b2d = b2.map(|c| c * inv_b2);
    let b1d = cross3(&b2d, &b3d);
    let rd = [b1d, b2d, b3d];
    // e_R = ½ vee(R_dᵀ R − Rᵀ R_d); S_ij = (R_dᵀ R)_ij = b_i^d · r_j.
    let sij = |i: usize, j: usize| dot3(&rd[i], &rot[j]);
    let half = splat(0.5);
    let e_r = [
        half * (sij(2, 1) - sij(1, 2)),
        half * (sij(0, 2) - sij(2, 0)),
        half * (sij(1, 0) - sij(0, 1)),
    ];
    let w = s.omega_body;
    let e_w = [w[0], w[1], w[2] - r.yaw_rate];
    let j = p.inertia_body_kg_m2.map(splat);
    let jw = [j[0] * w[0], j[1] * w[1], j[2] * w[2]];
    let gyro = cross3(&w, &jw);
    let moment: [V; 3] =
        std::array::from_fn(|k| j[k] * (-gains.k_r * e_r[k] - gains.k_omega * e_w[k]) + gyro[k]);
    // Rotor thrusts by the inverse allocation, then Ω_c = √(f/k_η) within the motor limits.
    let alloc = model_alloc(model);
    let tm = [thrust, moment[0], moment[1], moment[2]];
    let inv_keta = splat(1.0 / p.k_eta);
    let zero = splat(0.0);
    let rotor = std::array::from_fn(|i| {
        let fi =
            alloc[i][0] * tm[0] + alloc[i][1] * tm[1] + alloc[i][2] * tm[2] + alloc[i][3] * tm[3];
        model.clip_rotor((fi.max(zero) * inv_keta).sqrt())
    });
    CommandX4 {
        rotor_rad_s: rotor,
        thrust_n: thrust,
        moment_body_nm: moment,
        pos_err_m: ex,
        vel_err_m_s: ev,
    }
}

#[inline(always)]
fn model_alloc(model: &Model) -> [[V; 4]; 4] {
    model.alloc
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::VehicleState;
    use crate::params::VehicleParams;

    fn hover_ref(pos: [f64; 3]) -> ReferenceX4 {
        ReferenceX4 {
            pos: pos.map(splat),
            vel: [splat(0.0); 3],
            acc: [splat(0.0); 3],
            cos_yaw: splat(1.0),
            sin_yaw: splat(0.0),
            yaw_rate: splat(0.0),
        }
    }

    #[test]
    fn hover_command_is_hover_speed() {
        let p = VehicleParams::crazyflie();
        let model = Model::new(p.clone(), 0.01, 1).unwrap();
        let s = StateX4::from_lanes(&[VehicleState::hover_at(&p, [0.0, 0.0, 1.0]); LANES]);
        let c = se3_control(
            &model,
            &GainsX4::from_lanes(&[Gains::NOMINAL; LANES]),
            &s,
            &hover_ref([0.0, 0.0, 1.0]),
        );
        for w in c.rotor_rad_s {
            assert!((w.to_array()[0] - p.hover_rotor_speed_rad_s()).abs() < 1e-9);
        }
        assert!((c.thrust_n.to_array()[0] - p.mass_kg * GRAVITY_M_S2).abs() < 1e-15);
    }

    #[test]
    fn position_error_tilts_towards_the_reference() {
        // 10 cm to the −x of the reference: the controller must command a positive pitch moment.
        let p = VehicleParams::crazyflie();
        let model = Model::new(p.clone(), 0.01, 1).unwrap();
        let s = StateX4::from_lanes(&[VehicleState::hover_at(&p, [-0.1, 0.0, 1.0]); LANES]);
        let c = se3_control(
            &model,
            &GainsX4::from_lanes(&[Gains::NOMINAL; LANES]),
            &s,
            &hover_ref([0.0, 0.0, 1.0]),
        );
        assert!(c.moment_body_nm[1].to_array()[0] > 0.0);
        assert!(c.moment_body_nm[0].to_array()[0].abs() < 1e-15);
    }

    #[test]
    fn gains_roundtrip_and_validate() {
        let g = Gains::from_array([1., 2., 3., 4., 5., 6., 7., 8.]);
        assert_eq!(g.to_array(), [1., 2., 3., 4., 5., 6., 7., 8.]);
        let mut x = GainsX4::from_lanes(&[Gains::NOMINAL; LANES]);
        x.set_lane(2, &g);
        assert_eq!(x.lane(2), g);
        assert_eq!(x.lane(1), Gains::NOMINAL);
        assert_eq!(
            Gains { k_r: f64::NAN, ..g }.validate().unwrap_err().field,
            "k_r"
        );
    }
}
