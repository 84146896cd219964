//! The SQP-RTI subproblem in sparse (multiple-shooting, non-condensed) form, solved by
//! Clarabel. Gauss–Newton QP in the deviations δz = (δx₀, δu₀, δx₁, δu₁, …, δx_N) from the
//! current iterate (x̄, ū) (Diehl et al. 2005's real-time iteration; acados' SQP_RTI with a
//! Gauss–Newton Hessian as `data_driven_mpc` uses):
//!
//! ```text
//! min  Σ_{k<N} ½‖x̄_k + δx_k − x_ref,k‖²_Q + ½‖ū_k + δu_k − u_ref,k‖²_R + ½‖x̄_N + δx_N − x_ref,N‖²_{Q_N}
//! s.t. δx₀ = x_meas − x̄₀
//!      δx_{k+1} = A_k δx_k + B_k δu_k + (F(x̄_k, ū_k) − x̄_{k+1})      (gap-closing shooting)
//!      u_min ≤ ū_k + δu_k ≤ 1
//! ```
//!
//! in Clarabel's form min ½ zᵀPz + qᵀz s.t. Az + s = b, s ∈ {0}^{13(N+1)} × ℝ₊^{8N}.
//! The variables are interleaved per node so the KKT matrix is banded. The sparsity pattern
//! (P diagonal, dense A_k/B_k blocks, structural zeros kept) never changes, so after the first
//! solve the solver is kept and only its data are overwritten (`update_data`, presolve off),
//! which skips Clarabel's setup and symbolic factorisation.

// Index arithmetic over the QP layout (node k, state row r, rotor i) reads more clearly than
// iterator chains here.
#![allow(clippy::needless_range_loop)]

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT,
    ZeroConeT,
};

use crate::model::{InputVec, JacU, JacX, NU, NX, StateVec};

/// One node's linearisation and data.
#[derive(Debug, Clone)]
pub(crate) struct NodeData {
    pub a: JacX,
    pub b: JacU,
    /// F(x̄_k, ū_k) − x̄_{k+1}.
    pub gap: StateVec,
}

/// Result of one QP.
#[derive(Debug, Clone)]
pub(crate) struct QpSolution {
    pub dx: Vec<StateVec>,
    pub du: Vec<InputVec>,
    pub iterations: u32,
}

/// Why a QP produced no usable step.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum QpFailure {
    Setup(String),
    Status(SolverStatus),
    NonFinite,
}

/// The QP's fixed structure and a Clarabel solver kept across control steps.
pub(crate) struct QpWorkspace {
    n_nodes: usize,
    q_diag: [f64; NX],
    q_terminal: [f64; NX],
    r_diag: [f64; NU],
    u_min: f64,
    settings: DefaultSettings<f64>,
    /// Structural non-zeros of every A_k (B_k is dense).
    a_mask: [[bool; NX]; NX],
    /// Column pointers and row indices of A (fixed).
    a_colptr: Vec<usize>,
    a_rowval: Vec<usize>,
    solver: Option<DefaultSolver<f64>>,
    // Buffers reused every step.
    a_nz: Vec<f64>,
    q_lin: Vec<f64>,
    b_vec: Vec<f64>,
}

impl std::fmt::Debug for QpWorkspace {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("QpWorkspace")
            .field("n_nodes", &self.n_nodes)
            .field("solver_built", &self.solver.is_some())
            .finish_non_exhaustive()
    }
}

impl Clone for QpWorkspace {
    /// A clone starts without a solver (it is rebuilt on the next solve).
    fn clone(&self) -> Self {
        Self {
            n_nodes: self.n_nodes,
            q_diag: self.q_diag,
            q_terminal: self.q_terminal,
            r_diag: self.r_diag,
            u_min: self.u_min,
            a_mask: self.a_mask,
            settings: self.settings.clone(),
            a_colptr: self.a_colptr.clone(),
            a_rowval: self.a_rowval.clone(),
            solver: None,
            a_nz: self.a_nz.clone(),
            q_lin: self.q_lin.clone(),
            b_vec: self.b_vec.clone(),
        }
    }
}

const NZ: usize = NX + NU;

impl QpWorkspace {
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        n_nodes: usize,
        a_mask: [[bool; NX]; NX],
        q_diag: [f64; NX],
        terminal_scale: f64,
        r_diag: [f64; NU],
        u_min: f64,
        max_iter: u32,
        tol: f64,
        iterative_refinement: bool,
    ) -> Self {
        let settings = DefaultSettings {
            verbose: false,
            max_iter,
            tol_gap_abs: tol,
            tol_gap_rel: tol,
            tol_feas: tol,
            presolve_enable: false,
            input_sparse_dropzeros: false,
            iterative_refinement_enable: iterative_refinement,
            ..DefaultSettings::default()
        };
        let (a_colptr, a_rowval) = Self::a_pattern(n_nodes, &a_mask);
        let n_var = NZ * n_nodes + NX;
        let n_con = NX * (n_nodes + 1) + 2 * NU * n_nodes;
        Self {
            n_nodes,
            q_diag,
            q_terminal: q_diag.map(|w| w * terminal_scale),
            r_diag,
            u_min,
            a_mask,
            settings,
            a_nz: vec![0.0; a_rowval.len()],
            a_colptr,
            a_rowval,
            solver: None,
            q_lin: vec![0.0; n_var],
            b_vec: vec![0.0; n_con],
        }
    }

    fn eq_rows(n_nodes: usize) -> usize {
        NX * (n_nodes + 1)
    }

    /// Sparsity pattern of A, column by column (rows sorted).
    fn a_pattern(n: usize, a_mask: &[[bool; NX]; NX]) -> (Vec<usize>, Vec<usize>) {
        let e = Self::eq_rows(n);
        let mut colptr = vec![0];
        let mut rowval = Vec::new();
        for k in 0..=n {
            for c in 0..NX {
                // +I in the equation that defines δx_k (initial or dynamics k − 1).
                rowval.push(NX * k + c);
                if k < n {
                    // −A_k in dynamics k (row block k + 1), structural non-zeros only.
                    rowval.extend((0..NX).filter(|&r| a_mask[r][c]).map(|r| NX * (k + 1) + r));
                }
                colptr.push(rowval.len());
            }
            if k < n {
                for i in 0..NU {
                    rowval.extend((0..NX).map(|r| NX * (k + 1) + r));
                    rowval.push(e + 2 * (NU * k + i));
                    rowval.push(e + 2 * (NU * k + i) + 1);
                    colptr.push(rowval.len());
                }
            }
        }
        (colptr, rowval)
    }

    fn fill_a(&mut self, nodes: &[NodeData]) {
        let n = self.n_nodes;
        let v = &mut self.a_nz;
        let mut p = 0;
        for k in 0..=n {
            for c in 0..NX {
                v[p] = 1.0;
                p += 1;
                if k < n {
                    for r in (0..NX).filter(|&r| self.a_mask[r][c]) {
                        v[p] = -nodes[k].a[(r, c)];
                        p += 1;
                    }
                }
            }
            if k < n {
                for i in 0..NU {
                    for r in 0..NX {
                        v[p] = -nodes[k].b[(r, i)];
                        p += 1;
                    }
                    v[p] = 1.0;
                    v[p + 1] = -1.0;
                    p += 2;
                }
            }
        }
        debug_assert_eq!(p, v.len());
    }

    fn p_matrix(&self) -> CscMatrix<f64> {
        let n = self.n_nodes;
        let mut diag = Vec::with_capacity(NZ * n + NX);
        for _ in 0..n {
            diag.extend_from_slice(&self.q_diag);
            diag.extend_from_slice(&self.r_diag);
        }
        diag.extend_from_slice(&self.q_terminal);
        let m = diag.len();
        CscMatrix::new(m, m, (0..=m).collect(), (0..m).collect(), diag)
    }

    /// Solves the QP at the iterate (x̄, ū) with references (x_ref, u_ref) and measured state.
    #[allow(clippy::too_many_arguments)]
    pub fn solve(
        &mut self,
        x_bar: &[StateVec],
        u_bar: &[InputVec],
        x_ref: &[StateVec],
        u_ref: &[InputVec],
        x_meas: &StateVec,
        nodes: &[NodeData],
    ) -> Result<QpSolution, QpFailure> {
        let n = self.n_nodes;
        debug_assert!(x_bar.len() == n + 1 && u_bar.len() == n && nodes.len() == n);
        // Linear cost term.
        for k in 0..=n {
            let w = if k < n {
                &self.q_diag
            } else {
                &self.q_terminal
            };
            for r in 0..NX {
                self.q_lin[NZ * k + r] = w[r] * (x_bar[k][r] - x_ref[k][r]);
            }
            if k < n {
                for i in 0..NU {
                    self.q_lin[NZ * k + NX + i] = self.r_diag[i] * (u_bar[k][i] - u_ref[k][i]);
                }
            }
        }
        // Right-hand sides.
        let e = Self::eq_rows(n);
        for r in 0..NX {
            self.b_vec[r] = x_meas[r] - x_bar[0][r];
        }
        for k in 0..n {
            for r in 0..NX {
                self.b_vec[NX * (k + 1) + r] = nodes[k].gap[r];
            }
            for i in 0..NU {
                self.b_vec[e + 2 * (NU * k + i)] = 1.0 - u_bar[k][i];
                self.b_vec[e + 2 * (NU * k + i) + 1] = u_bar[k][i] - self.u_min;
            }
        }
        self.fill_a(nodes);
        if self
            .q_lin
            .iter()
            .chain(&self.b_vec)
            .chain(&self.a_nz)
            .any(|v| !v.is_finite())
        {
            return Err(QpFailure::NonFinite);
        }
        let updated = match self.solver.as_mut() {
            Some(s) => s
                .update_q(&self.q_lin)
                .and_then(|()| s.update_b(&self.b_vec))
                .and_then(|()| s.update_A(&self.a_nz))
                .is_ok(),
            None => false,
        };
        if !updated {
            let p = self.p_matrix();
            let a = CscMatrix::new(
                self.b_vec.len(),
                self.q_lin.len(),
                self.a_colptr.clone(),
                self.a_rowval.clone(),
                self.a_nz.clone(),
            );
            let cones: [SupportedConeT<f64>; 2] = [ZeroConeT(e), NonnegativeConeT(2 * NU * n)];
            let solver = DefaultSolver::new(
                &p,
                &self.q_lin,
                &a,
                &self.b_vec,
                &cones,
                self.settings.clone(),
            )
            .map_err(|err| QpFailure::Setup(err.to_string()))?;
            self.solver = Some(solver);
        }
        let solver = self.solver.as_mut().expect("built above");
        solver.solve();
        let sol = &solver.solution;
        match sol.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {}
            s => {
                // Start from a fresh factorisation and scaling next time.
                self.solver = None;
                return Err(QpFailure::Status(s));
            }
        }
        let z = &sol.x;
        if z.iter().any(|v| !v.is_finite()) {
            self.solver = None;
            return Err(QpFailure::NonFinite);
        }
        let dx = (0..=n)
            .map(|k| StateVec::from_column_slice(&z[NZ * k..NZ * k + NX]))
            .collect();
        let du = (0..n)
            .map(|k| InputVec::from_column_slice(&z[NZ * k + NX..NZ * k + NZ]))
            .collect();
        Ok(QpSolution {
            dx,
            du,
            iterations: sol.iterations,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pattern_is_well_formed() {
        for n in [1, 3, 10] {
            let (colptr, rowval) = QpWorkspace::a_pattern(n, &[[true; NX]; NX]);
            let m = NX * (n + 1) + 2 * NU * n;
            assert_eq!(colptr.len(), NZ * n + NX + 1);
            assert_eq!(*colptr.last().unwrap(), rowval.len());
            // rows sorted and in range in every column
            for c in 0..colptr.len() - 1 {
                let rows = &rowval[colptr[c]..colptr[c + 1]];
                assert!(rows.windows(2).all(|w| w[0] < w[1]));
                assert!(rows.iter().all(|&r| r < m));
            }
        }
    }

    #[test]
    fn unconstrained_step_is_the_least_squares_step() {
        // One node, identity dynamics, inputs pulled towards 0.5 from ū = 0.2: the QP moves u by
        // exactly 0.3 (bounds inactive) and propagates δx through B.
        let mut ws = QpWorkspace::new(
            1,
            [[true; NX]; NX],
            [1.0; NX],
            0.0,
            [1.0; NU],
            0.0,
            100,
            1e-9,
            true,
        );
        let nodes = [NodeData {
            a: JacX::identity(),
            b: JacU::zeros(),
            gap: StateVec::zeros(),
        }];
        let x = [StateVec::zeros(); 2];
        let sol = ws
            .solve(
                &x,
                &[InputVec::repeat(0.2)],
                &x,
                &[InputVec::repeat(0.5)],
                &StateVec::zeros(),
                &nodes,
            )
            .unwrap();
        assert!(
            sol.du[0].iter().all(|d| (d - 0.3).abs() < 1e-6),
            "{:?}",
            sol.du
        );
        assert!(sol.dx.iter().all(|d| d.amax() < 1e-6));
        // The second solve goes through the data-update path and gives the same answer;
        // a target outside the bounds is clipped to the bound.
        let sol = ws
            .solve(
                &x,
                &[InputVec::repeat(0.2)],
                &x,
                &[InputVec::repeat(1.5)],
                &StateVec::zeros(),
                &nodes,
            )
            .unwrap();
        assert!(ws.solver.is_some());
        assert!(
            sol.du[0].iter().all(|d| (d - 0.8).abs() < 1e-5),
            "{:?}",
            sol.du
        );
    }
}
