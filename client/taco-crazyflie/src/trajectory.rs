//! What to fly: a `uav_trajectories` / Crazyswarm CSV (optionally shifted), or a generated
//! figure-8 or circle (minimum-snap through points on the curve: starts and ends at rest).

use std::path::Path;

use taco_core::FieldError;
use taco_sim::traj::{AnyTrajectory, MinSnap, PiecewisePolynomial, TIME_SCALE_RANGE, TrajError};

use crate::error::BridgeError;

/// Loads a Crazyswarm CSV, adds `offset_world_m` to every position and stretches time by
/// `time_scale` (Crazyswarm's `timescale`: 2 flies it half as fast).
pub fn from_csv(
    path: &Path,
    offset_world_m: [f64; 3],
    time_scale: f64,
) -> Result<AnyTrajectory, BridgeError> {
    if !(time_scale.is_finite() && TIME_SCALE_RANGE.contains(&time_scale)) {
        return Err(FieldError::new(
            "time_scale",
            format!(
                "time scale must be in {} ..= {}, got {time_scale}",
                TIME_SCALE_RANGE.start(),
                TIME_SCALE_RANGE.end()
            ),
        )
        .into());
    }
    let p = PiecewisePolynomial::from_csv_path(path).map_err(TrajError::from)?;
    Ok(AnyTrajectory::Piecewise(
        p.shifted_scaled(offset_world_m, time_scale)
            .map_err(TrajError::from)?,
    ))
}

/// A generated shape.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapeSpec {
    pub center_world_m: [f64; 3],
    /// Half-width of the figure-8, radius of the circle, m.
    pub size_m: f64,
    pub speed_m_s: f64,
    pub loops: u32,
}

impl ShapeSpec {
    /// Checks the settings; the error names the field.
    pub fn validate(&self) -> Result<(), FieldError> {
        if !(self.size_m >= 0.2 && self.size_m <= 2.0) {
            return Err(FieldError::new(
                "size_m",
                format!("size must be 0.2 ..= 2 m, got {}", self.size_m),
            ));
        }
        if !(self.speed_m_s > 0.05 && self.speed_m_s <= 2.0) {
            return Err(FieldError::new(
                "speed_m_s",
                format!("speed must be in (0.05, 2] m/s, got {}", self.speed_m_s),
            ));
        }
        if !(1..=10).contains(&self.loops) {
            return Err(FieldError::new(
                "loops",
                format!("loops must be 1 ..= 10, got {}", self.loops),
            ));
        }
        if !self.center_world_m.iter().all(|v| v.is_finite()) {
            return Err(FieldError::new("center_world_m", "center must be finite"));
        }
        Ok(())
    }

    fn through(
        &self,
        points: impl Fn(f64) -> [f64; 2],
        per_loop: usize,
    ) -> Result<AnyTrajectory, BridgeError> {
        self.validate()?;
        let n = per_loop * self.loops as usize;
        let c = self.center_world_m;
        let wps: Vec<[f64; 3]> = (0..=n)
            .map(|i| {
                let [x, y] = points(std::f64::consts::TAU * i as f64 / per_loop as f64);
                [c[0] + x, c[1] + y, c[2]]
            })
            .collect();
        Ok(MinSnap::with_avg_speed(&wps, self.speed_m_s)
            .map(AnyTrajectory::from)
            .map_err(TrajError::from)?)
    }

    /// A lemniscate x = a sin θ, y = (a/2) sin 2θ through its centre, `loops` times.
    pub fn figure8(&self) -> Result<AnyTrajectory, BridgeError> {
        let a = self.size_m;
        self.through(|t| [a * t.sin(), 0.5 * a * (2.0 * t).sin()], 8)
    }

    /// A circle through `center + (r, 0)`, counter-clockwise.
    pub fn circle(&self) -> Result<AnyTrajectory, BridgeError> {
        let r = self.size_m;
        self.through(|t| [r * t.cos(), r * t.sin()], 8)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::traj::{CsvError, Trajectory};

    #[test]
    fn shapes_start_and_end_at_rest() {
        let s = ShapeSpec {
            center_world_m: [0.0, 0.0, 1.0],
            size_m: 0.5,
            speed_m_s: 0.5,
            loops: 1,
        };
        for t in [s.figure8().unwrap(), s.circle().unwrap()] {
            let d = t.duration_s().unwrap();
            assert!(d > 3.0 && d < 20.0, "{d}");
            assert!(t.eval(0.0).vel_world_m_s.iter().all(|v| v.abs() < 1e-12));
            let e = t.eval(d);
            assert!(e.vel_world_m_s.iter().all(|v| v.abs() < 1e-9));
            assert!((e.pos_world_m[2] - 1.0).abs() < 1e-9);
        }
        assert!((s.figure8().unwrap().eval(0.0).pos_world_m[0]).abs() < 1e-12);
        let field = |r: Result<AnyTrajectory, BridgeError>| {
            r.unwrap_err().field_error().map(|e| e.field.clone())
        };
        assert_eq!(
            field(ShapeSpec { size_m: 5.0, ..s }.figure8()).as_deref(),
            Some("size_m")
        );
        assert_eq!(
            field(ShapeSpec { loops: 0, ..s }.circle()).as_deref(),
            Some("loops")
        );
        assert_eq!(
            field(
                ShapeSpec {
                    speed_m_s: 0.0,
                    ..s
                }
                .circle()
            )
            .as_deref(),
            Some("speed_m_s")
        );
        assert_eq!(
            field(
                ShapeSpec {
                    center_world_m: [f64::NAN, 0.0, 1.0],
                    ..s
                }
                .circle()
            )
            .as_deref(),
            Some("center_world_m")
        );
    }

    #[test]
    fn csv_is_shifted_and_stretched() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../sim/data/figure8.csv");
        let a = from_csv(&path, [0.0; 3], 1.0).unwrap();
        let b = from_csv(&path, [0.5, -0.5, 0.2], 2.0).unwrap();
        assert!((b.duration_s().unwrap() - 2.0 * a.duration_s().unwrap()).abs() < 1e-9);
        let (fa, fb) = (a.eval(1.3), b.eval(2.6));
        for k in 0..3 {
            assert!((fb.pos_world_m[k] - fa.pos_world_m[k] - [0.5, -0.5, 0.2][k]).abs() < 1e-9);
            assert!((fb.vel_world_m_s[k] - 0.5 * fa.vel_world_m_s[k]).abs() < 1e-9);
            assert!((fb.acc_world_m_s2[k] - 0.25 * fa.acc_world_m_s2[k]).abs() < 1e-9);
        }
        let missing = from_csv(Path::new("/nonexistent.csv"), [0.0; 3], 1.0).unwrap_err();
        assert!(
            matches!(
                &missing,
                BridgeError::Trajectory(TrajError::Csv(CsvError::Io { path, .. }))
                    if path == Path::new("/nonexistent.csv")
            ),
            "{missing:?}"
        );
        assert!(missing.to_string().contains("nonexistent"), "{missing}");
        let e = from_csv(&path, [0.0; 3], 0.1).unwrap_err();
        assert_eq!(e.field_error().unwrap().field, "time_scale");
        assert!(e.to_string().contains("time scale"), "{e}");
    }
}
