//! Reference trajectories: the flat outputs σ = (x, y, z, ψ) and their derivatives that the
//! SE(3) controller tracks (Mellinger & Kumar 2011). Every generator is a pure function of time.
//!
//! This module is self-contained (it only depends on `nalgebra`, `rand*`, `serde`, `thiserror`)
//! so that dataset generation and the server's trajectory adaptation can use it without the
//! vehicle model.

/// Flat outputs of a trajectory at one instant (world frame, z up).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct FlatOutput {
    pub pos_world_m: [f64; 3],
    pub vel_world_m_s: [f64; 3],
    pub acc_world_m_s2: [f64; 3],
    /// Zero where a generator has no jerk (ZigZag).
    pub jerk_world_m_s3: [f64; 3],
    /// Zero where a generator has no snap (ZigZag).
    pub snap_world_m_s4: [f64; 3],
    pub yaw_rad: f64,
    pub yaw_rate_rad_s: f64,
}

/// A reference the controller can follow. Implementations are immutable and cheap to evaluate.
pub trait Trajectory: Send + Sync + std::fmt::Debug {
    /// Flat outputs at time `t_s` (seconds since the trajectory start). Past the end a finite
    /// trajectory holds its final point (zero derivatives); before 0 it holds its start.
    fn eval(&self, t_s: f64) -> FlatOutput;
    /// Total duration in seconds, `None` for periodic/infinite references (circle, hover, Lissajous).
    fn duration_s(&self) -> Option<f64>;

    /// What the SE(3) controller reads at `t_s`: position, velocity, acceleration, yaw and yaw
    /// rate. Equal to the matching fields of [`eval`](Self::eval); generators override it when
    /// skipping jerk and snap saves time (the batched simulator calls it every step).
    #[inline]
    fn eval_control(&self, t_s: f64) -> ControlReference {
        ControlReference::from(&self.eval(t_s))
    }

    /// For piecewise polynomials inside their time span: the active segment's coefficients and
    /// the segment-local time, so the batched simulator can evaluate four vehicles' references
    /// in SIMD lanes ([`PolyPiece::control_reference`] is the scalar form of the same
    /// arithmetic). `None` (the default) means "use [`eval_control`](Self::eval_control)".
    #[inline]
    fn poly_piece(&self, _t_s: f64) -> Option<PolyPiece<'_>> {
        None
    }
}

/// One segment of a piecewise polynomial at a local time (see [`Trajectory::poly_piece`]).
#[derive(Debug, Clone, Copy)]
pub struct PolyPiece<'a> {
    /// Ascending-power coefficients of x, y, z, yaw in physical segment-local time.
    pub coeffs: &'a SegmentCoeffs,
    pub tau_s: f64,
}

impl PolyPiece<'_> {
    /// Position, velocity, acceleration (and yaw, yaw rate) by Horner's scheme with derivative
    /// accumulators, with fused multiply-adds: p ← p τ + c_j, p' ← p' τ + p, p'' ← p'' τ + 2 p'.
    #[inline]
    pub fn control_reference(&self) -> ControlReference {
        let t = self.tau_s;
        let h = |c: &Poly7| {
            let (mut p, mut d1, mut d2) = (0.0f64, 0.0f64, 0.0f64);
            for &cj in c.iter().rev() {
                d2 = d2.mul_add(t, 2.0 * d1);
                d1 = d1.mul_add(t, p);
                p = p.mul_add(t, cj);
            }
            [p, d1, d2]
        };
        let [x, y, z, yaw] = [
            h(&self.coeffs[0]),
            h(&self.coeffs[1]),
            h(&self.coeffs[2]),
            h(&self.coeffs[3]),
        ];
        ControlReference {
            pos_world_m: [x[0], y[0], z[0]],
            vel_world_m_s: [x[1], y[1], z[1]],
            acc_world_m_s2: [x[2], y[2], z[2]],
            yaw_rad: yaw[0],
            yaw_rate_rad_s: yaw[1],
        }
    }
}

/// The subset of [`FlatOutput`] the SE(3) controller uses (RotorPy ignores jerk and snap).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlReference {
    pub pos_world_m: [f64; 3],
    pub vel_world_m_s: [f64; 3],
    pub acc_world_m_s2: [f64; 3],
    pub yaw_rad: f64,
    pub yaw_rate_rad_s: f64,
}

impl From<&FlatOutput> for ControlReference {
    #[inline]
    fn from(f: &FlatOutput) -> Self {
        Self {
            pos_world_m: f.pos_world_m,
            vel_world_m_s: f.vel_world_m_s,
            acc_world_m_s2: f.acc_world_m_s2,
            yaw_rad: f.yaw_rad,
            yaw_rate_rad_s: f.yaw_rate_rad_s,
        }
    }
}

/// `Trajectory` for a type whose reference is its `poly: PiecewisePolynomial` field (MinSnap,
/// its null-space perturbations), plus the conversion into that polynomial (`into_polynomial`).
macro_rules! trajectory_of_polynomial {
    ($t:ty) => {
        impl $crate::traj::Trajectory for $t {
            #[inline]
            fn eval(&self, t_s: f64) -> $crate::traj::FlatOutput {
                $crate::traj::Trajectory::eval(&self.poly, t_s)
            }

            fn duration_s(&self) -> Option<f64> {
                $crate::traj::Trajectory::duration_s(&self.poly)
            }

            #[inline]
            fn eval_control(&self, t_s: f64) -> $crate::traj::ControlReference {
                $crate::traj::Trajectory::eval_control(&self.poly, t_s)
            }

            #[inline]
            fn poly_piece(&self, t_s: f64) -> Option<$crate::traj::PolyPiece<'_>> {
                $crate::traj::Trajectory::poly_piece(&self.poly, t_s)
            }
        }

        impl From<$t> for $crate::traj::PiecewisePolynomial {
            fn from(x: $t) -> Self {
                x.into_polynomial()
            }
        }
    };
}
pub(crate) use trajectory_of_polynomial;

pub mod analytic;
pub mod minsnap;
pub mod piecewise;
pub mod random_poly;
pub mod sampler;
pub mod zigzag;

pub use analytic::{Circle, Hover, Lissajous2D, Lissajous3D};
pub use minsnap::{
    MIN_WAYPOINT_SPACING_M, MinSnap, MinSnapError, normalised_coefficients, null_space_basis,
    piecewise_from_normalised, sample_matrix_on,
};
pub use piecewise::{
    CsvError, PiecewiseError, PiecewisePolynomial, Poly7, SegmentCoeffs, TIME_SCALE_RANGE,
};
pub use random_poly::{RandomPolynomial, sample_null_space_coords};
pub use sampler::{SamplerError, WaypointSampler};
pub use zigzag::{ZigZag, ZigZagConfig, ZigZagError};

/// Any error of the trajectory generators (what [`crate::SimError::Trajectory`] wraps).
#[derive(Debug, thiserror::Error)]
pub enum TrajError {
    #[error(transparent)]
    MinSnap(#[from] MinSnapError),
    #[error(transparent)]
    Piecewise(#[from] PiecewiseError),
    #[error(transparent)]
    ZigZag(#[from] ZigZagError),
    #[error(transparent)]
    Sampler(#[from] SamplerError),
    #[error(transparent)]
    Csv(#[from] CsvError),
}

/// Every reference generator behind one enum, dispatched statically (no vtable, no allocation
/// in [`Trajectory::eval`]) for the batched simulator. MinSnap and random-polynomial
/// trajectories become [`AnyTrajectory::Piecewise`]. Serde form: `{"type": "hover" | "circle" |
/// "lissajous2d" | "lissajous3d" | "zigzag" | "piecewise", ...fields}`; the analytic variants
/// accept the scenario-schema field names.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum AnyTrajectory {
    Hover(Hover),
    Circle(Circle),
    Lissajous2D(Lissajous2D),
    Lissajous3D(Lissajous3D),
    ZigZag(ZigZag),
    Piecewise(PiecewisePolynomial),
}

impl Trajectory for AnyTrajectory {
    #[inline]
    fn eval(&self, t_s: f64) -> FlatOutput {
        match self {
            Self::Hover(t) => t.eval(t_s),
            Self::Circle(t) => t.eval(t_s),
            Self::Lissajous2D(t) => t.eval(t_s),
            Self::Lissajous3D(t) => t.eval(t_s),
            Self::ZigZag(t) => t.eval(t_s),
            Self::Piecewise(t) => t.eval(t_s),
        }
    }

    #[inline]
    fn poly_piece(&self, t_s: f64) -> Option<PolyPiece<'_>> {
        match self {
            Self::Piecewise(t) => t.poly_piece(t_s),
            _ => None,
        }
    }

    #[inline]
    fn eval_control(&self, t_s: f64) -> ControlReference {
        match self {
            Self::Hover(t) => t.eval_control(t_s),
            Self::Circle(t) => t.eval_control(t_s),
            Self::Lissajous2D(t) => t.eval_control(t_s),
            Self::Lissajous3D(t) => t.eval_control(t_s),
            Self::ZigZag(t) => t.eval_control(t_s),
            Self::Piecewise(t) => t.eval_control(t_s),
        }
    }

    fn duration_s(&self) -> Option<f64> {
        match self {
            Self::Hover(t) => t.duration_s(),
            Self::Circle(t) => t.duration_s(),
            Self::Lissajous2D(t) => t.duration_s(),
            Self::Lissajous3D(t) => t.duration_s(),
            Self::ZigZag(t) => t.duration_s(),
            Self::Piecewise(t) => t.duration_s(),
        }
    }
}

macro_rules! any_from {
    ($($variant:ident($ty:ty)),* $(,)?) => {
        $(impl From<$ty> for AnyTrajectory {
            fn from(t: $ty) -> Self {
                Self::$variant(t)
            }
        })*
    };
}

any_from!(
    Hover(Hover),
    Circle(Circle),
    Lissajous2D(Lissajous2D),
    Lissajous3D(Lissajous3D),
    ZigZag(ZigZag),
    Piecewise(PiecewisePolynomial),
);

impl From<MinSnap> for AnyTrajectory {
    fn from(m: MinSnap) -> Self {
        Self::Piecewise(m.into_polynomial())
    }
}

impl From<&MinSnap> for AnyTrajectory {
    fn from(m: &MinSnap) -> Self {
        Self::Piecewise(m.polynomial().clone())
    }
}

impl From<RandomPolynomial> for AnyTrajectory {
    fn from(r: RandomPolynomial) -> Self {
        Self::Piecewise(r.into_polynomial())
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // per-axis indexing reads more clearly in tests
mod tests {
    use super::*;

    #[test]
    fn any_trajectory_dispatch_and_schema_json() {
        let c: AnyTrajectory = serde_json::from_str(
            r#"{"type": "circle", "center": [0, 0, 1], "radius": [1, 1, 0.3], "freq_hz": [0.3, 0.3, 0.3]}"#,
        )
        .unwrap();
        let direct = Circle {
            center_world_m: [0.0, 0.0, 1.0],
            radius_m: [1.0, 1.0, 0.3],
            freq_hz: [0.3, 0.3, 0.3],
        };
        assert_eq!(c, AnyTrajectory::Circle(direct));
        assert_eq!(c.eval(0.37), direct.eval(0.37));
        assert_eq!(c.duration_s(), None);
        let h: AnyTrajectory =
            serde_json::from_str(r#"{"type": "hover", "position": [0, 0, 1]}"#).unwrap();
        assert_eq!(h.eval(3.0).pos_world_m, [0.0, 0.0, 1.0]);
        let l: AnyTrajectory = serde_json::from_str(
            r#"{"type": "lissajous2d", "A": 1, "B": 1, "a": 1, "b": 2, "delta": 0, "x_offset": 0, "y_offset": 0, "height": 1}"#,
        )
        .unwrap();
        assert!(matches!(l, AnyTrajectory::Lissajous2D(_)));

        let ms = MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, 1.0]], 1.0)
            .unwrap();
        let any: AnyTrajectory = (&ms).into();
        assert_eq!(any.eval(0.8), ms.eval(0.8));
        assert_eq!(any.duration_s(), Some(2.0));
        for t in [
            any.clone(),
            AnyTrajectory::from(ZigZag::new([0.0; 3], &[[1.0, 0.0, 0.0]], &[1.0]).unwrap()),
            AnyTrajectory::from(Lissajous3D {
                offset_world_m: [0.0; 3],
                amplitude_m: [1.0; 3],
                freq_rad_s: [1.0, 2.0, 3.0],
                phase_rad: [0.0; 3],
            }),
        ] {
            // serde_json (without `float_roundtrip`) may differ in the last bit.
            let json = serde_json::to_string(&t).unwrap();
            let back: AnyTrajectory = serde_json::from_str(&json).unwrap();
            assert_eq!(std::mem::discriminant(&back), std::mem::discriminant(&t));
            assert_eq!(back.duration_s(), t.duration_s());
            for time in [0.0, 0.3, 1.7, 5.0] {
                let (a, b) = (back.eval(time), t.eval(time));
                for i in 0..3 {
                    assert!(
                        (a.pos_world_m[i] - b.pos_world_m[i]).abs() < 1e-12,
                        "{json}"
                    );
                    assert!(
                        (a.vel_world_m_s[i] - b.vel_world_m_s[i]).abs() < 1e-12,
                        "{json}"
                    );
                }
            }
        }
    }
}
