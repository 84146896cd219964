//! Minimum-snap splines through waypoints (Mellinger & Kumar, ICRA 2011), matching
//! RotorPy's `MinSnap` (degree 7 per axis, C⁴ at interior waypoints, zero v/a/j at both ends,
//! yaw ≡ 0, the v_max inequality inactive), solved in closed form by the null-space method
//! (peers.md §2.3).
//!
//! # Scaling (read this before using `A`, `N`, `c*` or `Φ`)
//!
//! Every matrix/vector here acts on **segment-normalised coefficients** ĉ: on segment i
//! (duration Δt_i, start time t_i) and axis a,
//!
//! p_i(t) = Σ_{j=0..7} ĉ_{8i+j} · s^j,   s = (t − t_i)/Δt_i ∈ [0, 1],
//!
//! so every ĉ is in metres, and the k-th time derivative is Δt_i^{−k} · d^k p/ds^k. The physical
//! (Crazyswarm / RotorPy) coefficients of τ^j, τ = t − t_i, are
//!
//! c_{8i+j} = ĉ_{8i+j} · Δt_i^{−j}   (i.e. c = D ĉ with D = [`MinSnap::physical_scale`]).
//!
//! Per axis the equality-constrained QP is min ĉᵀHĉ s.t. Aĉ = b with
//! * `A` ((6m+2) × 8m, [`MinSnap::constraint_matrix`]), rows in RotorPy's order: m segment-start
//!   positions, m segment-end positions, 4(m−1) continuity rows (v, a, j, s at each interior knot),
//!   then v(0), v(T), a(0), a(T), j(0), j(T). Continuity rows of derivative k at knot i are
//!   scaled by h^k/k!, h = min(Δt_i, Δt_{i+1}), so entries are binomials ≤ 35 times
//!   (h/Δt)^k ≤ 1; the end rows by 1/k!. Row scaling changes neither the feasible set nor the
//!   null space. `A` depends only on the durations, so it (and `N`) is identical for x, y and
//!   z; only `b` differs.
//! * `H` (8m × 8m, [`MinSnap::hessian`]) block-diagonal, Δt_i^{−7}·Ĥ with
//!   Ĥ_jk = j!/(j−4)!·k!/(k−4)!/(j+k−7): ĉᵀHĉ is the physical cost Σ_i ∫ ‖d⁴p/dt⁴‖² dt
//!   in m²/s⁷ (RotorPy's H in physical coefficients, transformed by D).
//! * `N` (8m × (2m−2), [`MinSnap::null_space`]): orthonormal basis of ker A (trailing columns
//!   of the full Householder QR of Aᵀ; equivalent to the zero-singular-value right-singular
//!   vectors up to a rotation within ker A), so every spline with the same waypoints, boundary
//!   conditions and C⁴ smoothness is ĉ(z) = ĉ* + N z, z in metres. Nᵀ H ĉ* = 0, hence J(z) = J* + zᵀ(NᵀHN)z
//!   ([`MinSnap::reduced_hessian`]).
//! * Φ ([`MinSnap::sample_matrix`]): rows mapping ĉ to the k-th derivative (physical units) at
//!   given times, so ∂τ/∂z = Φ N.

use nalgebra::{DMatrix, DVector};

use super::piecewise::{FALLING, NUM_COEFFS, PiecewisePolynomial, SegmentCoeffs};

/// Waypoints at most this far (m) from the previously kept waypoint are dropped (RotorPy keeps
/// a point only if its distance is `> 1e-1`).
pub const MIN_WAYPOINT_SPACING_M: f64 = 0.1;

/// Why a MinSnap problem could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MinSnapError {
    #[error(
        "MinSnap needs at least 2 distinct waypoints (more than {MIN_WAYPOINT_SPACING_M} m apart), got {distinct}"
    )]
    TooFewWaypoints { distinct: usize },
    #[error("waypoint {index} is not finite: {value:?}")]
    NonFiniteWaypoint { index: usize, value: [f64; 3] },
    #[error("speed {index} = {value} m/s must be finite and positive")]
    NonPositiveSpeed { index: usize, value: f64 },
    #[error("segment duration {index} = {value} s must be finite and positive")]
    NonPositiveDuration { index: usize, value: f64 },
    #[error("expected {expected} {what}, got {found}")]
    LengthMismatch {
        what: &'static str,
        expected: usize,
        found: usize,
    },
    #[error("null-space noise scale sigma = {0} m must be finite and non-negative")]
    BadSigma(f64),
    #[error("coefficients for axis {axis} are not finite")]
    NonFiniteCoefficients { axis: usize },
    #[error("the MinSnap constraint matrix is numerically rank deficient")]
    RankDeficient,
}

/// Indices of the waypoints RotorPy's rule keeps: the first, then every point farther than
/// [`MIN_WAYPOINT_SPACING_M`] from the previously kept one.
pub fn kept_waypoint_indices(waypoints_m: &[[f64; 3]]) -> Vec<usize> {
    let mut kept: Vec<usize> = Vec::with_capacity(waypoints_m.len());
    for (i, w) in waypoints_m.iter().enumerate() {
        match kept.last() {
            Some(&k) if distance_m(&waypoints_m[k], w) <= MIN_WAYPOINT_SPACING_M => {}
            _ => kept.push(i),
        }
    }
    kept
}

fn distance_m(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

fn check_waypoints(waypoints_m: &[[f64; 3]]) -> Result<(), MinSnapError> {
    for (index, w) in waypoints_m.iter().enumerate() {
        if !w.iter().all(|v| v.is_finite()) {
            return Err(MinSnapError::NonFiniteWaypoint { index, value: *w });
        }
    }
    Ok(())
}

/// Binomial coefficient C(j, k) = FALLING[k][j] / k! (exact for j ≤ 7).
fn binom(j: usize, k: usize) -> f64 {
    FALLING[k][j] / FALLING[k][k]
}

/// The per-axis constraint matrix A ((6m+2) × 8m) for the given durations, in normalised
/// coefficients (see the module docs for the row order and scaling).
pub fn constraint_matrix(durations_s: &[f64]) -> DMatrix<f64> {
    let m = durations_s.len();
    let mut a = DMatrix::zeros(6 * m + 2, NUM_COEFFS * m);
    for i in 0..m {
        a[(i, 8 * i)] = 1.0;
        for j in 0..NUM_COEFFS {
            a[(m + i, 8 * i + j)] = 1.0;
        }
    }
    for i in 0..m.saturating_sub(1) {
        let h = durations_s[i].min(durations_s[i + 1]);
        for k in 1..=4 {
            let row = 2 * m + 4 * i + (k - 1);
            let left = (h / durations_s[i]).powi(k as i32);
            let right = (h / durations_s[i + 1]).powi(k as i32);
            for j in k..NUM_COEFFS {
                a[(row, 8 * i + j)] = left * binom(j, k);
            }
            a[(row, 8 * (i + 1) + k)] = -right;
        }
    }
    let base = 6 * m - 4;
    for k in 1..=3 {
        a[(base + 2 * (k - 1), k)] = 1.0;
        for j in k..NUM_COEFFS {
            a[(base + 2 * (k - 1) + 1, 8 * (m - 1) + j)] = binom(j, k);
        }
    }
    a
}

/// The right-hand side b (6m+2) of one axis for the given (kept) waypoint coordinates.
fn constraint_rhs(coords_m: &[f64]) -> DVector<f64> {
    let m = coords_m.len() - 1;
    let mut b = DVector::zeros(6 * m + 2);
    for i in 0..m {
        b[i] = coords_m[i];
        b[m + i] = coords_m[i + 1];
    }
    b
}

/// Snap-cost Hessian H (8m × 8m) in normalised coefficients: ĉᵀHĉ = Σ_i ∫ (d⁴p/dt⁴)² dt.
pub fn snap_hessian(durations_s: &[f64]) -> DMatrix<f64> {
    let m = durations_s.len();
    let mut h = DMatrix::zeros(NUM_COEFFS * m, NUM_COEFFS * m);
    for (i, &dt) in durations_s.iter().enumerate() {
        let w = dt.powi(-7);
        for j in 4..NUM_COEFFS {
            for k in 4..NUM_COEFFS {
                h[(8 * i + j, 8 * i + k)] = w * FALLING[4][j] * FALLING[4][k] / (j + k - 7) as f64;
            }
        }
    }
    h
}

/// Valid waypoints (at least 2) and one finite, positive value per segment (`what` names the
/// values in a length error; `non_positive` builds the error for value `index`).
fn check_segments(
    waypoints_m: &[[f64; 3]],
    per_segment: &[f64],
    what: &'static str,
    non_positive: fn(usize, f64) -> MinSnapError,
) -> Result<(), MinSnapError> {
    check_waypoints(waypoints_m)?;
    if waypoints_m.len() < 2 {
        return Err(MinSnapError::TooFewWaypoints {
            distinct: waypoints_m.len(),
        });
    }
    if per_segment.len() != waypoints_m.len() - 1 {
        return Err(MinSnapError::LengthMismatch {
            what,
            expected: waypoints_m.len() - 1,
            found: per_segment.len(),
        });
    }
    match per_segment
        .iter()
        .position(|v| !(v.is_finite() && *v > 0.0))
    {
        Some(index) => Err(non_positive(index, per_segment[index])),
        None => Ok(()),
    }
}

/// A solved MinSnap problem: the optimal coefficients ĉ* per axis, the constraint data and the
/// null-space basis for trajectory adaptation, plus the ready-to-evaluate polynomial.
#[derive(Debug, Clone)]
pub struct MinSnap {
    waypoints_m: Vec<[f64; 3]>,
    durations_s: Vec<f64>,
    constraints: DMatrix<f64>,
    rhs: [DVector<f64>; 3],
    hessian: DMatrix<f64>,
    null_space: DMatrix<f64>,
    coeffs: [DVector<f64>; 3],
    poly: PiecewisePolynomial,
}

impl MinSnap {
    /// RotorPy's time allocation: Δt_i = ‖w_{i+1} − w_i‖ / v_avg after dropping close waypoints.
    pub fn with_avg_speed(waypoints_m: &[[f64; 3]], v_avg_m_s: f64) -> Result<Self, MinSnapError> {
        if !(v_avg_m_s.is_finite() && v_avg_m_s > 0.0) {
            return Err(MinSnapError::NonPositiveSpeed {
                index: 0,
                value: v_avg_m_s,
            });
        }
        let speeds = vec![v_avg_m_s; waypoints_m.len().saturating_sub(1)];
        Self::with_segment_speeds(waypoints_m, &speeds)
    }

    /// One average speed per input segment (`speeds_m_s.len() == waypoints_m.len() − 1`;
    /// `speeds_m_s[k−1]` belongs to the segment ending at input waypoint k). When waypoints are
    /// dropped, a kept segment ending at input waypoint k uses `speeds_m_s[k−1]`.
    pub fn with_segment_speeds(
        waypoints_m: &[[f64; 3]],
        speeds_m_s: &[f64],
    ) -> Result<Self, MinSnapError> {
        check_segments(waypoints_m, speeds_m_s, "segment speeds", |index, value| {
            MinSnapError::NonPositiveSpeed { index, value }
        })?;
        let kept = kept_waypoint_indices(waypoints_m);
        if kept.len() < 2 {
            return Err(MinSnapError::TooFewWaypoints {
                distinct: kept.len(),
            });
        }
        let points: Vec<[f64; 3]> = kept.iter().map(|&k| waypoints_m[k]).collect();
        let durations: Vec<f64> = kept
            .windows(2)
            .map(|p| distance_m(&waypoints_m[p[0]], &waypoints_m[p[1]]) / speeds_m_s[p[1] - 1])
            .collect();
        Self::solve(points, durations)
    }

    /// Explicit segment durations; waypoints are used as given (nothing is dropped).
    pub fn with_durations(
        waypoints_m: &[[f64; 3]],
        durations_s: &[f64],
    ) -> Result<Self, MinSnapError> {
        check_segments(
            waypoints_m,
            durations_s,
            "segment durations",
            |index, value| MinSnapError::NonPositiveDuration { index, value },
        )?;
        Self::solve(waypoints_m.to_vec(), durations_s.to_vec())
    }

    fn solve(waypoints_m: Vec<[f64; 3]>, durations_s: Vec<f64>) -> Result<Self, MinSnapError> {
        let m = durations_s.len();
        let n = NUM_COEFFS * m;
        let r = 6 * m + 2;
        let constraints = constraint_matrix(&durations_s);
        let hessian = snap_hessian(&durations_s);
        let rhs: [DVector<f64>; 3] = std::array::from_fn(|axis| {
            let coords: Vec<f64> = waypoints_m.iter().map(|w| w[axis]).collect();
            constraint_rhs(&coords)
        });

        // Householder QR of Aᵀ = [Q₁ Q₂] [R; 0] with the full orthogonal factor (nalgebra's
        // `q_tr_mul` applies all reflections): Q₂ is an orthonormal basis of ker A, and
        // ĉ_p = Q₁ R⁻ᵀ b is the minimum-norm particular solution. (nalgebra's SVD with vectors
        // is not used: it can return inaccurate factors, dimforge/nalgebra#1172.)
        let qr = constraints.transpose().qr();
        let r_factor = qr.r();
        let diag_max = r_factor.diagonal().amax();
        if !(r_factor
            .diagonal()
            .iter()
            .all(|d| d.abs() > 1e-12 * diag_max))
        {
            return Err(MinSnapError::RankDeficient);
        }
        let mut q_full_t = DMatrix::identity(n, n);
        qr.q_tr_mul(&mut q_full_t);
        let q_full = q_full_t.transpose();
        let range_q = q_full.columns(0, r).into_owned();
        let null_space: DMatrix<f64> = q_full.columns(r, n - r).into_owned();
        let r_t = r_factor.transpose();

        // Reduced Hessian NᵀHN, scaled by Δt_min⁷ (does not move the minimiser) for conditioning.
        let dt_min = durations_s.iter().copied().fold(f64::INFINITY, f64::min);
        let h_scaled = &hessian * dt_min.powi(7);
        let hn = &h_scaled * &null_space;
        let reduced = null_space.transpose() * &hn;
        let reduced_chol = if n > r {
            Some(reduced.cholesky().ok_or(MinSnapError::RankDeficient)?)
        } else {
            None
        };

        let coeffs: [DVector<f64>; 3] = std::array::from_fn(|axis| {
            // Minimum-norm particular solution ĉ_p = Q₁ R⁻ᵀ b.
            let y = r_t
                .solve_lower_triangular(&rhs[axis])
                .unwrap_or_else(|| DVector::from_element(r, f64::NAN));
            let mut c = &range_q * y;
            // Minimise over z: (NᵀHN) z = −NᵀHĉ_p. Then refine twice: restore Aĉ = b along Q₁
            // (the large null-space step leaves rounding residuals) and re-minimise along N.
            for _ in 0..3 {
                if let Some(chol) = &reduced_chol {
                    let g = hn.transpose() * &c;
                    c -= &null_space * chol.solve(&g);
                }
                let residual = &rhs[axis] - &constraints * &c;
                if let Some(dy) = r_t.solve_lower_triangular(&residual) {
                    c += &range_q * dy;
                }
            }
            c
        });
        for (axis, c) in coeffs.iter().enumerate() {
            if !c.iter().all(|v| v.is_finite()) {
                return Err(MinSnapError::NonFiniteCoefficients { axis });
            }
        }
        let poly = normalised_to_piecewise(&durations_s, &coeffs)?;
        Ok(Self {
            waypoints_m,
            durations_s,
            constraints,
            rhs,
            hessian,
            null_space,
            coeffs,
            poly,
        })
    }

    /// The waypoints actually used (after dropping close ones).
    pub fn waypoints_m(&self) -> &[[f64; 3]] {
        &self.waypoints_m
    }

    /// Segment durations Δt_i in seconds.
    pub fn durations_s(&self) -> &[f64] {
        &self.durations_s
    }

    /// Knot times t_0 = 0 … t_m = T in seconds.
    pub fn knot_times_s(&self) -> &[f64] {
        self.poly.knot_times_s()
    }

    /// Number of segments m.
    pub fn num_segments(&self) -> usize {
        self.durations_s.len()
    }

    /// Number of coefficients per axis, 8m.
    pub fn num_coeffs(&self) -> usize {
        NUM_COEFFS * self.num_segments()
    }

    /// Dimension of the null space per axis, 2m − 2.
    pub fn null_space_dim(&self) -> usize {
        self.null_space.ncols()
    }

    /// A ((6m+2) × 8m), the same for x, y and z (normalised coefficients; module docs).
    pub fn constraint_matrix(&self) -> &DMatrix<f64> {
        &self.constraints
    }

    /// b for `axis` (0 = x, 1 = y, 2 = z): A ĉ = b.
    pub fn constraint_rhs(&self, axis: usize) -> &DVector<f64> {
        &self.rhs[axis]
    }

    /// H (8m × 8m), the same for every axis: ĉᵀHĉ = ∫ snap² dt in m²/s⁷.
    pub fn hessian(&self) -> &DMatrix<f64> {
        &self.hessian
    }

    /// N (8m × (2m−2)), orthonormal columns with A N = 0, the same for every axis.
    pub fn null_space(&self) -> &DMatrix<f64> {
        &self.null_space
    }

    /// Nᵀ H N ((2m−2) square): J(z) = J* + zᵀ(NᵀHN)z for each axis.
    pub fn reduced_hessian(&self) -> DMatrix<f64> {
        self.null_space.transpose() * &self.hessian * &self.null_space
    }

    /// The MinSnap coefficients ĉ* (normalised, 8m) of `axis` (0 = x, 1 = y, 2 = z).
    pub fn coefficients(&self, axis: usize) -> &DVector<f64> {
        &self.coeffs[axis]
    }

    /// Snap cost ĉᵀHĉ (m²/s⁷) of a normalised coefficient vector of one axis.
    pub fn snap_cost(&self, coeffs: &DVector<f64>) -> f64 {
        coeffs.dot(&(&self.hessian * coeffs))
    }

    /// D (8m) with c_physical = D ∘ ĉ, D_{8i+j} = Δt_i^{−j}. Physical-time null space: D ∘ N.
    pub fn physical_scale(&self) -> DVector<f64> {
        DVector::from_iterator(
            self.num_coeffs(),
            self.durations_s
                .iter()
                .flat_map(|&dt| (0..NUM_COEFFS).map(move |j| dt.powi(-(j as i32)))),
        )
    }

    /// ĉ(z) = ĉ* + N z per axis; each `z[axis]` must have 2m − 2 entries.
    pub fn coefficients_at(
        &self,
        z: &[DVector<f64>; 3],
    ) -> Result<[DVector<f64>; 3], MinSnapError> {
        for zi in z {
            if zi.len() != self.null_space_dim() {
                return Err(MinSnapError::LengthMismatch {
                    what: "null-space coordinates",
                    expected: self.null_space_dim(),
                    found: zi.len(),
                });
            }
        }
        Ok(std::array::from_fn(|axis| {
            &self.coeffs[axis] + &self.null_space * &z[axis]
        }))
    }

    /// The trajectory with null-space coordinates `z` (metres): ĉ* + N z converted to physical
    /// time. `z = 0` gives [`Self::polynomial`].
    pub fn polynomial_at(
        &self,
        z: &[DVector<f64>; 3],
    ) -> Result<PiecewisePolynomial, MinSnapError> {
        self.polynomial_from_normalised(&self.coefficients_at(z)?)
    }

    /// Converts normalised coefficients (8m per axis, any values) to a physical-time
    /// [`PiecewisePolynomial`] on this problem's segment durations (yaw ≡ 0).
    pub fn polynomial_from_normalised(
        &self,
        coeffs: &[DVector<f64>; 3],
    ) -> Result<PiecewisePolynomial, MinSnapError> {
        for c in coeffs {
            if c.len() != self.num_coeffs() {
                return Err(MinSnapError::LengthMismatch {
                    what: "coefficients",
                    expected: self.num_coeffs(),
                    found: c.len(),
                });
            }
        }
        normalised_to_piecewise(&self.durations_s, coeffs)
    }

    /// The MinSnap trajectory ĉ* (yaw ≡ 0).
    pub fn polynomial(&self) -> &PiecewisePolynomial {
        &self.poly
    }

    /// Consumes the problem, keeping only the MinSnap trajectory.
    pub fn into_polynomial(self) -> PiecewisePolynomial {
        self.poly
    }

    /// Φ (K × 8m): row k maps normalised coefficients ĉ of one axis to the `derivative`-th time
    /// derivative (physical units, m/s^derivative) at `times_s[k]`, consistent with
    /// [`Trajectory::eval`] (hold outside [0, T]: the end position, zero derivatives; interior
    /// knots use the later segment). ∂τ/∂z = Φ N. `derivative` must be ≤ 7.
    pub fn sample_matrix(&self, times_s: &[f64], derivative: usize) -> DMatrix<f64> {
        sample_matrix_on(&self.poly, times_s, derivative)
    }
}

/// [`MinSnap::sample_matrix`] for any piecewise polynomial's segment durations (its
/// coefficients are not used): Φ maps the segment-normalised coefficients of one axis to the
/// `derivative`-th derivative at `times_s`.
pub fn sample_matrix_on(
    poly: &PiecewisePolynomial,
    times_s: &[f64],
    derivative: usize,
) -> DMatrix<f64> {
    assert!(derivative < NUM_COEFFS, "derivative order {derivative} > 7");
    let durations_s = poly.durations_s();
    let m = poly.num_segments();
    let total = poly.total_duration_s();
    let mut phi = DMatrix::zeros(times_s.len(), NUM_COEFFS * m);
    for (row, &t) in times_s.iter().enumerate() {
        let (seg, s) = if t.is_nan() || t < 0.0 {
            if derivative > 0 {
                continue;
            }
            (0, 0.0)
        } else if t > total {
            if derivative > 0 {
                continue;
            }
            (m - 1, 1.0)
        } else {
            let seg = poly.segment_index(t);
            (seg, (t - poly.knot_times_s()[seg]) / durations_s[seg])
        };
        let scale = durations_s[seg].powi(-(derivative as i32));
        let mut s_pow = 1.0;
        for j in derivative..NUM_COEFFS {
            phi[(row, NUM_COEFFS * seg + j)] = scale * FALLING[derivative][j] * s_pow;
            s_pow *= s;
        }
    }
    phi
}

/// An orthonormal basis N (n × (n − r)) of ker A for a full-row-rank A (r × n, r < n): the
/// trailing columns of the full Householder QR of Aᵀ. (nalgebra's SVD is not used: it can
/// return inaccurate factors, dimforge/nalgebra#1172.)
pub fn null_space_basis(a: &DMatrix<f64>) -> Result<DMatrix<f64>, MinSnapError> {
    let (r, n) = a.shape();
    if r >= n {
        return Err(MinSnapError::RankDeficient);
    }
    let qr = a.transpose().qr();
    let r_factor = qr.r();
    let diag_max = r_factor.diagonal().amax();
    if !(diag_max > 0.0
        && r_factor
            .diagonal()
            .iter()
            .all(|d| d.abs() > 1e-12 * diag_max))
    {
        return Err(MinSnapError::RankDeficient);
    }
    let mut q_full_t = DMatrix::identity(n, n);
    qr.q_tr_mul(&mut q_full_t);
    Ok(q_full_t.transpose().columns(r, n - r).into_owned())
}

/// Segment-normalised coefficients ĉ (8m per axis x, y, z) of a piecewise polynomial:
/// ĉ_{8i+j} = c_{8i+j} Δt_i^j (the inverse of the physical scaling in the module docs).
pub fn normalised_coefficients(poly: &PiecewisePolynomial) -> [DVector<f64>; 3] {
    std::array::from_fn(|axis| {
        DVector::from_iterator(
            NUM_COEFFS * poly.num_segments(),
            poly.coeffs()
                .iter()
                .zip(poly.durations_s())
                .flat_map(|(seg, &dt)| {
                    (0..NUM_COEFFS).map(move |j| seg[axis][j] * dt.powi(j as i32))
                }),
        )
    })
}

/// A polynomial on `durations_s` with normalised coefficients `coeffs` for x, y, z and the
/// yaw polynomials `yaw` (physical, per segment) — the inverse of [`normalised_coefficients`].
pub fn piecewise_from_normalised(
    durations_s: &[f64],
    coeffs: &[DVector<f64>; 3],
    yaw: &[[f64; NUM_COEFFS]],
) -> Result<PiecewisePolynomial, MinSnapError> {
    let p = normalised_to_piecewise(durations_s, coeffs)?;
    if yaw.len() != durations_s.len() {
        return Err(MinSnapError::LengthMismatch {
            what: "yaw polynomials",
            expected: durations_s.len(),
            found: yaw.len(),
        });
    }
    let mut segs = p.coeffs().to_vec();
    for (seg, y) in segs.iter_mut().zip(yaw) {
        seg[3] = *y;
    }
    PiecewisePolynomial::new(durations_s.to_vec(), segs)
        .map_err(|_| MinSnapError::NonFiniteCoefficients { axis: 3 })
}

/// ĉ (normalised) → physical coefficients c_ij = ĉ_ij Δt_i^{−j}, yaw ≡ 0.
fn normalised_to_piecewise(
    durations_s: &[f64],
    coeffs: &[DVector<f64>; 3],
) -> Result<PiecewisePolynomial, MinSnapError> {
    let mut segments: Vec<SegmentCoeffs> = vec![[[0.0; NUM_COEFFS]; 4]; durations_s.len()];
    for (axis, c) in coeffs.iter().enumerate() {
        for (i, (seg, &dt)) in segments.iter_mut().zip(durations_s).enumerate() {
            let mut inv = 1.0;
            for j in 0..NUM_COEFFS {
                seg[axis][j] = c[NUM_COEFFS * i + j] * inv;
                inv /= dt;
            }
            if !seg[axis].iter().all(|v| v.is_finite()) {
                return Err(MinSnapError::NonFiniteCoefficients { axis });
            }
        }
    }
    Ok(PiecewisePolynomial::new(durations_s.to_vec(), segments)
        .expect("durations validated positive, coefficients finite"))
}

super::trajectory_of_polynomial!(MinSnap);

impl From<&MinSnap> for PiecewisePolynomial {
    fn from(m: &MinSnap) -> Self {
        m.poly.clone()
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // per-axis indexing reads more clearly in tests
pub(crate) mod tests {
    use super::*;
    use crate::traj::{FlatOutput, Trajectory};
    use proptest::prelude::*;
    use std::path::PathBuf;

    /// Checks waypoint passage (1e-9 relative), C⁴ continuity at interior knots (1e-7 relative
    /// to the derivative's magnitude over the knots) and zero v/a/j at both ends.
    pub(crate) fn check_spline(
        poly: &PiecewisePolynomial,
        waypoints: &[[f64; 3]],
    ) -> Result<(), TestCaseError> {
        let m = poly.num_segments();
        assert_eq!(waypoints.len(), m + 1);
        let wscale = waypoints
            .iter()
            .flatten()
            .fold(1.0f64, |a, v| a.max(v.abs()));
        let ends: Vec<(FlatOutput, FlatOutput)> = (0..m)
            .map(|i| {
                (
                    poly.eval_segment(i, 0.0),
                    poly.eval_segment(i, poly.durations_s()[i]),
                )
            })
            .collect();
        for i in 0..m {
            for a in 0..3 {
                let (e0, e1) = (ends[i].0.pos_world_m[a], ends[i].1.pos_world_m[a]);
                if (e0 - waypoints[i][a]).abs() > 1e-9 * wscale
                    || (e1 - waypoints[i + 1][a]).abs() > 1e-9 * wscale
                {
                    return Err(TestCaseError::fail(format!(
                        "segment {i} axis {a} misses waypoints: {e0} {e1}"
                    )));
                }
            }
        }
        let derivs = |f: &FlatOutput| {
            [
                f.pos_world_m,
                f.vel_world_m_s,
                f.acc_world_m_s2,
                f.jerk_world_m_s3,
                f.snap_world_m_s4,
            ]
        };
        let mut scale = [1.0f64; 5];
        for (l, r) in &ends {
            for (k, s) in scale.iter_mut().enumerate() {
                for v in derivs(l)[k].iter().chain(derivs(r)[k].iter()) {
                    *s = s.max(v.abs());
                }
            }
        }
        for i in 0..m.saturating_sub(1) {
            let (left, right) = (derivs(&ends[i].1), derivs(&ends[i + 1].0));
            for k in 0..5 {
                for a in 0..3 {
                    if (left[k][a] - right[k][a]).abs() > 1e-7 * scale[k] {
                        return Err(TestCaseError::fail(format!(
                            "knot {} derivative {k} axis {a}: {} vs {}",
                            i + 1,
                            left[k][a],
                            right[k][a]
                        )));
                    }
                }
            }
        }
        let (first, last) = (derivs(&ends[0].0), derivs(&ends[m - 1].1));
        for k in 1..4 {
            for a in 0..3 {
                if first[k][a].abs() > 1e-9 * scale[k] || last[k][a].abs() > 1e-9 * scale[k] {
                    return Err(TestCaseError::fail(format!(
                        "end derivative {k} axis {a} not zero: {} {}",
                        first[k][a], last[k][a]
                    )));
                }
            }
        }
        Ok(())
    }

    fn max_abs(m: &DMatrix<f64>) -> f64 {
        m.iter().fold(0.0f64, |a, v| a.max(v.abs()))
    }

    /// Independent check: solve the full KKT system [H Aᵀ; A 0] by LU.
    fn kkt_solution(ms: &MinSnap, axis: usize) -> DVector<f64> {
        let n = ms.num_coeffs();
        let r = ms.constraint_matrix().nrows();
        let dt_min = ms
            .durations_s()
            .iter()
            .copied()
            .fold(f64::INFINITY, f64::min);
        let mut k = DMatrix::zeros(n + r, n + r);
        k.view_mut((0, 0), (n, n))
            .copy_from(&(ms.hessian() * dt_min.powi(7)));
        k.view_mut((n, 0), (r, n)).copy_from(ms.constraint_matrix());
        k.view_mut((0, n), (n, r))
            .copy_from(&ms.constraint_matrix().transpose());
        let mut rhs = DVector::zeros(n + r);
        rhs.rows_mut(n, r).copy_from(ms.constraint_rhs(axis));
        let sol = k.full_piv_lu().solve(&rhs).unwrap();
        sol.rows(0, n).into_owned()
    }

    #[test]
    fn structure_and_optimality() {
        let wps = [
            [0.0, 0.0, 1.0],
            [1.5, 0.5, 1.2],
            [2.5, -1.0, 0.8],
            [1.0, -2.0, 1.5],
            [0.0, 0.0, 1.0],
        ];
        let ms = MinSnap::with_avg_speed(&wps, 2.0).unwrap();
        let m = 4;
        assert_eq!(ms.constraint_matrix().shape(), (6 * m + 2, 8 * m));
        assert_eq!(ms.null_space().shape(), (8 * m, 2 * m - 2));
        let a = ms.constraint_matrix();
        let n = ms.null_space();
        assert!(max_abs(&(a * n)) < 1e-12, "A N = {}", max_abs(&(a * n)));
        let gram = n.transpose() * n - DMatrix::identity(2 * m - 2, 2 * m - 2);
        assert!(max_abs(&gram) < 1e-12);
        for axis in 0..3 {
            let c = ms.coefficients(axis);
            let res = a * c - ms.constraint_rhs(axis);
            assert!(res.amax() < 1e-12, "A c − b = {}", res.amax());
            // First-order optimality: Nᵀ H c* = 0 (relative to ‖H c*‖).
            let hc = ms.hessian() * c;
            assert!((n.transpose() * &hc).amax() < 1e-10 * hc.amax().max(1e-300));
            let kkt = kkt_solution(&ms, axis);
            assert!((c - &kkt).amax() < 1e-9, "KKT diff {}", (c - &kkt).amax());
            // J(z) = J* + zᵀ(NᵀHN)z.
            let z = DVector::from_fn(2 * m - 2, |i, _| 0.01 * (i as f64 - 2.0));
            let cz = c + n * &z;
            let expected = ms.snap_cost(c) + z.dot(&(ms.reduced_hessian() * &z));
            assert!((ms.snap_cost(&cz) - expected).abs() < 1e-9 * expected);
        }
        // Physical conversion matches the polynomial coefficients.
        let d = ms.physical_scale();
        for (i, seg) in ms.polynomial().coeffs().iter().enumerate() {
            for j in 0..8 {
                let want = ms.coefficients(0)[8 * i + j] * d[8 * i + j];
                assert!((seg[0][j] - want).abs() <= 1e-14 * want.abs());
                assert_eq!(seg[3][j], 0.0);
            }
        }
        check_spline(ms.polynomial(), ms.waypoints_m()).unwrap();
    }

    #[test]
    fn two_waypoints_have_no_freedom() {
        let ms = MinSnap::with_avg_speed(&[[0.0; 3], [1.0, 2.0, 2.0]], 1.5).unwrap();
        assert_eq!(ms.null_space_dim(), 0);
        assert_eq!(ms.durations_s(), &[2.0]);
        check_spline(ms.polynomial(), ms.waypoints_m()).unwrap();
        // Rest-to-rest degree-7 with zero v/a/j: symmetric, midpoint at half way.
        let mid = ms.eval(1.0).pos_world_m;
        assert!((mid[1] - 1.0).abs() < 1e-12);
        let z = [DVector::zeros(0), DVector::zeros(0), DVector::zeros(0)];
        assert_eq!(&ms.polynomial_at(&z).unwrap(), ms.polynomial());
    }

    #[test]
    fn errors_and_dropping() {
        assert_eq!(
            MinSnap::with_avg_speed(&[[0.0; 3]], 1.0).unwrap_err(),
            MinSnapError::TooFewWaypoints { distinct: 1 }
        );
        assert_eq!(
            MinSnap::with_avg_speed(&[[0.0; 3], [0.05, 0.0, 0.0]], 1.0).unwrap_err(),
            MinSnapError::TooFewWaypoints { distinct: 1 }
        );
        assert!(matches!(
            MinSnap::with_avg_speed(&[[0.0; 3], [f64::NAN, 0.0, 0.0]], 1.0),
            Err(MinSnapError::NonFiniteWaypoint { index: 1, .. })
        ));
        assert!(matches!(
            MinSnap::with_avg_speed(&[[0.0; 3], [1.0, 0.0, 0.0]], 0.0),
            Err(MinSnapError::NonPositiveSpeed { .. })
        ));
        assert!(matches!(
            MinSnap::with_segment_speeds(&[[0.0; 3], [1.0, 0.0, 0.0]], &[1.0, 2.0]),
            Err(MinSnapError::LengthMismatch { .. })
        ));
        assert!(matches!(
            MinSnap::with_segment_speeds(&[[0.0; 3], [1.0, 0.0, 0.0]], &[f64::INFINITY]),
            Err(MinSnapError::NonPositiveSpeed { .. })
        ));
        assert!(matches!(
            MinSnap::with_durations(&[[0.0; 3], [1.0, 0.0, 0.0]], &[-1.0]),
            Err(MinSnapError::NonPositiveDuration { .. })
        ));
        // Dropping is relative to the last kept waypoint: 0.06 + 0.06 > 0.1 keeps the third.
        let wps = [
            [0.0; 3],
            [0.06, 0.0, 0.0],
            [0.12, 0.0, 0.0],
            [1.12, 0.0, 0.0],
        ];
        assert_eq!(kept_waypoint_indices(&wps), vec![0, 2, 3]);
        let ms = MinSnap::with_segment_speeds(&wps, &[1.0, 2.0, 4.0]).unwrap();
        assert_eq!(ms.waypoints_m(), &[wps[0], wps[2], wps[3]]);
        assert!((ms.durations_s()[0] - 0.12 / 2.0).abs() < 1e-15);
        assert!((ms.durations_s()[1] - 1.0 / 4.0).abs() < 1e-15);
        let z = [DVector::zeros(3), DVector::zeros(2), DVector::zeros(2)];
        assert!(matches!(
            ms.polynomial_at(&z),
            Err(MinSnapError::LengthMismatch { .. })
        ));
    }

    #[test]
    fn free_functions_match_the_solved_problem() {
        let wps = [
            [0.0, 0.0, 1.0],
            [1.0, 0.5, 1.2],
            [2.0, -0.5, 1.0],
            [3.0, 0.0, 1.5],
        ];
        let ms = MinSnap::with_avg_speed(&wps, 1.5).unwrap();
        let poly = ms.polynomial();
        // Normalised coefficients round-trip and equal the solver's ĉ*.
        let c = normalised_coefficients(poly);
        for a in 0..3 {
            assert!((&c[a] - ms.coefficients(a)).amax() < 1e-12 * ms.coefficients(a).amax());
        }
        let yaw: Vec<[f64; NUM_COEFFS]> = poly.coeffs().iter().map(|s| s[3]).collect();
        let back = piecewise_from_normalised(poly.durations_s(), &c, &yaw).unwrap();
        for t in [0.0, 0.3, 1.1, ms.knot_times_s()[2], 2.9] {
            let (p, q) = (poly.eval(t), back.eval(t));
            for a in 0..3 {
                assert!((p.pos_world_m[a] - q.pos_world_m[a]).abs() < 1e-12);
            }
        }
        // The basis spans the same space as the solver's N and is orthonormal.
        let n = null_space_basis(ms.constraint_matrix()).unwrap();
        assert_eq!(n.shape(), ms.null_space().shape());
        assert!((ms.constraint_matrix() * &n).amax() < 1e-12);
        let k = n.ncols();
        assert!((n.transpose() * &n - DMatrix::<f64>::identity(k, k)).amax() < 1e-12);
        let proj = ms.null_space() * (ms.null_space().transpose() * &n);
        assert!((proj - &n).amax() < 1e-10);
        // Sample matrices agree with the method.
        let times = [0.0, 0.4, 1.0, 2.2, 10.0];
        for d in 0..4 {
            assert_eq!(
                sample_matrix_on(poly, &times, d),
                ms.sample_matrix(&times, d)
            );
        }
        assert_eq!(
            null_space_basis(&DMatrix::zeros(3, 3)).unwrap_err(),
            MinSnapError::RankDeficient
        );
    }

    #[test]
    fn sample_matrix_matches_eval() {
        let wps = [
            [0.0, 0.0, 1.0],
            [1.0, 0.5, 1.2],
            [2.0, -1.0, 0.8],
            [1.0, -2.0, 1.5],
        ];
        let ms = MinSnap::with_segment_speeds(&wps, &[1.0, 2.0, 1.5]).unwrap();
        let total = ms.duration_s().unwrap();
        let k0 = ms.knot_times_s()[1];
        let times = [-0.5, 0.0, 0.3, k0, 0.5 * total, total, total + 1.0];
        for k in 0..5 {
            let phi = ms.sample_matrix(&times, k);
            for axis in 0..3 {
                let vals = &phi * ms.coefficients(axis);
                for (row, &t) in times.iter().enumerate() {
                    let f = ms.eval(t);
                    let want = [
                        f.pos_world_m,
                        f.vel_world_m_s,
                        f.acc_world_m_s2,
                        f.jerk_world_m_s3,
                        f.snap_world_m_s4,
                    ][k][axis];
                    assert!(
                        (vals[row] - want).abs() < 1e-9 * (1.0 + want.abs()),
                        "k {k} t {t}: {} vs {want}",
                        vals[row]
                    );
                }
            }
            // ∂τ/∂z = Φ N: a null-space step moves the samples by exactly Φ N z.
            let z = [
                DVector::from_element(4, 0.05),
                DVector::zeros(4),
                DVector::zeros(4),
            ];
            let moved = ms.polynomial_at(&z).unwrap();
            let delta = &phi * ms.null_space() * &z[0];
            for (row, &t) in times.iter().enumerate() {
                let a = [moved.eval(t), ms.eval(t)].map(|f| {
                    [
                        f.pos_world_m,
                        f.vel_world_m_s,
                        f.acc_world_m_s2,
                        f.jerk_world_m_s3,
                        f.snap_world_m_s4,
                    ][k][0]
                });
                assert!((a[0] - a[1] - delta[row]).abs() < 1e-9 * (1.0 + delta[row].abs()));
            }
        }
    }

    /// `$TACO_REFERENCE_DIR` (set by CI), else `../shared/reference/rotorpy` next to the crate or
    /// the workspace, else `/work/shared/reference/rotorpy`.
    fn reference_dir() -> Option<PathBuf> {
        let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
        std::env::var_os("TACO_REFERENCE_DIR")
            .map(PathBuf::from)
            .into_iter()
            .chain([
                manifest.join("../shared/reference/rotorpy"),
                manifest.join("../../shared/reference/rotorpy"),
                manifest.join("../../../shared/reference/rotorpy"),
                PathBuf::from("/work/shared/reference/rotorpy"),
            ])
            .find(|p| p.join("minsnap_fast.json").is_file())
    }

    /// Golden test against RotorPy 3.0.0 (cvxopt QP): ref position/velocity within 1e-6.
    #[test]
    fn golden_minsnap_fast() {
        let Some(dir) = reference_dir() else {
            println!("skipping golden_minsnap_fast: rotorpy reference directory not found");
            return;
        };
        let scenario: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(dir.join("minsnap_fast.json")).unwrap())
                .unwrap();
        let traj = &scenario["trajectory"];
        assert_eq!(traj["type"], "minsnap");
        let waypoints: Vec<[f64; 3]> = serde_json::from_value(traj["waypoints"].clone()).unwrap();
        let v_avg = traj["v_avg"].as_f64().unwrap();
        let ms = MinSnap::with_avg_speed(&waypoints, v_avg).unwrap();

        let csv = std::fs::read_to_string(dir.join("minsnap_fast.csv")).unwrap();
        let mut lines = csv.lines();
        let header: Vec<&str> = lines.next().unwrap().split(',').map(str::trim).collect();
        let col = |name: &str| header.iter().position(|h| *h == name).unwrap();
        let t_col = col("t");
        let ref_cols = ["ref_x", "ref_y", "ref_z", "ref_vx", "ref_vy", "ref_vz"].map(col);
        let mut rows = 0;
        let mut worst = 0.0f64;
        for line in lines.filter(|l| !l.trim().is_empty()) {
            let cells: Vec<f64> = line.split(',').map(|c| c.trim().parse().unwrap()).collect();
            let f = ms.eval(cells[t_col]);
            let ours = [
                f.pos_world_m[0],
                f.pos_world_m[1],
                f.pos_world_m[2],
                f.vel_world_m_s[0],
                f.vel_world_m_s[1],
                f.vel_world_m_s[2],
            ];
            for (o, &c) in ours.iter().zip(&ref_cols) {
                let err = (o - cells[c]).abs();
                worst = worst.max(err);
                assert!(
                    err <= 1e-6,
                    "t = {}: {} = {o} vs RotorPy {}",
                    cells[t_col],
                    header[c],
                    cells[c]
                );
            }
            rows += 1;
        }
        assert!(rows > 100);
        println!("golden_minsnap_fast: {rows} rows, worst |Δ| = {worst:.3e}");
    }

    fn waypoints_strategy() -> impl Strategy<Value = Vec<[f64; 3]>> {
        prop::collection::vec(prop::array::uniform3(-3.0f64..3.0), 2..7)
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn minsnap_passes_waypoints_and_is_c4(
            wps in waypoints_strategy(),
            speeds in prop::collection::vec(0.5f64..3.0, 6),
        ) {
            let speeds = &speeds[..wps.len() - 1];
            let ms = match MinSnap::with_segment_speeds(&wps, speeds) {
                Err(MinSnapError::TooFewWaypoints { .. }) => return Ok(()),
                r => r.unwrap(),
            };
            check_spline(ms.polynomial(), ms.waypoints_m())?;
            let an = ms.constraint_matrix() * ms.null_space();
            prop_assert!(max_abs(&an) < 1e-11);
            for axis in 0..3 {
                let c = ms.coefficients(axis);
                let hc = ms.hessian() * c;
                prop_assert!((ms.null_space().transpose() * &hc).amax() <= 1e-9 * hc.amax() + 1e-300);
            }
        }

        #[test]
        fn null_space_perturbations_keep_constraints(
            wps in waypoints_strategy(),
            v_avg in 0.5f64..3.0,
            raw in prop::collection::vec(-1.0f64..1.0, 30),
        ) {
            let ms = match MinSnap::with_avg_speed(&wps, v_avg) {
                Err(MinSnapError::TooFewWaypoints { .. }) => return Ok(()),
                r => r.unwrap(),
            };
            let d = ms.null_space_dim();
            let z: [DVector<f64>; 3] = std::array::from_fn(|a| DVector::from_iterator(d, raw[a * 10..a * 10 + d].iter().copied()));
            let poly = ms.polynomial_at(&z).unwrap();
            check_spline(&poly, ms.waypoints_m())?;
            // The MinSnap optimum has the lowest snap cost among all perturbations.
            for axis in 0..3 {
                let cz = &ms.coefficients_at(&z).unwrap()[axis];
                prop_assert!(ms.snap_cost(cz) >= ms.snap_cost(ms.coefficients(axis)) * (1.0 - 1e-12));
            }
        }
    }
}
