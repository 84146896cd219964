//! What a vehicle asks the tuner, in domain types (the proto crate converts the wire form into
//! these), and how it becomes the predictor's context: o = [v, q, ω] followed by τ̄ (Full
//! model) or e_p (No-Traj ablation), in the order of the training data (`taco-sim datagen`).

use std::sync::Arc;

use taco_sim::datagen::{LOOKAHEAD_POINTS, OBS_DIM, lookahead};
use taco_sim::traj::PiecewisePolynomial;

/// Spacing of the lookahead points, s (the models' `lookahead_dt_s`).
pub const LOOKAHEAD_DT_S: f64 = 0.05;

/// The vehicle state the predictor observes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Observation {
    pub vel_world_m_s: [f64; 3],
    /// world_from_body, x y z w, unit norm.
    pub quat_xyzw: [f64; 4],
    pub omega_body_rad_s: [f64; 3],
    /// Needed when the reference is a trajectory.
    pub pos_world_m: Option<[f64; 3]>,
}

impl Observation {
    fn as_array(&self) -> [f64; OBS_DIM] {
        let [vx, vy, vz] = self.vel_world_m_s;
        let [qx, qy, qz, qw] = self.quat_xyzw;
        let [wx, wy, wz] = self.omega_body_rad_s;
        [vx, vy, vz, qx, qy, qz, qw, wx, wy, wz]
    }
}

/// The upcoming reference.
#[derive(Debug, Clone, PartialEq)]
#[allow(clippy::large_enum_variant)] // 504 bytes inline beat an allocation per query
pub enum Reference {
    /// τ̄: τ(t + k·0.05 s) − x(t), k = 0..=20.
    Lookahead([[f64; 3]; LOOKAHEAD_POINTS]),
    /// A trajectory to sample τ̄ from at trajectory time `t_s`.
    Trajectory {
        trajectory: Arc<PiecewisePolynomial>,
        t_s: f64,
    },
}

/// Which model input the context is built for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ContextKind {
    /// o (10) + τ̄ (63).
    Full,
    /// o (10) + e_p (3).
    NoTraj,
}

impl ContextKind {
    pub fn len(self) -> usize {
        match self {
            Self::Full => OBS_DIM + 3 * LOOKAHEAD_POINTS,
            Self::NoTraj => OBS_DIM + 3,
        }
    }

    pub fn is_empty(self) -> bool {
        false
    }
}

/// Why a query cannot be turned into model input; `field` is relative to the query.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("`{field}`: {msg}")]
pub struct QueryError {
    pub field: String,
    pub msg: String,
}

/// One vehicle's question to the tuner.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleQuery {
    pub vehicle_id: String,
    pub obs: Observation,
    pub reference: Reference,
    /// Cost weights; `None` takes the model's defaults.
    pub weights: Option<[f64; 8]>,
}

impl VehicleQuery {
    /// τ̄ of this query (sampled from the trajectory if needed).
    pub fn lookahead(&self) -> Result<[[f64; 3]; LOOKAHEAD_POINTS], QueryError> {
        match &self.reference {
            Reference::Lookahead(l) => Ok(*l),
            Reference::Trajectory { trajectory, t_s } => {
                let pos = self.obs.pos_world_m.ok_or_else(|| QueryError {
                    field: "state.position_world_m".into(),
                    msg: "required when the reference is a trajectory".into(),
                })?;
                let flat = lookahead(&**trajectory, *t_s, LOOKAHEAD_DT_S, pos);
                Ok(std::array::from_fn(|k| {
                    std::array::from_fn(|a| f64::from(flat[3 * k + a]))
                }))
            }
        }
    }

    /// The model context after the gains.
    pub fn context(&self, kind: ContextKind) -> Result<Vec<f32>, QueryError> {
        let la = self.lookahead()?;
        let mut out = Vec::with_capacity(kind.len());
        out.extend(self.obs.as_array().map(|v| v as f32));
        match kind {
            ContextKind::Full => out.extend(la.iter().flatten().map(|v| *v as f32)),
            // e_p = x(t) − τ(t) = −τ̄₀.
            ContextKind::NoTraj => out.extend(la[0].map(|v| (-v) as f32)),
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn obs(pos: Option<[f64; 3]>) -> Observation {
        Observation {
            vel_world_m_s: [1.0, 2.0, 3.0],
            quat_xyzw: [0.0, 0.0, 0.0, 1.0],
            omega_body_rad_s: [0.1, 0.2, 0.3],
            pos_world_m: pos,
        }
    }

    #[test]
    fn context_layouts() {
        let mut la = [[0.0; 3]; LOOKAHEAD_POINTS];
        for (k, p) in la.iter_mut().enumerate() {
            *p = [k as f64, -(k as f64), 0.5];
        }
        la[0] = [0.1, -0.2, 0.3];
        let q = VehicleQuery {
            vehicle_id: "a".into(),
            obs: obs(None),
            reference: Reference::Lookahead(la),
            weights: None,
        };
        let full = q.context(ContextKind::Full).unwrap();
        assert_eq!(full.len(), 73);
        assert_eq!(
            &full[..10],
            &[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.1, 0.2, 0.3]
        );
        assert_eq!(&full[10..13], &[0.1, -0.2, 0.3]);
        assert_eq!(full[13 + 3 * 4], 5.0);
        let nt = q.context(ContextKind::NoTraj).unwrap();
        assert_eq!(nt.len(), 13);
        assert_eq!(&nt[10..], &[-0.1, 0.2, -0.3]);
    }

    #[test]
    fn trajectory_reference_needs_a_position() {
        let poly = PiecewisePolynomial::new(
            vec![2.0],
            vec![[
                [1.0, 0.5, 0., 0., 0., 0., 0., 0.],
                [0.0; 8],
                [1.0, 0., 0., 0., 0., 0., 0., 0.],
                [0.0; 8],
            ]],
        )
        .unwrap();
        let r = Reference::Trajectory {
            trajectory: Arc::new(poly),
            t_s: 0.0,
        };
        let q = VehicleQuery {
            vehicle_id: "a".into(),
            obs: obs(None),
            reference: r.clone(),
            weights: None,
        };
        assert_eq!(
            q.context(ContextKind::Full).unwrap_err().field,
            "state.position_world_m"
        );
        let q = VehicleQuery {
            obs: obs(Some([1.0, 0.0, 1.0])),
            reference: r,
            ..q
        };
        let la = q.lookahead().unwrap();
        // x(t) = 1 + 0.5 t: τ̄_k = 0.5 · 0.05 k in x, 0 elsewhere.
        for (k, p) in la.iter().enumerate() {
            assert!(
                (p[0] - 0.025 * k as f64).abs() < 1e-6 && p[1].abs() < 1e-9 && p[2].abs() < 1e-9
            );
        }
    }
}
