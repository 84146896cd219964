//! Building model input rows from domain values, so that callers never index features by hand.

use crate::error::InputError;
use taco_core::ModelKind;
use taco_core::NUM_GAINS;
use taco_core::layout::{FULL_INPUT_DIM, LOOKAHEAD_POINTS, NOTRAJ_INPUT_DIM, OBS_DIM};

/// Gains g in gain order ([`taco_core::GAIN_NAMES`]).
pub type Gains = [f64; NUM_GAINS];
/// Observation o = [vx, vy, vz (world, m/s), qx, qy, qz, qw (world_from_body), wx, wy, wz (body, rad/s)].
pub type Obs = [f64; OBS_DIM];
/// τ̄: τ(t + k·0.05 s) − x(t) for k = 0..=20, world x, y, z, m.
pub type Lookahead = [[f64; 3]; LOOKAHEAD_POINTS];

/// Everything but the gains: what the predictor is conditioned on.
// A plain value (≤ 600 bytes) passed by reference; boxing the lookahead would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Context {
    /// Input of the Full model: observation and trajectory lookahead.
    Full { obs: Obs, lookahead: Lookahead },
    /// Input of the No-Traj model: observation and current position error
    /// e = x(t) − τ(t) (world, m; the dataset's `pos_err`, i.e. −τ̄₀).
    NoTraj { obs: Obs, pos_err: [f64; 3] },
}

impl Context {
    /// The model kind this context is an input of.
    pub fn kind(&self) -> ModelKind {
        match self {
            Self::Full { .. } => ModelKind::Full,
            Self::NoTraj { .. } => ModelKind::NoTraj,
        }
    }

    /// Writes the row for `gains` into `out` (length = the kind's input dim).
    fn write_row(&self, gains: &Gains, out: &mut [f32]) {
        let (obs, tail): (&Obs, &[f64]) = match self {
            Self::Full { obs, lookahead } => (obs, lookahead.as_flattened()),
            Self::NoTraj { obs, pos_err } => (obs, pos_err),
        };
        debug_assert_eq!(out.len(), NUM_GAINS + OBS_DIM + tail.len());
        for (o, v) in out.iter_mut().zip(gains.iter().chain(obs).chain(tail)) {
            *o = *v as f32;
        }
    }

    /// The input row for `gains`.
    pub fn row(&self, gains: &Gains) -> Vec<f32> {
        let mut out = vec![0.0; self.kind().input_dim()];
        self.write_row(gains, &mut out);
        out
    }
}

/// One Full-model input row: [g (8), o (10), τ̄ (21 × 3, point-major)].
pub fn full_row(gains: &Gains, obs: &Obs, lookahead: &Lookahead) -> [f32; FULL_INPUT_DIM] {
    let mut out = [0.0; FULL_INPUT_DIM];
    Context::Full {
        obs: *obs,
        lookahead: *lookahead,
    }
    .write_row(gains, &mut out);
    out
}

/// One No-Traj-model input row: [g (8), o (10), e (3)].
pub fn notraj_row(gains: &Gains, obs: &Obs, pos_err: &[f64; 3]) -> [f32; NOTRAJ_INPUT_DIM] {
    let mut out = [0.0; NOTRAJ_INPUT_DIM];
    Context::NoTraj {
        obs: *obs,
        pos_err: *pos_err,
    }
    .write_row(gains, &mut out);
    out
}

/// A row-major input batch for one model kind.
#[derive(Debug, Clone, PartialEq)]
pub struct InputBatch {
    kind: ModelKind,
    data: Vec<f32>,
}

impl InputBatch {
    /// An empty batch for `kind`.
    pub fn new(kind: ModelKind) -> Self {
        Self {
            kind,
            data: Vec::new(),
        }
    }

    /// An empty batch with room for `rows` rows.
    pub fn with_capacity(kind: ModelKind, rows: usize) -> Self {
        Self {
            kind,
            data: Vec::with_capacity(rows * kind.input_dim()),
        }
    }

    pub fn kind(&self) -> ModelKind {
        self.kind
    }

    /// Input width D.
    pub fn input_dim(&self) -> usize {
        self.kind.input_dim()
    }

    pub fn rows(&self) -> usize {
        self.data.len() / self.input_dim()
    }

    pub fn is_empty(&self) -> bool {
        self.data.is_empty()
    }

    /// The rows, flattened (length rows × D).
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    pub fn clear(&mut self) {
        self.data.clear();
    }

    /// Appends the row of `gains` in `ctx`; refuses a context of the other model kind.
    pub fn push(&mut self, gains: &Gains, ctx: &Context) -> Result<(), InputError> {
        if ctx.kind() != self.kind {
            return Err(InputError::WrongKind {
                expected: self.kind,
                found: ctx.kind(),
            });
        }
        let start = self.data.len();
        self.data.resize(start + self.input_dim(), 0.0);
        ctx.write_row(gains, &mut self.data[start..]);
        Ok(())
    }

    /// Appends one row per gain vector, all in the same context (a gain search step).
    pub fn push_gains(&mut self, gains: &[Gains], ctx: &Context) -> Result<(), InputError> {
        self.data.reserve(gains.len() * self.input_dim());
        gains.iter().try_for_each(|g| self.push(g, ctx))
    }

    /// Appends a prebuilt row (its length must be D).
    pub fn push_row(&mut self, row: &[f32]) -> Result<(), InputError> {
        if row.len() != self.input_dim() {
            return Err(InputError::Length {
                rows: 1,
                input_dim: self.input_dim(),
                expected: self.input_dim(),
                found: row.len(),
            });
        }
        self.data.extend_from_slice(row);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gains() -> Gains {
        std::array::from_fn(|i| 1.0 + i as f64)
    }
    fn obs() -> Obs {
        std::array::from_fn(|i| 100.0 + i as f64)
    }

    #[test]
    fn full_row_puts_each_value_under_its_name() {
        let la: Lookahead = std::array::from_fn(|k| [k as f64, 0.5 + k as f64, -(k as f64)]);
        let row = full_row(&gains(), &obs(), &la);
        let layout = ModelKind::Full.input_layout();
        let at = |name: &str| row[layout.iter().position(|n| n == name).unwrap()];
        assert_eq!(at("kp_x"), 1.0);
        assert_eq!(at("k_omega"), 8.0);
        assert_eq!(at("vx_world_m_s"), 100.0);
        assert_eq!(at("qw"), 106.0);
        assert_eq!(at("wz_body_rad_s"), 109.0);
        assert_eq!(at("tau0_x"), 0.0);
        assert_eq!(at("tau7_y"), 7.5);
        assert_eq!(at("tau20_z"), -20.0);
    }

    #[test]
    fn notraj_row_and_batches() {
        let row = notraj_row(&gains(), &obs(), &[0.1, 0.2, 0.3]);
        let layout = ModelKind::NoTraj.input_layout();
        let at = |name: &str| row[layout.iter().position(|n| n == name).unwrap()];
        assert_eq!(at("k_r"), 7.0);
        assert_eq!(at("qx"), 103.0);
        assert_eq!(at("ey_world_m"), 0.2f32);

        let ctx = Context::NoTraj {
            obs: obs(),
            pos_err: [0.1, 0.2, 0.3],
        };
        assert_eq!(ctx.row(&gains()), row.to_vec());
        let mut b = InputBatch::new(ModelKind::NoTraj);
        b.push_gains(&[gains(), gains()], &ctx).unwrap();
        b.push_row(&row).unwrap();
        assert_eq!(b.rows(), 3);
        assert_eq!(&b.as_slice()[42..], &row[..]);
        assert!(matches!(
            b.push_row(&row[1..]),
            Err(InputError::Length { found: 20, .. })
        ));
        let full = Context::Full {
            obs: obs(),
            lookahead: [[0.0; 3]; LOOKAHEAD_POINTS],
        };
        assert_eq!(
            b.push(&gains(), &full),
            Err(InputError::WrongKind {
                expected: ModelKind::NoTraj,
                found: ModelKind::Full
            })
        );
        assert_eq!(b.rows(), 3);
    }
}
