//! The prediction model of the MPC: the 13-state rigid-body quadrotor of Torrente et al. (2021,
//! eq. 1; `data_driven_mpc`'s `quad_dynamics`) with the four rotor thrusts as inputs, its
//! analytic Jacobians, and its discretisation by explicit RK4 together with the RK4
//! sensitivities ∂x⁺/∂x, ∂x⁺/∂u that the SQP-RTI subproblem needs.
//!
//! Why a separate model and not `taco_sim::dynamics::Model`: the simulator integrates the
//! 20-state model (rotor lag, exact rotor solution, rotor drag) in SIMD lanes over 10 ms, while
//! the MPC needs a differentiable 13-state model over 100 ms shooting intervals. Both read the
//! same [`VehicleParams`] (mass, inertia, rotor layout, k_m/k_η, rotor speed limits), so the
//! prediction model is the simulator's vehicle without its rotor lag (τ_m = 5 ms, far below the
//! 100 ms node spacing) and, by default, without aerodynamic drag — the nominal model of
//! `data_driven_mpc` without its learned drag module. An optional linear rotor-drag term
//! (rotor drag at hover rotor speed, see [`NominalModel::with_rotor_drag`]) is available.
//!
//! State x ∈ ℝ¹³ (world z up, attitude `world_from_body`):
//! `[pos_world_m (0..3), quat_xyzw (3..7), vel_world_m_s (7..10), omega_body_rad_s (10..13)]`.
//! Input u ∈ ℝ⁴: the rotor thrusts normalised by the maximum rotor thrust, f_i = u_i·f_max (as in
//! `data_driven_mpc`, whose inputs are thrust fractions in [0, 1]).
//!
//! Dynamics (Hamilton quaternion, q = (x, y, z, w)):
//! ṗ = v, q̇ = ½ q ⊗ (ω, 0), v̇ = R(q) e_z Σf/m − g e_z (+ drag), ω̇ = J⁻¹(G f − ω × Jω),
//! where G is the moment part of the simulator's allocation matrix (rows y_i, −x_i,
//! s_i k_m/k_η). R(q) is the usual polynomial rotation formula, exactly as in the simulator
//! (for a non-unit q it is not orthogonal; the SQP iterates stay close to unit norm).

use nalgebra::{SMatrix, SVector, Vector3};
use taco_sim::dynamics::VehicleState;
use taco_sim::params::{GRAVITY_M_S2, VehicleParams};

/// Number of model states.
pub const NX: usize = 13;
/// Number of model inputs.
pub const NU: usize = 4;

/// Model state vector (layout in the module docs).
pub type StateVec = SVector<f64, NX>;
/// Model input vector: normalised rotor thrusts.
pub type InputVec = SVector<f64, NU>;
/// ∂f/∂x or ∂x⁺/∂x.
pub type JacX = SMatrix<f64, NX, NX>;
/// ∂f/∂u or ∂x⁺/∂u.
pub type JacU = SMatrix<f64, NX, NU>;

/// Offsets of the state blocks in [`StateVec`].
pub const IDX_POS: usize = 0;
pub const IDX_QUAT: usize = 3;
pub const IDX_VEL: usize = 7;
pub const IDX_OMEGA: usize = 10;

/// The 13-state model with the constants it needs, built from [`VehicleParams`].
#[derive(Debug, Clone)]
pub struct NominalModel {
    pub mass_kg: f64,
    pub inertia_body_kg_m2: [f64; 3],
    /// Maximum thrust of one rotor, k_η Ω_max², N (the input scale).
    pub max_rotor_thrust_n: f64,
    /// Minimum thrust of one rotor, k_η Ω_min², N.
    pub min_rotor_thrust_n: f64,
    /// Moment rows of the allocation matrix, N·m per N of rotor thrust.
    moment_per_thrust_m: SMatrix<f64, 3, NU>,
    /// Linear rotor drag coefficients at hover rotor speed: 4 Ω_hover (k_d, k_z) / m, 1/s
    /// (zero unless [`with_rotor_drag`](Self::with_rotor_drag)).
    drag_xy_per_s: f64,
    drag_z_per_s: f64,
}

impl NominalModel {
    /// Builds the model from the simulator's parameters (validated by the caller).
    pub fn new(params: &VehicleParams) -> Self {
        let alloc = params.rotor_thrust_to_thrust_moment();
        let moment_per_thrust_m = SMatrix::<f64, 3, NU>::from_fn(|r, c| alloc[(r + 1, c)]);
        Self {
            mass_kg: params.mass_kg,
            inertia_body_kg_m2: params.inertia_body_kg_m2,
            max_rotor_thrust_n: params.k_eta * params.rotor_speed_max_rad_s.powi(2),
            min_rotor_thrust_n: params.k_eta * params.rotor_speed_min_rad_s.powi(2),
            moment_per_thrust_m,
            drag_xy_per_s: 0.0,
            drag_z_per_s: 0.0,
        }
    }

    /// Adds the simulator's rotor drag ("H force", `rotorpy.md` §2 item 5) linearised at the
    /// hover rotor speed: body-frame force −4 Ω_h diag(k_d, k_d, k_z) Rᵀ v. Its moment vanishes
    /// for a symmetric rotor layout and its dependence on ω × r_i is neglected.
    pub fn with_rotor_drag(mut self, params: &VehicleParams) -> Self {
        if params.aero {
            let w = params.hover_rotor_speed_rad_s();
            self.drag_xy_per_s = 4.0 * w * params.k_d / params.mass_kg;
            self.drag_z_per_s = 4.0 * w * params.k_z / params.mass_kg;
        }
        self
    }

    /// Normalised lower input bound f_min / f_max.
    pub fn input_min(&self) -> f64 {
        self.min_rotor_thrust_n / self.max_rotor_thrust_n
    }

    /// Continuous-time derivative ẋ = f(x, u).
    pub fn derivative(&self, x: &StateVec, u: &InputVec) -> StateVec {
        let (q, v, w) = parts(x);
        let [qx, qy, qz, qw] = q;
        let b3 = body_z(&q);
        let thrust_n = self.max_rotor_thrust_n * u.sum();
        let a_t = thrust_n / self.mass_kg;
        let drag = self.drag_acc(&b3, &v);
        let f = u * self.max_rotor_thrust_n;
        let m = self.moment_per_thrust_m * f;
        let j = self.inertia_body_kg_m2;
        let mut d = StateVec::zeros();
        d.fixed_rows_mut::<3>(IDX_POS).copy_from(&v);
        d[IDX_QUAT] = 0.5 * (qw * w[0] + qy * w[2] - qz * w[1]);
        d[IDX_QUAT + 1] = 0.5 * (qw * w[1] + qz * w[0] - qx * w[2]);
        d[IDX_QUAT + 2] = 0.5 * (qw * w[2] + qx * w[1] - qy * w[0]);
        d[IDX_QUAT + 3] = -0.5 * (qx * w[0] + qy * w[1] + qz * w[2]);
        for k in 0..3 {
            d[IDX_VEL + k] = b3[k] * a_t + drag[k];
        }
        d[IDX_VEL + 2] -= GRAVITY_M_S2;
        d[IDX_OMEGA] = (m[0] + (j[1] - j[2]) * w[1] * w[2]) / j[0];
        d[IDX_OMEGA + 1] = (m[1] + (j[2] - j[0]) * w[2] * w[0]) / j[1];
        d[IDX_OMEGA + 2] = (m[2] + (j[0] - j[1]) * w[0] * w[1]) / j[2];
        d
    }

    /// Drag acceleration −(c_xy v + (c_z − c_xy) b3 (b3·v)), i.e. −R diag(c_xy, c_xy, c_z) Rᵀ v.
    fn drag_acc(&self, b3: &Vector3<f64>, v: &Vector3<f64>) -> Vector3<f64> {
        -(v * self.drag_xy_per_s + b3 * ((self.drag_z_per_s - self.drag_xy_per_s) * b3.dot(v)))
    }

    /// Analytic Jacobians (∂f/∂x, ∂f/∂u) at (x, u).
    pub fn jacobians(&self, x: &StateVec, u: &InputVec) -> (JacX, JacU) {
        let (q, v, w) = parts(x);
        let [qx, qy, qz, qw] = q;
        let b3 = body_z(&q);
        let db3 = body_z_jacobian(&q);
        let a_t = self.max_rotor_thrust_n * u.sum() / self.mass_kg;
        let j = self.inertia_body_kg_m2;
        let mut a = JacX::zeros();
        // ṗ = v
        for k in 0..3 {
            a[(IDX_POS + k, IDX_VEL + k)] = 1.0;
        }
        // q̇ = ½ Ω(ω) q and q̇ = ½ Ξ(q) ω
        let h = 0.5;
        let dq_dq = [
            [0.0, w[2], -w[1], w[0]],
            [-w[2], 0.0, w[0], w[1]],
            [w[1], -w[0], 0.0, w[2]],
            [-w[0], -w[1], -w[2], 0.0],
        ];
        let dq_dw = [[qw, -qz, qy], [qz, qw, -qx], [-qy, qx, qw], [-qx, -qy, -qz]];
        for r in 0..4 {
            for c in 0..4 {
                a[(IDX_QUAT + r, IDX_QUAT + c)] = h * dq_dq[r][c];
            }
            for c in 0..3 {
                a[(IDX_QUAT + r, IDX_OMEGA + c)] = h * dq_dw[r][c];
            }
        }
        // v̇ = b3(q) a_T + drag(q, v) − g e_z
        let dc = self.drag_z_per_s - self.drag_xy_per_s;
        let b3v = b3.dot(&v);
        // ∂(b3·v)/∂q = vᵀ ∂b3/∂q
        let db3v = v.transpose() * db3;
        for r in 0..3 {
            for c in 0..4 {
                a[(IDX_VEL + r, IDX_QUAT + c)] =
                    db3[(r, c)] * a_t - dc * (db3[(r, c)] * b3v + b3[r] * db3v[c]);
            }
            for c in 0..3 {
                let id = if r == c { self.drag_xy_per_s } else { 0.0 };
                a[(IDX_VEL + r, IDX_VEL + c)] = -(id + dc * b3[r] * b3[c]);
            }
        }
        // ω̇ = J⁻¹(G f − ω × Jω)
        let (o, p) = (IDX_OMEGA, IDX_OMEGA);
        a[(o, p + 1)] = (j[1] - j[2]) * w[2] / j[0];
        a[(o, p + 2)] = (j[1] - j[2]) * w[1] / j[0];
        a[(o + 1, p)] = (j[2] - j[0]) * w[2] / j[1];
        a[(o + 1, p + 2)] = (j[2] - j[0]) * w[0] / j[1];
        a[(o + 2, p)] = (j[0] - j[1]) * w[1] / j[2];
        a[(o + 2, p + 1)] = (j[0] - j[1]) * w[0] / j[2];
        let mut b = JacU::zeros();
        let s = self.max_rotor_thrust_n;
        for c in 0..NU {
            for r in 0..3 {
                b[(IDX_VEL + r, c)] = b3[r] * s / self.mass_kg;
                b[(IDX_OMEGA + r, c)] = self.moment_per_thrust_m[(r, c)] * s / j[r];
            }
        }
        (a, b)
    }

    /// Entries of ∂x⁺/∂x that can be non-zero for some state and input: the reachability
    /// closure (x_j influences x_i through a chain of the dynamics) of the continuous
    /// Jacobian's pattern at a generic point, plus the identity. Every other entry of an RK4
    /// sensitivity is exactly zero, so the QP leaves it out of its sparsity pattern.
    pub fn discrete_a_pattern(&self) -> [[bool; NX]; NX] {
        let mut x = StateVec::from_fn(|i, _| 0.1 + 0.37 * i as f64);
        normalise_quat(&mut x);
        let (a, _) = self.jacobians(&x, &InputVec::new(0.3, 0.45, 0.6, 0.2));
        let mut m = [[false; NX]; NX];
        for (i, row) in m.iter_mut().enumerate() {
            for (j, e) in row.iter_mut().enumerate() {
                *e = i == j || a[(i, j)] != 0.0;
            }
        }
        loop {
            let mut next = m;
            for i in 0..NX {
                for j in 0..NX {
                    if !next[i][j] {
                        next[i][j] = (0..NX).any(|k| m[i][k] && a[(k, j)] != 0.0);
                    }
                }
            }
            if next == m {
                return m;
            }
            m = next;
        }
    }

    /// x after `h_s` seconds with u held, by `steps` classical RK4 steps.
    pub fn rk4(&self, x: &StateVec, u: &InputVec, h_s: f64, steps: u32) -> StateVec {
        let dt = h_s / f64::from(steps.max(1));
        let mut y = *x;
        for _ in 0..steps.max(1) {
            let k1 = self.derivative(&y, u);
            let k2 = self.derivative(&(y + k1 * (0.5 * dt)), u);
            let k3 = self.derivative(&(y + k2 * (0.5 * dt)), u);
            let k4 = self.derivative(&(y + k3 * dt), u);
            y += (k1 + (k2 + k3) * 2.0 + k4) * (dt / 6.0);
        }
        y
    }

    /// [`rk4`](Self::rk4) and its exact sensitivities (∂x⁺/∂x, ∂x⁺/∂u), propagated through the
    /// RK4 stages: for stage input y_s(x, u), ∂k_s = A(y_s) ∂y_s + B(y_s) ∂u.
    pub fn rk4_with_sensitivities(
        &self,
        x: &StateVec,
        u: &InputVec,
        h_s: f64,
        steps: u32,
    ) -> (StateVec, JacX, JacU) {
        let n = steps.max(1);
        let dt = h_s / f64::from(n);
        let mut y = *x;
        let mut sx = JacX::identity();
        let mut su = JacU::zeros();
        for _ in 0..n {
            let stage = |ys: &StateVec, dys_x: &JacX, dys_u: &JacU| {
                let k = self.derivative(ys, u);
                let (a, b) = self.jacobians(ys, u);
                (k, a * dys_x, a * dys_u + b)
            };
            let (k1, k1x, k1u) = stage(&y, &sx, &su);
            let (k2, k2x, k2u) = stage(
                &(y + k1 * (0.5 * dt)),
                &(sx + k1x * (0.5 * dt)),
                &(su + k1u * (0.5 * dt)),
            );
            let (k3, k3x, k3u) = stage(
                &(y + k2 * (0.5 * dt)),
                &(sx + k2x * (0.5 * dt)),
                &(su + k2u * (0.5 * dt)),
            );
            let (k4, k4x, k4u) = stage(&(y + k3 * dt), &(sx + k3x * dt), &(su + k3u * dt));
            let w = dt / 6.0;
            y += (k1 + (k2 + k3) * 2.0 + k4) * w;
            sx += (k1x + (k2x + k3x) * 2.0 + k4x) * w;
            su += (k1u + (k2u + k3u) * 2.0 + k4u) * w;
        }
        (y, sx, su)
    }
}

/// (quat_xyzw, vel, omega) of a model state.
fn parts(x: &StateVec) -> ([f64; 4], Vector3<f64>, Vector3<f64>) {
    (
        [
            x[IDX_QUAT],
            x[IDX_QUAT + 1],
            x[IDX_QUAT + 2],
            x[IDX_QUAT + 3],
        ],
        x.fixed_rows::<3>(IDX_VEL).into_owned(),
        x.fixed_rows::<3>(IDX_OMEGA).into_owned(),
    )
}

/// Third column of R(q), the body z axis in the world frame.
fn body_z(q: &[f64; 4]) -> Vector3<f64> {
    let [x, y, z, w] = *q;
    Vector3::new(
        2.0 * (x * z + y * w),
        2.0 * (y * z - x * w),
        1.0 - 2.0 * (x * x + y * y),
    )
}

/// ∂(R(q) e_z)/∂q, columns in x, y, z, w order.
fn body_z_jacobian(q: &[f64; 4]) -> SMatrix<f64, 3, 4> {
    let [x, y, z, w] = *q;
    SMatrix::<f64, 3, 4>::new(
        2.0 * z,
        2.0 * w,
        2.0 * x,
        2.0 * y,
        -2.0 * w,
        2.0 * z,
        2.0 * y,
        -2.0 * x,
        -4.0 * x,
        -4.0 * y,
        0.0,
        0.0,
    )
}

/// The simulator's state as a model state (rotor speeds dropped).
pub fn state_vec(s: &VehicleState) -> StateVec {
    let mut x = StateVec::zeros();
    for k in 0..3 {
        x[IDX_POS + k] = s.pos_world_m[k];
        x[IDX_VEL + k] = s.vel_world_m_s[k];
        x[IDX_OMEGA + k] = s.omega_body_rad_s[k];
    }
    for k in 0..4 {
        x[IDX_QUAT + k] = s.quat_xyzw[k];
    }
    x
}

/// The quaternion block of a model state, x, y, z, w.
pub fn quat_of(x: &StateVec) -> [f64; 4] {
    std::array::from_fn(|k| x[IDX_QUAT + k])
}

/// Flips the quaternion block of `x` if it lies in the other hemisphere than `q_ref`
/// (q and −q are the same attitude; `data_driven_mpc`'s `undo_quaternion_flip`).
pub fn align_quat(x: &mut StateVec, q_ref: &[f64; 4]) {
    let dot: f64 = (0..4).map(|k| x[IDX_QUAT + k] * q_ref[k]).sum();
    if dot < 0.0 {
        for k in 0..4 {
            x[IDX_QUAT + k] = -x[IDX_QUAT + k];
        }
    }
}

/// Renormalises the quaternion block of `x` (no-op for a zero quaternion).
pub fn normalise_quat(x: &mut StateVec) {
    let n: f64 = (0..4).map(|k| x[IDX_QUAT + k].powi(2)).sum::<f64>().sqrt();
    if n > 0.0 && n.is_finite() {
        for k in 0..4 {
            x[IDX_QUAT + k] /= n;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn model(drag: bool) -> NominalModel {
        let p = VehicleParams::crazyflie();
        let m = NominalModel::new(&p);
        if drag { m.with_rotor_drag(&p) } else { m }
    }

    fn state(q: [f64; 4], v: [f64; 3], w: [f64; 3]) -> StateVec {
        let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
        let mut x = StateVec::zeros();
        x[0] = 0.3;
        x[1] = -0.2;
        x[2] = 1.0;
        for k in 0..4 {
            x[IDX_QUAT + k] = q[k] / n;
        }
        for k in 0..3 {
            x[IDX_VEL + k] = v[k];
            x[IDX_OMEGA + k] = w[k];
        }
        x
    }

    /// Central differences of `g` around x (columns of ∂g/∂x) and u.
    fn fd<G: Fn(&StateVec, &InputVec) -> StateVec>(
        g: G,
        x: &StateVec,
        u: &InputVec,
    ) -> (JacX, JacU) {
        let eps = 1e-6;
        let mut a = JacX::zeros();
        for c in 0..NX {
            let mut xp = *x;
            let mut xm = *x;
            xp[c] += eps;
            xm[c] -= eps;
            a.set_column(c, &((g(&xp, u) - g(&xm, u)) / (2.0 * eps)));
        }
        let mut b = JacU::zeros();
        for c in 0..NU {
            let mut up = *u;
            let mut um = *u;
            up[c] += eps;
            um[c] -= eps;
            b.set_column(c, &((g(x, &up) - g(x, &um)) / (2.0 * eps)));
        }
        (a, b)
    }

    fn rel_close<const C: usize>(a: &SMatrix<f64, NX, C>, b: &SMatrix<f64, NX, C>) -> f64 {
        let scale = 1.0 + b.amax();
        (a - b).amax() / scale
    }

    #[test]
    fn discrete_pattern_has_the_expected_zeros() {
        let m = model(false);
        let pat = m.discrete_a_pattern();
        let count = pat.iter().flatten().filter(|e| **e).count();
        // p ← p (diag), v (diag), q, ω; q ← q, ω; v ← q, v (diag), ω; ω ← ω except
        // ω_z ← ω_x, ω_y (J_x = J_y: no gyroscopic yaw coupling).
        assert_eq!(count, 3 + 3 + 12 + 9 + 16 + 12 + 12 + 3 + 9 + 7);
        assert!(!pat[IDX_OMEGA][IDX_VEL] && !pat[IDX_QUAT][IDX_POS] && pat[IDX_POS][IDX_OMEGA]);
        // With drag the velocities couple through the attitude.
        let pd = model(true).discrete_a_pattern();
        assert!(pd[IDX_VEL][IDX_VEL + 1] && pd[IDX_POS][IDX_VEL + 2]);
    }

    #[test]
    fn hover_is_an_equilibrium() {
        let p = VehicleParams::crazyflie();
        let m = model(true);
        let u = InputVec::repeat(p.mass_kg * GRAVITY_M_S2 / 4.0 / m.max_rotor_thrust_n);
        let x = state([0.0, 0.0, 0.0, 1.0], [0.0; 3], [0.0; 3]);
        assert!(m.derivative(&x, &u).amax() < 1e-12);
        assert!((m.rk4(&x, &u, 0.1, 1) - x).amax() < 1e-12);
    }

    #[test]
    fn derivative_matches_the_simulator_without_drag() {
        // The simulator's 20-state derivative at rotor speeds Ω equals this model's at
        // u = k_η Ω² / f_max once rotor drag is switched off.
        use taco_sim::dynamics::{Model, StateX4};
        use taco_sim::lanes::{LANES, splat};
        let mut p = VehicleParams::crazyflie();
        p.aero = false;
        let sim = Model::new(p.clone(), 0.01, 1).unwrap();
        let m = NominalModel::new(&p);
        let rotor = [1700.0, 1800.0, 1900.0, 1750.0];
        let n = (0.1f64 * 0.1 + 0.05 * 0.05 + 0.2 * 0.2 + 0.97 * 0.97).sqrt();
        let s = VehicleState {
            pos_world_m: [0.0; 3],
            vel_world_m_s: [1.0, 0.5, -0.2],
            quat_xyzw: [0.1 / n, -0.05 / n, 0.2 / n, 0.97 / n],
            omega_body_rad_s: [0.3, -0.2, 0.5],
            rotor_rad_s: rotor,
        };
        let d = sim
            .derivative(&StateX4::from_lanes(&[s; LANES]), &rotor.map(splat))
            .lane(0);
        let u = InputVec::from_fn(|i, _| p.k_eta * rotor[i] * rotor[i] / m.max_rotor_thrust_n);
        let dm = m.derivative(&state_vec(&s), &u);
        for k in 0..3 {
            assert!((dm[IDX_VEL + k] - d.vel_world_m_s[k]).abs() < 1e-9);
            assert!((dm[IDX_OMEGA + k] - d.omega_body_rad_s[k]).abs() < 1e-6);
            assert!((dm[IDX_POS + k] - d.pos_world_m[k]).abs() < 1e-12);
        }
        for k in 0..4 {
            assert!((dm[IDX_QUAT + k] - d.quat_xyzw[k]).abs() < 1e-12);
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]
        #[test]
        fn linearisation_matches_finite_differences(
            q in prop::array::uniform4(-1.0f64..1.0),
            v in prop::array::uniform3(-3.0f64..3.0),
            w in prop::array::uniform3(-5.0f64..5.0),
            u in prop::array::uniform4(0.0f64..1.0),
            drag in any::<bool>(),
        ) {
            prop_assume!(q.iter().map(|c| c * c).sum::<f64>() > 0.05);
            let m = model(drag);
            let x = state(q, v, w);
            let u = InputVec::from(u);
            // Continuous Jacobians.
            let (a, b) = m.jacobians(&x, &u);
            let (a_fd, b_fd) = fd(|x, u| m.derivative(x, u), &x, &u);
            prop_assert!(rel_close(&a, &a_fd) < 1e-6, "A {a} vs {a_fd}");
            prop_assert!(rel_close(&b, &b_fd) < 1e-6, "B {b} vs {b_fd}");
            // Discrete RK4 sensitivities over one 0.1 s shooting interval, 1 and 2 steps.
            let pattern = m.discrete_a_pattern();
            for steps in [1, 2] {
                let (xn, ad, bd) = m.rk4_with_sensitivities(&x, &u, 0.1, steps);
                for r in 0..NX {
                    for c in 0..NX {
                        prop_assert!(pattern[r][c] || ad[(r, c)] == 0.0, "A[{r},{c}] outside the pattern");
                    }
                }
                prop_assert!((xn - m.rk4(&x, &u, 0.1, steps)).amax() < 1e-12);
                let (ad_fd, bd_fd) = fd(|x, u| m.rk4(x, u, 0.1, steps), &x, &u);
                prop_assert!(rel_close(&ad, &ad_fd) < 1e-5, "Ad {ad} vs {ad_fd}");
                prop_assert!(rel_close(&bd, &bd_fd) < 1e-5, "Bd {bd} vs {bd_fd}");
            }
        }
    }
}
