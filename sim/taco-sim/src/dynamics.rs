//! Rigid-body quadrotor dynamics with first-order rotor lag and rotor drag — the 20-state model
//! of RotorPy's `Multirotor` (`shared/docs/rotorpy.md` §2; wind fixed at zero), and its
//! integration over one control period with the rotor command held (zero-order hold).
//!
//! Integrator. Over a control period the rotor command Ω_c is constant, so the rotor lag
//! Ω̇ = (Ω_c − Ω)/τ_m has the exact solution Ω(t) = Ω_c + (Ω₀ − Ω_c)·e^{−t/τ_m}. We use it,
//! and integrate the remaining 13 states (x, v, q, ω) with an explicit Runge–Kutta scheme
//! (Kutta's RK3 by default; RK4 and midpoint on request) with Ω(t) as a known input. This
//! removes the stiff mode (dt/τ_m = 2 for the Crazyflie, where plain RK4 decays the rotor
//! transient by 1/3 instead of e⁻² per step). `substeps` splits the period for extra accuracy.
//! The quaternion is renormalised and the rotor speeds clipped after every period, as in RotorPy.

use crate::error::{FieldError, SimError};
use crate::lanes::{LANES, V, cross3, dot3, fma, lane, splat};
use crate::params::{GRAVITY_M_S2, VehicleParams};
use serde::{Deserialize, Serialize};

/// State of one vehicle (the quantities RotorPy integrates, without the wind).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct VehicleState {
    pub pos_world_m: [f64; 3],
    pub vel_world_m_s: [f64; 3],
    /// Attitude `world_from_body`, quaternion in x, y, z, w order.
    pub quat_xyzw: [f64; 4],
    pub omega_body_rad_s: [f64; 3],
    pub rotor_rad_s: [f64; 4],
}

impl VehicleState {
    /// At rest, level, at `pos_world_m`, rotors spinning at hover speed.
    pub fn hover_at(params: &VehicleParams, pos_world_m: [f64; 3]) -> Self {
        let w = params.hover_rotor_speed_rad_s();
        Self {
            pos_world_m,
            vel_world_m_s: [0.0; 3],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            omega_body_rad_s: [0.0; 3],
            rotor_rad_s: [w; 4],
        }
    }

    /// All components finite.
    pub fn is_finite(&self) -> bool {
        self.pos_world_m
            .iter()
            .chain(&self.vel_world_m_s)
            .chain(&self.quat_xyzw)
            .chain(&self.omega_body_rad_s)
            .chain(&self.rotor_rad_s)
            .all(|v| v.is_finite())
    }
}

/// [`LANES`] vehicle states in SIMD lanes.
#[derive(Debug, Clone, Copy)]
pub struct StateX4 {
    pub pos: [V; 3],
    pub vel: [V; 3],
    pub quat_xyzw: [V; 4],
    pub omega_body: [V; 3],
    pub rotor: [V; 4],
}

impl StateX4 {
    pub fn from_lanes(states: &[VehicleState; LANES]) -> Self {
        use crate::lanes::gather;
        Self {
            pos: gather(|l| states[l].pos_world_m),
            vel: gather(|l| states[l].vel_world_m_s),
            quat_xyzw: gather(|l| states[l].quat_xyzw),
            omega_body: gather(|l| states[l].omega_body_rad_s),
            rotor: gather(|l| states[l].rotor_rad_s),
        }
    }

    pub fn lane(&self, l: usize) -> VehicleState {
        VehicleState {
            pos_world_m: lane(&self.pos, l),
            vel_world_m_s: lane(&self.vel, l),
            quat_xyzw: lane(&self.quat_xyzw, l),
            omega_body_rad_s: lane(&self.omega_body, l),
            rotor_rad_s: lane(&self.rotor, l),
        }
    }

    pub fn set_lane(&mut self, l: usize, s: &VehicleState) {
        use crate::lanes::set_lane;
        set_lane(&mut self.pos, l, s.pos_world_m);
        set_lane(&mut self.vel, l, s.vel_world_m_s);
        set_lane(&mut self.quat_xyzw, l, s.quat_xyzw);
        set_lane(&mut self.omega_body, l, s.omega_body_rad_s);
        set_lane(&mut self.rotor, l, s.rotor_rad_s);
    }

    /// Lanes whose state is entirely finite (mask).
    #[inline]
    pub fn finite_mask(&self) -> V {
        let mut s = splat(0.0);
        for v in self
            .pos
            .iter()
            .chain(&self.vel)
            .chain(&self.quat_xyzw)
            .chain(&self.omega_body)
            .chain(&self.rotor)
        {
            s += *v * splat(0.0);
        }
        // x·0 is 0 for finite x and NaN for ±inf/NaN.
        s.simd_eq(splat(0.0))
    }

    /// Selects `a` where `m` is set, `b` elsewhere.
    #[inline]
    pub fn select(m: V, a: &Self, b: &Self) -> Self {
        use crate::lanes::blend3;
        Self {
            pos: blend3(m, &a.pos, &b.pos),
            vel: blend3(m, &a.vel, &b.vel),
            quat_xyzw: blend3(m, &a.quat_xyzw, &b.quat_xyzw),
            omega_body: blend3(m, &a.omega_body, &b.omega_body),
            rotor: blend3(m, &a.rotor, &b.rotor),
        }
    }

    /// Columns of `world_from_body` (R e_x, R e_y, R e_z) from the quaternion.
    #[inline(always)]
    pub fn rotation_columns(&self) -> [[V; 3]; 3] {
        rotation_columns(&self.quat_xyzw)
    }
}

/// Columns of the rotation matrix of quaternion q = (x, y, z, w).
#[inline(always)]
pub fn rotation_columns(q: &[V; 4]) -> [[V; 3]; 3] {
    let [x, y, z, w] = *q;
    let one = splat(1.0);
    let two = splat(2.0);
    let (xx, yy, zz) = (x * x, y * y, z * z);
    let (xy, xz, yz) = (x * y, x * z, y * z);
    let (xw, yw, zw) = (x * w, y * w, z * w);
    [
        [one - two * (yy + zz), two * (xy + zw), two * (xz - yw)],
        [two * (xy - zw), one - two * (xx + zz), two * (yz + xw)],
        [two * (xz + yw), two * (yz - xw), one - two * (xx + yy)],
    ]
}

/// Explicit Runge–Kutta scheme for the rigid-body states (the rotors are always exact).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Integrator {
    /// Classical RK4, 4 derivative evaluations.
    Rk4,
    /// Kutta's RK3, 3 evaluations. The default: with the exact rotor solution it reproduces the
    /// RotorPy traces as closely as RK4 (46 µm vs 44 µm worst case) at 3/4 of the cost.
    #[default]
    Rk3,
    /// Explicit midpoint (RK2), 2 evaluations.
    Midpoint,
}

/// Parameters broadcast to lanes plus the constants of one integration period.
#[derive(Debug, Clone)]
pub struct Model {
    pub params: VehicleParams,
    pub dt_s: f64,
    pub substeps: u32,
    pub integrator: Integrator,
    inv_mass: V,
    inertia: [V; 3],
    inv_inertia: [V; 3],
    rotor_pos: [[V; 2]; 4],
    rotor_dir_km: [V; 4],
    k_eta: V,
    k_d: V,
    k_z: V,
    k_h: V,
    k_flap: V,
    c_d: [V; 3],
    has_lift: bool,
    has_flap: bool,
    has_parasitic: bool,
    /// e^{−h/(2τ)} and e^{−h/τ} for the substep h = dt/substeps.
    decay_half: V,
    decay_full: V,
    rotor_min: V,
    rotor_max: V,
    /// Inverse allocation `TM_to_f`, rows per rotor (used by the controllers).
    pub(crate) alloc: [[V; 4]; 4],
}

/// Time derivative of the 13 rigid-body states.
#[derive(Debug, Clone, Copy)]
struct Rigid {
    pos: [V; 3],
    vel: [V; 3],
    q: [V; 4],
    w: [V; 3],
}

impl Rigid {
    /// self + Σ w_j k_j
    #[inline(always)]
    fn combine<const N: usize>(&self, terms: &[(Rigid, V); N]) -> Rigid {
        let mut out = *self;
        for (k, w) in terms {
            for i in 0..3 {
                out.pos[i] = fma(*w, k.pos[i], out.pos[i]);
                out.vel[i] = fma(*w, k.vel[i], out.vel[i]);
                out.w[i] = fma(*w, k.w[i], out.w[i]);
            }
            for i in 0..4 {
                out.q[i] = fma(*w, k.q[i], out.q[i]);
            }
        }
        out
    }

    #[inline(always)]
    fn axpy(&self, h: V, d: &Rigid) -> Rigid {
        Rigid {
            pos: std::array::from_fn(|i| fma(h, d.pos[i], self.pos[i])),
            vel: std::array::from_fn(|i| fma(h, d.vel[i], self.vel[i])),
            q: std::array::from_fn(|i| fma(h, d.q[i], self.q[i])),
            w: std::array::from_fn(|i| fma(h, d.w[i], self.w[i])),
        }
    }
}

impl Model {
    /// Integrator substeps per control period used by the CLI and the batch defaults: one
    /// RK3 step per 10 ms with the exact rotor solution reproduces RotorPy's continuous-time
    /// traces well within 5 mm (see `tests/golden_rotorpy.rs`).
    pub const DEFAULT_SUBSTEPS: u32 = 1;

    /// Validates `params` and precomputes the per-period constants. An invalid value gives
    /// [`SimError::Invalid`] naming its field (a vehicle parameter, `dt_s` or `substeps`).
    pub fn new(params: VehicleParams, dt_s: f64, substeps: u32) -> Result<Self, SimError> {
        params.validate()?;
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(
                FieldError::new("dt_s", format!("must be finite and > 0, got {dt_s}")).into(),
            );
        }
        if substeps == 0 {
            return Err(FieldError::new("substeps", "must be >= 1").into());
        }
        let h = dt_s / f64::from(substeps);
        let p = &params;
        let inv = p
            .thrust_moment_to_rotor_thrust()
            .ok_or(SimError::SingularAllocation)?;
        Ok(Self {
            alloc: std::array::from_fn(|i| std::array::from_fn(|j| splat(inv[(i, j)]))),
            inv_mass: splat(1.0 / p.mass_kg),
            inertia: p.inertia_body_kg_m2.map(splat),
            inv_inertia: p.inertia_body_kg_m2.map(|j| splat(1.0 / j)),
            rotor_pos: p.rotor_pos_body_m.map(|r| [splat(r[0]), splat(r[1])]),
            rotor_dir_km: p.rotor_dir.map(|s| splat(s * p.k_m)),
            k_eta: splat(p.k_eta),
            k_d: splat(if p.aero { p.k_d } else { 0.0 }),
            k_z: splat(if p.aero { p.k_z } else { 0.0 }),
            k_h: splat(p.k_h),
            k_flap: splat(p.k_flap),
            c_d: p.c_d_body.map(splat),
            has_lift: p.aero && p.k_h != 0.0,
            has_flap: p.aero && p.k_flap != 0.0,
            has_parasitic: p.aero && p.c_d_body.iter().any(|c| *c != 0.0),
            decay_half: splat((-0.5 * h / p.tau_m_s).exp()),
            decay_full: splat((-h / p.tau_m_s).exp()),
            rotor_min: splat(p.rotor_speed_min_rad_s),
            rotor_max: splat(p.rotor_speed_max_rad_s),
            dt_s,
            substeps,
            integrator: Integrator::default(),
            params,
        })
    }

    /// The same model with another rigid-body integrator.
    pub fn with_integrator(mut self, integrator: Integrator) -> Self {
        self.integrator = integrator;
        self
    }

    /// Clips a rotor speed command to the motor limits.
    #[inline(always)]
    pub fn clip_rotor(&self, w: V) -> V {
        w.max(self.rotor_min).min(self.rotor_max)
    }

    /// Rigid-body derivative (eqs. 1, 3–8 of rotorpy.md §2) at rotor speeds `rotor`.
    #[inline(always)]
    fn rigid_derivative(&self, s: &Rigid, rotor: &[V; 4]) -> Rigid {
        let r = rotation_columns(&s.q);
        let w = s.w;
        // Body-frame airspeed u = Rᵀ v (no wind).
        let u = [
            dot3(&r[0], &s.vel),
            dot3(&r[1], &s.vel),
            dot3(&r[2], &s.vel),
        ];
        let mut f = [splat(0.0); 3];
        let mut m = [splat(0.0); 3];
        for ((&[rx, ry], &om), &dir_km) in self.rotor_pos.iter().zip(rotor).zip(&self.rotor_dir_km)
        {
            // Rotor hubs lie in the body x-y plane (r_z = 0, checked by `VehicleParams::validate`).
            let om2 = om * om;
            // Local air velocity at the rotor hub u_i = u + ω × r_i.
            let ui = [
                w[2].mul_neg_add(ry, u[0]),
                fma(w[2], rx, u[1]),
                w[1].mul_neg_add(rx, fma(w[0], ry, u[2])),
            ];
            // Thrust k_η Ω² e_z plus rotor drag H_i = −Ω_i diag(k_d, k_d, k_z) u_i.
            let kd_om = om * self.k_d;
            let mut fi = [
                -kd_om * ui[0],
                -kd_om * ui[1],
                (om * self.k_z).mul_neg_add(ui[2], self.k_eta * om2),
            ];
            if self.has_lift {
                fi[2] = fma(self.k_h, fma(ui[0], ui[0], ui[1] * ui[1]), fi[2]);
            }
            // r_i × F_i with r_z = 0, plus the rotor's yaw reaction s_i k_m Ω².
            m[0] = fma(ry, fi[2], m[0]);
            m[1] = rx.mul_neg_add(fi[2], m[1]);
            m[2] = fma(rx, fi[1], ry.mul_neg_add(fi[0], fma(dir_km, om2, m[2])));
            if self.has_flap {
                // M_flap = −k_flap Ω_i (u_i × e_z) = −k_flap Ω_i (u_iy, −u_ix, 0)
                m[0] -= self.k_flap * om * ui[1];
                m[1] += self.k_flap * om * ui[0];
            }
            f[0] += fi[0];
            f[1] += fi[1];
            f[2] += fi[2];
        }
        if self.has_parasitic {
            let speed = dot3(&u, &u).sqrt();
            for k in 0..3 {
                f[k] -= speed * self.c_d[k] * u[k];
            }
        }
        let g = splat(GRAVITY_M_S2);
        let acc: [V; 3] = std::array::from_fn(|k| {
            fma(r[2][k], f[2], fma(r[1][k], f[1], r[0][k] * f[0])) * self.inv_mass
        });
        let jw = [
            self.inertia[0] * w[0],
            self.inertia[1] * w[1],
            self.inertia[2] * w[2],
        ];
        let gyro = cross3(&w, &jw);
        let wdot: [V; 3] = std::array::from_fn(|k| (m[k] - gyro[k]) * self.inv_inertia[k]);
        let [qx, qy, qz, qw] = s.q;
        let half = splat(0.5);
        let qdot = [
            half * (qw * w[0] + qy * w[2] - qz * w[1]),
            half * (qw * w[1] + qz * w[0] - qx * w[2]),
            half * (qw * w[2] + qx * w[1] - qy * w[0]),
            -half * (qx * w[0] + qy * w[1] + qz * w[2]),
        ];
        Rigid {
            pos: s.vel,
            vel: [acc[0], acc[1], acc[2] - g],
            q: qdot,
            w: wdot,
        }
    }

    /// Full state derivative for rotor command `rotor_cmd` (already clipped), for tests and
    /// for model-based controllers.
    pub fn derivative(&self, s: &StateX4, rotor_cmd: &[V; 4]) -> StateX4 {
        let rig = Rigid {
            pos: s.pos,
            vel: s.vel,
            q: s.quat_xyzw,
            w: s.omega_body,
        };
        let d = self.rigid_derivative(&rig, &s.rotor);
        let inv_tau = splat(1.0 / self.params.tau_m_s);
        StateX4 {
            pos: d.pos,
            vel: d.vel,
            quat_xyzw: d.q,
            omega_body: d.w,
            rotor: std::array::from_fn(|i| (rotor_cmd[i] - s.rotor[i]) * inv_tau),
        }
    }

    /// Advances the state by one control period `dt_s` with the rotor speed command held.
    /// `rotor_cmd` is clipped to the motor limits here. Pure: no state besides the arguments.
    #[inline]
    pub fn step(&self, s: &StateX4, rotor_cmd: &[V; 4]) -> StateX4 {
        let cmd = rotor_cmd.map(|w| self.clip_rotor(w));
        let h = splat(self.dt_s / f64::from(self.substeps));
        let h2 = h * splat(0.5);
        let h6 = h * splat(1.0 / 6.0);
        let two = splat(2.0);
        let four = splat(4.0);
        let mut y = Rigid {
            pos: s.pos,
            vel: s.vel,
            q: s.quat_xyzw,
            w: s.omega_body,
        };
        let mut rotor0 = s.rotor;
        for _ in 0..self.substeps {
            let delta = std::array::from_fn::<V, 4, _>(|i| rotor0[i] - cmd[i]);
            let rotor_mid = std::array::from_fn(|i| cmd[i] + delta[i] * self.decay_half);
            let rotor1 = std::array::from_fn(|i| cmd[i] + delta[i] * self.decay_full);
            let k1 = self.rigid_derivative(&y, &rotor0);
            let k2 = self.rigid_derivative(&y.axpy(h2, &k1), &rotor_mid);
            y = match self.integrator {
                Integrator::Rk4 => {
                    let k3 = self.rigid_derivative(&y.axpy(h2, &k2), &rotor_mid);
                    let k4 = self.rigid_derivative(&y.axpy(h, &k3), &rotor1);
                    y.combine(&[(k1, h6), (k2, two * h6), (k3, two * h6), (k4, h6)])
                }
                Integrator::Rk3 => {
                    // Kutta's third-order method: k3 at t + h from y + h (2 k2 − k1).
                    let y3 = y.combine(&[(k1, -h), (k2, two * h)]);
                    let k3 = self.rigid_derivative(&y3, &rotor1);
                    y.combine(&[(k1, h6), (k2, four * h6), (k3, h6)])
                }
                Integrator::Midpoint => y.axpy(h, &k2),
            };
            rotor0 = rotor1;
        }
        let qn = (y.q[0] * y.q[0] + y.q[1] * y.q[1] + y.q[2] * y.q[2] + y.q[3] * y.q[3]).sqrt();
        let inv = splat(1.0) / qn;
        StateX4 {
            pos: y.pos,
            vel: y.vel,
            quat_xyzw: y.q.map(|c| c * inv),
            omega_body: y.w,
            rotor: rotor0.map(|w| self.clip_rotor(w)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn one(s: VehicleState) -> StateX4 {
        StateX4::from_lanes(&[s; LANES])
    }

    #[test]
    fn derivative_matches_rotorpy_anchor() {
        // shared/docs/rotorpy.md §7.A: derivatives at a generic state.
        let p = VehicleParams::crazyflie();
        let model = Model::new(p, 0.01, 1).unwrap();
        let n = (0.1f64 * 0.1 + 0.05 * 0.05 + 0.2 * 0.2 + 0.97 * 0.97).sqrt();
        let s = VehicleState {
            pos_world_m: [0.0; 3],
            vel_world_m_s: [1.0, 0.5, -0.2],
            quat_xyzw: [0.1 / n, -0.05 / n, 0.2 / n, 0.97 / n],
            omega_body_rad_s: [0.3, -0.2, 0.5],
            rotor_rad_s: [1700.0, 1800.0, 1900.0, 1750.0],
        };
        let cmd = [2000.0, 1600.0, 2100.0, 1500.0].map(splat);
        let d = model.derivative(&one(s), &cmd).lane(0);
        let vdot = [-0.806319, -2.231581, -0.215393];
        let wdot = [-44.03912, 26.840916, 4.80785];
        for k in 0..3 {
            assert!(
                (d.vel_world_m_s[k] - vdot[k]).abs() < 2e-6,
                "vdot {k}: {:?}",
                d.vel_world_m_s
            );
            assert!(
                (d.omega_body_rad_s[k] - wdot[k]).abs() < 2e-5,
                "wdot {k}: {:?}",
                d.omega_body_rad_s
            );
        }
        // One held-command period against the accurate solution of §7.A: every scheme converges
        // to it with substeps, and the default single step stays close (the rotor transient of
        // this state is far harsher than anything the closed loop produces).
        let exp_pos = [0.009959, 0.004887, -0.002006];
        let exp_vel = [0.991822, 0.477289, -0.200728];
        let exp_q = [0.100726, -0.050978, 0.204141, 0.972410];
        let exp_w = [-0.097148, -0.053740, 1.067269];
        let exp_rotor = [1959.399, 1627.067, 2072.933, 1533.834];
        let cases = [
            (Integrator::Rk4, 4, 2e-5, 2e-6),
            (Integrator::Rk3, 8, 2e-5, 2e-6),
            (Integrator::Midpoint, 32, 1e-4, 2e-6),
            (Integrator::default(), Model::DEFAULT_SUBSTEPS, 4e-3, 5e-5),
        ];
        for (integ, sub, tol_w, tol_q) in cases {
            let m = Model::new(VehicleParams::crazyflie(), 0.01, sub)
                .unwrap()
                .with_integrator(integ);
            let y = m.step(&one(s), &cmd).lane(0);
            for k in 0..3 {
                assert!(
                    (y.pos_world_m[k] - exp_pos[k]).abs() < 2e-6,
                    "{integ:?}x{sub} pos"
                );
                assert!(
                    (y.vel_world_m_s[k] - exp_vel[k]).abs() < 2e-5,
                    "{integ:?}x{sub} vel {:?}",
                    y.vel_world_m_s
                );
                assert!(
                    (y.omega_body_rad_s[k] - exp_w[k]).abs() < tol_w,
                    "{integ:?}x{sub} w {:?}",
                    y.omega_body_rad_s
                );
            }
            for k in 0..4 {
                assert!(
                    (y.quat_xyzw[k] - exp_q[k]).abs() < tol_q,
                    "{integ:?}x{sub} q {:?}",
                    y.quat_xyzw
                );
                // The rotor solution is exact whatever the scheme.
                assert!(
                    (y.rotor_rad_s[k] - exp_rotor[k]).abs() < 2e-3,
                    "{integ:?}x{sub} rotor"
                );
            }
        }
    }

    #[test]
    fn hover_is_an_equilibrium() {
        let p = VehicleParams::crazyflie();
        let model = Model::new(p.clone(), 0.01, 1).unwrap();
        let s0 = VehicleState::hover_at(&p, [0.0, 0.0, 1.0]);
        let cmd = [splat(p.hover_rotor_speed_rad_s()); 4];
        let d = model.derivative(&one(s0), &cmd).lane(0);
        for v in d
            .vel_world_m_s
            .iter()
            .chain(&d.omega_body_rad_s)
            .chain(&d.rotor_rad_s)
        {
            assert!(v.abs() < 1e-12, "{d:?}");
        }
        let mut s = one(s0);
        for _ in 0..1000 {
            s = model.step(&s, &cmd);
        }
        let s = s.lane(0);
        for k in 0..3 {
            assert!((s.pos_world_m[k] - s0.pos_world_m[k]).abs() < 1e-9, "{s:?}");
        }
    }

    #[test]
    fn finite_mask_flags_nan_and_inf() {
        let p = VehicleParams::crazyflie();
        let good = VehicleState::hover_at(&p, [0.0; 3]);
        let mut nan = good;
        nan.omega_body_rad_s[1] = f64::NAN;
        let mut inf = good;
        inf.pos_world_m[2] = f64::INFINITY;
        let m = StateX4::from_lanes(&[good, nan, inf, good])
            .finite_mask()
            .to_bitmask();
        assert_eq!(m, 0b1001);
    }

    #[test]
    fn new_refuses_bad_arguments_naming_the_field() {
        let field = |r: Result<Model, SimError>| match r {
            Err(SimError::Invalid(e)) => e.field,
            other => panic!("expected SimError::Invalid, got {other:?}"),
        };
        let p = VehicleParams::crazyflie();
        assert_eq!(field(Model::new(p.clone(), 0.0, 1)), "dt_s");
        assert_eq!(field(Model::new(p.clone(), f64::NAN, 1)), "dt_s");
        assert_eq!(field(Model::new(p.clone(), 0.01, 0)), "substeps");
        let mut bad = p.clone();
        bad.mass_kg = -1.0;
        assert_eq!(field(Model::new(bad, 0.01, 1)), "mass_kg");
        let e = Model::new(p, -0.5, 1).unwrap_err();
        assert_eq!(e.to_string(), "dt_s: must be finite and > 0, got -0.5");
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        #[test]
        fn quaternion_stays_unit(
            w in prop::array::uniform3(-20.0f64..20.0),
            q in prop::array::uniform4(-1.0f64..1.0),
            rotor in prop::array::uniform4(0.0f64..2500.0),
            cmd in prop::array::uniform4(0.0f64..2500.0),
        ) {
            let n = (q.iter().map(|c| c * c).sum::<f64>()).sqrt();
            prop_assume!(n > 0.1);
            let p = VehicleParams::crazyflie();
            let model = Model::new(p, 0.01, 1).unwrap();
            let mut s = one(VehicleState {
                pos_world_m: [0.0; 3], vel_world_m_s: [0.5, -0.5, 0.1],
                quat_xyzw: q.map(|c| c / n), omega_body_rad_s: w, rotor_rad_s: rotor,
            });
            for _ in 0..50 {
                s = model.step(&s, &cmd.map(splat));
                let st = s.lane(0);
                let qn: f64 = st.quat_xyzw.iter().map(|c| c * c).sum::<f64>().sqrt();
                prop_assert!((qn - 1.0).abs() < 1e-14, "norm {qn}");
                for r in st.rotor_rad_s { prop_assert!((0.0..=2500.0).contains(&r)); }
            }
        }
    }
}
