//! Trajectory adaptation (TACO §IV-C): gradient steps on the predicted cost of a polynomial
//! trajectory, taken inside the null space of its constraints so that waypoints, C⁴
//! continuity and the end conditions stay exactly as given.
//!
//! Parameterisation (see `taco_sim::traj::minsnap` for the scaling): per axis a, the
//! segment-normalised coefficients are ĉ_a(z_a) = ĉ_a⁰ + N z_a with N an orthonormal basis of
//! ker A, A the MinSnap constraint matrix of the segment durations (positions at every knot,
//! C⁴ at interior knots, v/a/j at both ends). Hence A ĉ(z) = A ĉ⁰ for every z.
//!
//! Objective: Σ_k J_k, J_k = wᵀ F̂(g, o_k, τ̄_k) at t_k = t₀ + k·Δ (k = 0, 1, … while
//! t_k < T). o₀ is the vehicle's observed state and τ̄₀ is relative to its position; for k ≥ 1
//! the vehicle is assumed on the reference: velocity ṗ(t_k), and the attitude and body rates
//! that differential flatness implies (Mellinger & Kumar, ICRA 2011, §III) from p̈, p⃛ and yaw.
//! τ̄_k and ṗ(t_k) are linear in ĉ (sample matrices Φ), so their gradient is exact:
//! ∇_{z_a} = Nᵀ Σ_k (Σ_j Φ_{k,j}ᵀ ∂J_k/∂τ̄_{k,j,a} − [k≥1] Φ_{t_k}ᵀ Σ_j ∂J_k/∂τ̄_{k,j,a}
//! \+ [k≥1] Φ̇_{t_k}ᵀ ∂J_k/∂v_{k,a}). The attitude and body rates are held fixed within a
//! step (re-evaluated at every step).
//!
//! Each step is z ← z − η ∇_z, shortened to at most `max_step_m` (Euclidean norm over all
//! axes). The iterate with the lowest predicted cost is returned, so the result is never
//! predicted worse than the input.

use nalgebra::{DMatrix, DVector, Matrix3, UnitQuaternion, Vector3};
use taco_core::layout::{FULL_INPUT_DIM, LOOKAHEAD_DT_S, LOOKAHEAD_POINTS, OBS_DIM};
use taco_core::{FieldError, NUM_GAINS, NUM_MEASURES, Observation};
use taco_sim::params::GRAVITY_M_S2;
use taco_sim::traj::{
    MinSnapError, PiecewisePolynomial, Trajectory, normalised_coefficients, null_space_basis,
    piecewise_from_normalised, sample_matrix_on,
};

/// Offset of v in a Full model row (after the gains).
const VEL_OFFSET: usize = NUM_GAINS;
/// Offset of τ̄ in a Full model row: gains (8) + o (10).
const TAU_OFFSET: usize = NUM_GAINS + OBS_DIM;

/// Something that returns the cost J = wᵀF̂(x) of model rows and its gradient ∂J/∂x.
pub trait CostGradient {
    type Error: std::error::Error + Send + Sync + 'static;
    /// `x`: `rows` rows of [`FULL_INPUT_DIM`] values, `w`: `rows` × 8 weights. Returns J per row
    /// and ∂J/∂x (rows × [`FULL_INPUT_DIM`], row-major).
    fn cost_grad(
        &mut self,
        x: &[f32],
        w: &[f32],
        rows: usize,
    ) -> Result<(Vec<f32>, Vec<f32>), Self::Error>;
}

/// Step settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdaptConfig {
    pub steps: usize,
    /// η, m² per unit of cost gradient (z is in metres).
    pub step_size: f64,
    pub max_step_m: f64,
    pub eval_period_s: f64,
}

impl Default for AdaptConfig {
    fn default() -> Self {
        Self {
            steps: 20,
            step_size: 0.05,
            max_step_m: 0.05,
            eval_period_s: 0.5,
        }
    }
}

/// Largest number of evaluation times t_k.
pub const MAX_EVALUATION_POINTS: usize = 4096;
/// Largest number of steps.
pub const MAX_STEPS: usize = 1000;

/// The trajectory to adapt and what it is flown with.
#[derive(Debug, Clone, PartialEq)]
pub struct AdaptProblem {
    pub trajectory: PiecewisePolynomial,
    /// The vehicle at `start_time_s`; `pos_world_m` is required.
    pub obs: Observation,
    pub start_time_s: f64,
    pub gains: [f64; NUM_GAINS],
    pub weights: [f64; NUM_MEASURES],
}

/// The adapted trajectory and how the predicted cost evolved.
#[derive(Debug, Clone, PartialEq)]
pub struct Adapted {
    pub trajectory: PiecewisePolynomial,
    pub initial_cost: f64,
    pub final_cost: f64,
    /// Σ_k J_k before each step.
    pub cost_per_step: Vec<f64>,
    pub evaluation_points: usize,
    /// max |Aĉ_out − Aĉ_in| / max(1, |Aĉ_in|) over rows and axes, on the returned polynomial.
    pub max_constraint_residual: f64,
    /// ‖∇_z Σ_k J_k‖ at the input trajectory (0 when no step was taken).
    pub first_gradient_norm: f64,
}

/// Why adaptation failed; `field` names the offending input.
#[derive(Debug, thiserror::Error)]
pub enum AdaptError<E: std::error::Error + 'static> {
    #[error("invalid argument `{}`: {}", .0.field, .0.msg)]
    InvalidArgument(FieldError),
    #[error("cost gradient failed: {0}")]
    Gradient(#[source] E),
    #[error("{0}")]
    Internal(String),
}

fn invalid<E: std::error::Error>(field: &str, msg: impl Into<String>) -> AdaptError<E> {
    AdaptError::InvalidArgument(FieldError::new(field, msg))
}

/// Attitude (world_from_body) and body rates of a vehicle flying the flat outputs
/// (acceleration, jerk, yaw, yaw rate): z_b ∥ p̈ + g e₃ (Mellinger & Kumar 2011, eq. 6–9).
pub fn flat_attitude(
    acc_world_m_s2: [f64; 3],
    jerk_world_m_s3: [f64; 3],
    yaw_rad: f64,
    yaw_rate_rad_s: f64,
) -> ([f64; 4], [f64; 3]) {
    let t = Vector3::new(
        acc_world_m_s2[0],
        acc_world_m_s2[1],
        acc_world_m_s2[2] + GRAVITY_M_S2,
    );
    let t_norm = t.norm().max(1e-6);
    let z_b = t / t_norm;
    let x_c = Vector3::new(yaw_rad.cos(), yaw_rad.sin(), 0.0);
    let y_b = z_b.cross(&x_c);
    let y_b = if y_b.norm() < 1e-9 {
        Vector3::y()
    } else {
        y_b.normalize()
    };
    let x_b = y_b.cross(&z_b);
    let r = Matrix3::from_columns(&[x_b, y_b, z_b]);
    let q = UnitQuaternion::from_matrix(&r);
    let j = Vector3::from(jerk_world_m_s3);
    // h_ω = (p⃛ − (z_b·p⃛) z_b) / |t|; p = −h_ω·y_b, q = h_ω·x_b, r = ψ̇ e₃·z_b.
    let h = (j - z_b * z_b.dot(&j)) / t_norm;
    let omega = [-h.dot(&y_b), h.dot(&x_b), yaw_rate_rad_s * z_b.z];
    let qc = q.quaternion().coords; // (i, j, k, w)
    ([qc.x, qc.y, qc.z, qc.w], omega)
}

/// Per-step linear maps of one evaluation time t_k.
struct EvalPoint {
    /// Rows: the 21 lookahead times t_k + 0.05 j → position.
    phi_look: DMatrix<f64>,
    /// Position, velocity, acceleration, jerk at t_k (1 row each).
    phi_pos: DMatrix<f64>,
    phi_vel: DMatrix<f64>,
    phi_acc: DMatrix<f64>,
    phi_jerk: DMatrix<f64>,
    t_s: f64,
}

/// One vector per axis x, y, z.
type PerAxis = [DVector<f64>; 3];

/// Σ_k J_k and its gradient in null-space coordinates z (one batched `cost_grad` call).
struct Objective<'a> {
    points: Vec<EvalPoint>,
    c0: [DVector<f64>; 3],
    n: DMatrix<f64>,
    gains: [f64; NUM_GAINS],
    obs: Observation,
    pos0: [f64; 3],
    trajectory: &'a PiecewisePolynomial,
    w32: Vec<f32>,
    x: Vec<f32>,
}

impl Objective<'_> {
    fn eval<G: CostGradient>(
        &mut self,
        grad: &mut G,
        z: &[DVector<f64>; 3],
        want_gradient: bool,
    ) -> Result<(f64, PerAxis), AdaptError<G::Error>> {
        let k_points = self.points.len();
        let c: [DVector<f64>; 3] = std::array::from_fn(|ax| &self.c0[ax] + &self.n * &z[ax]);
        // Rows [g | v q ω | τ̄] for every t_k.
        for (k, p) in self.points.iter().enumerate() {
            let row = &mut self.x[k * FULL_INPUT_DIM..(k + 1) * FULL_INPUT_DIM];
            for (dst, g) in row[..NUM_GAINS].iter_mut().zip(&self.gains) {
                *dst = *g as f32;
            }
            let at = |phi: &DMatrix<f64>, ax: usize| (phi * &c[ax])[0];
            let (vel, quat, omega, origin) = if k == 0 {
                (
                    self.obs.vel_world_m_s,
                    self.obs.quat_xyzw,
                    self.obs.omega_body_rad_s,
                    self.pos0,
                )
            } else {
                let yaw_ref = self.trajectory.eval(p.t_s);
                let (q, w) = flat_attitude(
                    std::array::from_fn(|ax| at(&p.phi_acc, ax)),
                    std::array::from_fn(|ax| at(&p.phi_jerk, ax)),
                    yaw_ref.yaw_rad,
                    yaw_ref.yaw_rate_rad_s,
                );
                (
                    std::array::from_fn(|ax| at(&p.phi_vel, ax)),
                    q,
                    w,
                    std::array::from_fn(|ax| at(&p.phi_pos, ax)),
                )
            };
            let obs_row = vel.iter().chain(&quat).chain(&omega);
            for (dst, v) in row[VEL_OFFSET..TAU_OFFSET].iter_mut().zip(obs_row) {
                *dst = *v as f32;
            }
            let look: [DVector<f64>; 3] = std::array::from_fn(|ax| &p.phi_look * &c[ax]);
            for j in 0..LOOKAHEAD_POINTS {
                for ax in 0..3 {
                    row[TAU_OFFSET + 3 * j + ax] = (look[ax][j] - origin[ax]) as f32;
                }
            }
        }
        let (costs, dx) = grad
            .cost_grad(&self.x, &self.w32, k_points)
            .map_err(AdaptError::Gradient)?;
        if costs.len() != k_points || dx.len() != k_points * FULL_INPUT_DIM {
            return Err(AdaptError::Internal(format!(
                "cost gradient returned {} costs and {} gradient values for {k_points} rows",
                costs.len(),
                dx.len()
            )));
        }
        let total_cost: f64 = costs.iter().map(|&c| f64::from(c)).sum();
        if !total_cost.is_finite() || dx.iter().any(|v| !v.is_finite()) {
            return Err(AdaptError::Internal(
                "the predicted cost or its gradient is not finite".into(),
            ));
        }
        let dim_z = self.n.ncols();
        if !want_gradient {
            return Ok((total_cost, std::array::from_fn(|_| DVector::zeros(dim_z))));
        }
        // ∇_ĉ per axis, then project onto the null space.
        let mut g_c: [DVector<f64>; 3] = std::array::from_fn(|_| DVector::zeros(self.c0[0].len()));
        for (k, p) in self.points.iter().enumerate() {
            let row = &dx[k * FULL_INPUT_DIM..(k + 1) * FULL_INPUT_DIM];
            for (ax, g) in g_c.iter_mut().enumerate() {
                let d_tau = DVector::from_iterator(
                    LOOKAHEAD_POINTS,
                    (0..LOOKAHEAD_POINTS).map(|j| f64::from(row[TAU_OFFSET + 3 * j + ax])),
                );
                *g += p.phi_look.tr_mul(&d_tau);
                if k > 0 {
                    *g -= p.phi_pos.row(0).transpose() * d_tau.sum();
                    *g += p.phi_vel.row(0).transpose() * f64::from(row[VEL_OFFSET + ax]);
                }
            }
        }
        Ok((
            total_cost,
            std::array::from_fn(|ax| self.n.tr_mul(&g_c[ax])),
        ))
    }
}

/// Runs `cfg.steps` projected gradient steps; see the module docs.
/// Everything fixed during adaptation.
struct Setup<'a> {
    objective: Objective<'a>,
    a: DMatrix<f64>,
    b0: [DVector<f64>; 3],
    durations: Vec<f64>,
    yaw: Vec<[f64; 8]>,
}

fn setup<'a, E: std::error::Error>(
    problem: &'a AdaptProblem,
    cfg: &AdaptConfig,
) -> Result<Setup<'a>, AdaptError<E>> {
    let AdaptProblem {
        trajectory,
        obs,
        start_time_s,
        gains,
        weights,
    } = problem;
    if cfg.steps > MAX_STEPS {
        return Err(invalid(
            "steps",
            format!("{} exceeds the limit of {MAX_STEPS}", cfg.steps),
        ));
    }
    for (name, v) in [
        ("step_size", cfg.step_size),
        ("max_step_m", cfg.max_step_m),
        ("eval_period_s", cfg.eval_period_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(invalid(
                name,
                format!("must be finite and positive, got {v}"),
            ));
        }
    }
    let total = trajectory.total_duration_s();
    if !(start_time_s.is_finite() && *start_time_s >= 0.0 && *start_time_s < total) {
        return Err(invalid(
            "start_time_s",
            format!("must be in [0, {total}) (the trajectory's duration), got {start_time_s}"),
        ));
    }
    let pos0 = obs
        .pos_world_m
        .ok_or_else(|| invalid("state.position_world_m", "required for adaptation"))?;
    let k_points = ((total - start_time_s) / cfg.eval_period_s).ceil() as usize;
    let k_points = k_points.max(1);
    if k_points > MAX_EVALUATION_POINTS {
        return Err(invalid(
            "eval_period_s",
            format!(
                "{k_points} evaluation times exceed the limit of {MAX_EVALUATION_POINTS}; \
                 use a longer period"
            ),
        ));
    }
    if let Some(k) = weights.iter().position(|w| !w.is_finite()) {
        return Err(invalid(&format!("weights[{k}]"), "not finite"));
    }

    let durations = trajectory.durations_s().to_vec();
    let a = taco_sim::traj::minsnap::constraint_matrix(&durations);
    let n = null_space_basis(&a).map_err(|e| match e {
        MinSnapError::RankDeficient => invalid(
            "trajectory",
            "its constraint matrix is rank deficient (a single piece has no free \
             directions only if it has fewer than 8 coefficients; check the durations)",
        ),
        other => AdaptError::Internal(other.to_string()),
    })?;
    let c0 = normalised_coefficients(trajectory);
    let yaw: Vec<[f64; 8]> = trajectory.coeffs().iter().map(|s| s[3]).collect();
    let b0: [DVector<f64>; 3] = std::array::from_fn(|ax| &a * &c0[ax]);

    let points: Vec<EvalPoint> = (0..k_points)
        .map(|k| {
            let t = start_time_s + k as f64 * cfg.eval_period_s;
            let look: Vec<f64> = (0..LOOKAHEAD_POINTS)
                .map(|j| t + j as f64 * LOOKAHEAD_DT_S)
                .collect();
            EvalPoint {
                phi_look: sample_matrix_on(trajectory, &look, 0),
                phi_pos: sample_matrix_on(trajectory, &[t], 0),
                phi_vel: sample_matrix_on(trajectory, &[t], 1),
                phi_acc: sample_matrix_on(trajectory, &[t], 2),
                phi_jerk: sample_matrix_on(trajectory, &[t], 3),
                t_s: t,
            }
        })
        .collect();
    let w32: Vec<f32> = (0..k_points)
        .flat_map(|_| weights.iter().map(|&w| w as f32))
        .collect();

    let objective = Objective {
        points,
        c0,
        n,
        gains: *gains,
        obs: *obs,
        pos0,
        trajectory,
        w32,
        x: vec![0f32; k_points * FULL_INPUT_DIM],
    };
    Ok(Setup {
        objective,
        a,
        b0,
        durations,
        yaw,
    })
}

pub fn adapt<G: CostGradient>(
    grad: &mut G,
    problem: &AdaptProblem,
    cfg: &AdaptConfig,
) -> Result<Adapted, AdaptError<G::Error>> {
    let Setup {
        mut objective,
        a,
        b0,
        durations,
        yaw,
    } = setup(problem, cfg)?;
    let dim_z = objective.n.ncols();
    let mut z: [DVector<f64>; 3] = std::array::from_fn(|_| DVector::zeros(dim_z));
    let mut best: Option<(f64, [DVector<f64>; 3])> = None;
    let mut cost_per_step = Vec::with_capacity(cfg.steps);
    let mut first_gradient_norm = 0.0;
    for step in 0..=cfg.steps {
        let (total_cost, g_z) = objective.eval(grad, &z, step < cfg.steps)?;
        if best.as_ref().is_none_or(|(b, _)| total_cost < *b) {
            best = Some((total_cost, z.clone()));
        }
        if step == cfg.steps {
            break;
        }
        cost_per_step.push(total_cost);
        let norm = g_z.iter().map(|g| g.norm_squared()).sum::<f64>().sqrt();
        if step == 0 {
            first_gradient_norm = norm;
        }
        if norm == 0.0 {
            break;
        }
        let scale = cfg.step_size.min(cfg.max_step_m / norm);
        for ax in 0..3 {
            z[ax] -= &g_z[ax] * scale;
        }
    }
    let n = &objective.n;
    let (final_cost, z_best) = best.ok_or_else(|| AdaptError::Internal("no iterate".into()))?;
    let c_out: [DVector<f64>; 3] = std::array::from_fn(|ax| &objective.c0[ax] + n * &z_best[ax]);
    let out = piecewise_from_normalised(&durations, &c_out, &yaw)
        .map_err(|e| AdaptError::Internal(e.to_string()))?;
    // Residual on what is returned (after the conversion to physical coefficients).
    let c_back = normalised_coefficients(&out);
    let mut residual = 0f64;
    for ax in 0..3 {
        let b = &a * &c_back[ax];
        for (bo, bi) in b.iter().zip(b0[ax].iter()) {
            residual = residual.max((bo - bi).abs() / bi.abs().max(1.0));
        }
    }
    Ok(Adapted {
        trajectory: out,
        initial_cost: cost_per_step.first().copied().unwrap_or(final_cost),
        final_cost,
        cost_per_step,
        evaluation_points: objective.points.len(),
        max_constraint_residual: residual,
        first_gradient_norm,
    })
}

#[cfg(test)]
mod tests {
    use taco_sim::traj::MinSnap;

    use super::*;

    /// J = Σ_{j,a} (τ̄_{j,a} − r_a)² + α Σ_a v_a²: smooth, with an exact gradient.
    struct Quadratic {
        target: [f64; 3],
        alpha: f64,
        calls: usize,
    }

    impl CostGradient for Quadratic {
        type Error = std::convert::Infallible;
        fn cost_grad(
            &mut self,
            x: &[f32],
            _w: &[f32],
            rows: usize,
        ) -> Result<(Vec<f32>, Vec<f32>), Self::Error> {
            self.calls += 1;
            let mut costs = vec![0f32; rows];
            let mut g = vec![0f32; x.len()];
            for r in 0..rows {
                let row = &x[r * FULL_INPUT_DIM..(r + 1) * FULL_INPUT_DIM];
                let gr = &mut g[r * FULL_INPUT_DIM..(r + 1) * FULL_INPUT_DIM];
                let mut c = 0f64;
                for j in 0..LOOKAHEAD_POINTS {
                    for a in 0..3 {
                        let i = TAU_OFFSET + 3 * j + a;
                        let d = f64::from(row[i]) - self.target[a];
                        c += d * d;
                        gr[i] = (2.0 * d) as f32;
                    }
                }
                for a in 0..3 {
                    let v = f64::from(row[VEL_OFFSET + a]);
                    c += self.alpha * v * v;
                    gr[VEL_OFFSET + a] = (2.0 * self.alpha * v) as f32;
                }
                costs[r] = c as f32;
            }
            Ok((costs, g))
        }
    }

    fn problem() -> AdaptProblem {
        let wps = [
            [0.0, 0.0, 1.0],
            [1.0, 0.5, 1.2],
            [2.0, -0.5, 1.0],
            [3.0, 0.0, 1.5],
        ];
        let ms = MinSnap::with_avg_speed(&wps, 1.5).unwrap();
        AdaptProblem {
            trajectory: ms.into_polynomial(),
            obs: Observation {
                vel_world_m_s: [0.0; 3],
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                omega_body_rad_s: [0.0; 3],
                pos_world_m: Some([0.0, 0.0, 1.0]),
            },
            start_time_s: 0.0,
            gains: [6.5, 6.5, 15.0, 4.0, 4.0, 9.0, 544.0, 46.64],
            weights: [1.0; NUM_MEASURES],
        }
    }

    #[test]
    fn keeps_constraints_and_lowers_the_cost() {
        let p = problem();
        let mut q = Quadratic {
            target: [0.3, 0.0, 0.0],
            alpha: 0.1,
            calls: 0,
        };
        let cfg = AdaptConfig {
            steps: 30,
            step_size: 1.0,
            max_step_m: 0.02,
            eval_period_s: 0.5,
        };
        let out = adapt(&mut q, &p, &cfg).unwrap();
        assert_eq!(q.calls, cfg.steps + 1, "one batched call per step + final");
        assert_eq!(out.cost_per_step.len(), cfg.steps);
        // Most of this cost is out of reach (the knots are fixed): it falls steadily, slowly.
        assert!(out.final_cost < out.initial_cost - 0.2, "{out:?}");
        assert!(out.cost_per_step.windows(2).all(|w| w[1] < w[0]));
        assert!(
            out.max_constraint_residual < 1e-9,
            "{}",
            out.max_constraint_residual
        );
        // Waypoints (knot positions) are unchanged; the shape is not.
        let t_end = p.trajectory.total_duration_s();
        let knots = p.trajectory.knot_times_s().to_vec();
        let mut moved = 0f64;
        for &t in &knots {
            let (a, b) = (p.trajectory.eval(t), out.trajectory.eval(t));
            for ax in 0..3 {
                assert!((a.pos_world_m[ax] - b.pos_world_m[ax]).abs() < 1e-9);
            }
        }
        for i in 0..50 {
            let t = t_end * i as f64 / 50.0;
            let (a, b) = (p.trajectory.eval(t), out.trajectory.eval(t));
            for ax in 0..3 {
                moved = moved.max((a.pos_world_m[ax] - b.pos_world_m[ax]).abs());
            }
        }
        assert!(moved > 1e-3, "the trajectory did not change");
        assert_eq!(out.trajectory.durations_s(), p.trajectory.durations_s());
        // Yaw is untouched.
        for (a, b) in p.trajectory.coeffs().iter().zip(out.trajectory.coeffs()) {
            assert_eq!(a[3], b[3]);
        }
    }

    /// The null-space gradient against central finite differences of the objective, per
    /// coordinate of z (the cost is evaluated in f32, hence h and the tolerance).
    #[test]
    fn gradient_matches_finite_differences() {
        let p = problem();
        for alpha in [0.0, 1.0] {
            let mut q = Quadratic {
                target: [0.2, -0.1, 0.05],
                alpha,
                calls: 0,
            };
            let cfg = AdaptConfig {
                eval_period_s: 0.4,
                ..AdaptConfig::default()
            };
            let mut s = setup::<std::convert::Infallible>(&p, &cfg).unwrap();
            let dim = s.objective.n.ncols();
            let z0: [DVector<f64>; 3] = std::array::from_fn(|ax| {
                DVector::from_fn(dim, |i, _| 0.01 * ((i + 3 * ax) as f64).sin())
            });
            let (_, g) = s.objective.eval(&mut q, &z0, true).unwrap();
            let h = 1e-3;
            let (mut err2, mut norm2) = (0f64, 0f64);
            for ax in 0..3 {
                for i in 0..dim {
                    let mut zp = z0.clone();
                    let mut zm = z0.clone();
                    zp[ax][i] += h;
                    zm[ax][i] -= h;
                    let jp = s.objective.eval(&mut q, &zp, false).unwrap().0;
                    let jm = s.objective.eval(&mut q, &zm, false).unwrap().0;
                    let fd = (jp - jm) / (2.0 * h);
                    err2 += (fd - g[ax][i]).powi(2);
                    norm2 += g[ax][i].powi(2);
                }
            }
            let rel = (err2 / norm2).sqrt();
            assert!(norm2 > 1e-6, "degenerate gradient");
            assert!(rel < 0.01, "alpha {alpha}: relative L2 error {rel}");
        }
    }

    #[test]
    fn flatness_of_hover_and_tilt() {
        let (q, w) = flat_attitude([0.0; 3], [0.0; 3], 0.0, 0.0);
        assert!((q[3] - 1.0).abs() < 1e-12 && w.iter().all(|v| v.abs() < 1e-12));
        // Accelerating along +x tilts the thrust axis towards +x (pitch about +y).
        let (q, _) = flat_attitude([GRAVITY_M_S2, 0.0, 0.0], [0.0; 3], 0.0, 0.0);
        let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]));
        let z_b = uq * Vector3::z();
        assert!((z_b - Vector3::new(1.0, 0.0, 1.0).normalize()).norm() < 1e-9);
        // Yaw rate maps to body z rate in hover.
        let (_, w) = flat_attitude([0.0; 3], [0.0; 3], 0.3, 0.7);
        assert!((w[2] - 0.7).abs() < 1e-12);
    }

    #[test]
    fn invalid_inputs_name_the_field() {
        let mut q = Quadratic {
            target: [0.0; 3],
            alpha: 0.0,
            calls: 0,
        };
        let field = |r: Result<Adapted, AdaptError<std::convert::Infallible>>| match r {
            Err(AdaptError::InvalidArgument(FieldError { field, .. })) => field,
            other => panic!("{other:?}"),
        };
        let cfg = AdaptConfig::default();
        let mut p = problem();
        p.start_time_s = 100.0;
        assert_eq!(field(adapt(&mut q, &p, &cfg)), "start_time_s");
        let mut p = problem();
        p.obs.pos_world_m = None;
        assert_eq!(field(adapt(&mut q, &p, &cfg)), "state.position_world_m");
        let p = problem();
        for (c, name) in [
            (
                AdaptConfig {
                    step_size: f64::NAN,
                    ..cfg
                },
                "step_size",
            ),
            (
                AdaptConfig {
                    max_step_m: 0.0,
                    ..cfg
                },
                "max_step_m",
            ),
            (
                AdaptConfig {
                    eval_period_s: -1.0,
                    ..cfg
                },
                "eval_period_s",
            ),
            (
                AdaptConfig {
                    eval_period_s: 1e-6,
                    ..cfg
                },
                "eval_period_s",
            ),
            (
                AdaptConfig {
                    steps: MAX_STEPS + 1,
                    ..cfg
                },
                "steps",
            ),
        ] {
            assert_eq!(field(adapt(&mut q, &p, &c)), name);
        }
        assert_eq!(q.calls, 0);
    }
}
