//! Safety checks of the bridge, each a pure function of its inputs (unit-tested here) that the
//! mission applies every control step:
//!
//! | condition | check | reaction |
//! |---|---|---|
//! | outside the geofence box | [`Safety::check_state`] | controlled landing from where it is |
//! | far outside the fence (`hard_margin_m`) | [`Safety::check_state`] | emergency stop |
//! | tilt above the limit (tumbling) | [`Safety::check_state`] | emergency stop |
//! | non-finite estimate | [`Safety::check_state`] | emergency stop |
//! | state estimate older than `stale_state_s` | [`Safety::check_age`] | blind descent (level, open-loop thrust profile), then motors off |
//! | no estimate for `state_lost_s` in a blind descent | mission | motors off |
//! | link lost | mission | nothing can be sent: the firmware's watchdog levels after 0.5 s and stops the motors after 2 s |
//! | Ctrl-C | mission | emergency stop |
//!
//! Before flight, [`Safety::check_trajectory`] refuses references that leave the fence or
//! need more tilt or thrust than allowed.

use taco_core::FieldError;
use taco_sim::traj::Trajectory;

use crate::position::tilt_rad;
use crate::units::GRAVITY_M_S2;
use crate::vehicle::StateEstimate;

/// Limits of one flight.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SafetyConfig {
    /// Geofence, world frame, m.
    pub fence_min_m: [f64; 3],
    pub fence_max_m: [f64; 3],
    /// Beyond the fence by more than this: emergency stop instead of landing, m.
    pub hard_margin_m: f64,
    /// Actual tilt above this: emergency stop, rad.
    pub max_tilt_rad: f64,
    /// State estimates older than this are stale, s.
    pub stale_state_s: f64,
    /// A blind descent stops the motors after this long, s.
    pub blind_descent_s: f64,
    /// Largest acceleration a reference may ask for, as tilt, rad (checked before flight).
    pub max_reference_tilt_rad: f64,
    /// Largest share of the maximum thrust a reference may ask for.
    pub max_reference_thrust_ratio: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        Self {
            fence_min_m: [-2.0, -2.0, -0.1],
            fence_max_m: [2.0, 2.0, 2.0],
            hard_margin_m: 0.5,
            max_tilt_rad: 60f64.to_radians(),
            stale_state_s: 0.2,
            blind_descent_s: 14.0,
            max_reference_tilt_rad: 25f64.to_radians(),
            max_reference_thrust_ratio: 0.8,
        }
    }
}

/// A safety violation.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Violation {
    #[error("outside the geofence at {pos_world_m:?} m")]
    OutsideFence { pos_world_m: [f64; 3] },
    #[error("far outside the geofence at {pos_world_m:?} m")]
    FarOutsideFence { pos_world_m: [f64; 3] },
    #[error("tilt {tilt_deg:.1}° above the {limit_deg:.1}° limit")]
    Tilt { tilt_deg: f64, limit_deg: f64 },
    #[error("non-finite state estimate")]
    NonFinite,
    #[error("state estimate {age_s:.3} s old (limit {limit_s:.3} s)")]
    Stale { age_s: f64, limit_s: f64 },
}

impl Violation {
    /// Whether the right answer is to cut the motors (otherwise: land).
    pub fn needs_emergency_stop(&self) -> bool {
        matches!(
            self,
            Self::FarOutsideFence { .. } | Self::Tilt { .. } | Self::NonFinite
        )
    }
}

/// Why a trajectory is refused before flight.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum TrajectoryError {
    #[error("the trajectory has no finite duration (give --duration-s)")]
    Infinite,
    #[error(
        "at t = {t_s:.2} s the reference {pos_world_m:?} m leaves the geofence {min:?}..{max:?} m"
    )]
    OutsideFence {
        t_s: f64,
        pos_world_m: [f64; 3],
        min: [f64; 3],
        max: [f64; 3],
    },
    #[error("at t = {t_s:.2} s the reference needs {tilt_deg:.1}° of tilt (limit {limit_deg:.1}°)")]
    TooSteep {
        t_s: f64,
        tilt_deg: f64,
        limit_deg: f64,
    },
    #[error("at t = {t_s:.2} s the reference needs {thrust_n:.3} N (limit {limit_n:.3} N)")]
    TooMuchThrust {
        t_s: f64,
        thrust_n: f64,
        limit_n: f64,
    },
    #[error("the reference is not finite at t = {t_s:.2} s")]
    NonFinite { t_s: f64 },
}

/// The checks with their limits.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Safety {
    pub cfg: SafetyConfig,
}

impl SafetyConfig {
    /// Checks the limits; the error names the field (`fence_min_m[1]`, `stale_state_s`, ...).
    pub fn validate(&self) -> Result<(), FieldError> {
        for k in 0..3 {
            let (a, b) = (self.fence_min_m[k], self.fence_max_m[k]);
            if !(a.is_finite() && b.is_finite() && a < b) {
                let field = if a.is_finite() {
                    "fence_max_m"
                } else {
                    "fence_min_m"
                };
                return Err(FieldError::new(
                    format!("{field}[{k}]"),
                    format!("geofence axis {k}: need finite min < max, got {a} .. {b} m"),
                ));
            }
        }
        let pos = |field: &str, what: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(FieldError::new(
                    field,
                    format!("{what} must be finite and > 0, got {v}"),
                ))
            }
        };
        pos("hard_margin_m", "hard margin", self.hard_margin_m)?;
        pos("stale_state_s", "stale-state timeout", self.stale_state_s)?;
        pos(
            "blind_descent_s",
            "blind-descent time",
            self.blind_descent_s,
        )?;
        if !(self.max_tilt_rad > 0.0 && self.max_tilt_rad < std::f64::consts::PI) {
            return Err(FieldError::new(
                "max_tilt_rad",
                format!(
                    "tilt limit must be in (0°, 180°), got {:.1}°",
                    self.max_tilt_rad.to_degrees()
                ),
            ));
        }
        if !(self.max_reference_tilt_rad > 0.0 && self.max_reference_tilt_rad < 1.4) {
            return Err(FieldError::new(
                "max_reference_tilt_rad",
                format!(
                    "reference tilt limit must be in (0°, 80°), got {:.1}°",
                    self.max_reference_tilt_rad.to_degrees()
                ),
            ));
        }
        if !(self.max_reference_thrust_ratio > 0.0 && self.max_reference_thrust_ratio <= 1.0) {
            return Err(FieldError::new(
                "max_reference_thrust_ratio",
                format!(
                    "reference thrust ratio must be in (0, 1], got {}",
                    self.max_reference_thrust_ratio
                ),
            ));
        }
        Ok(())
    }
}

impl Safety {
    pub fn new(cfg: SafetyConfig) -> Result<Self, FieldError> {
        cfg.validate()?;
        Ok(Self { cfg })
    }

    pub fn inside_fence(&self, p: &[f64; 3], margin_m: f64) -> bool {
        (0..3).all(|k| {
            p[k] >= self.cfg.fence_min_m[k] - margin_m && p[k] <= self.cfg.fence_max_m[k] + margin_m
        })
    }

    /// Checks one state estimate (most severe violation first).
    pub fn check_state(&self, s: &StateEstimate) -> Result<(), Violation> {
        if !s.is_finite() {
            return Err(Violation::NonFinite);
        }
        let tilt = tilt_rad(s.quat_xyzw);
        if tilt > self.cfg.max_tilt_rad {
            return Err(Violation::Tilt {
                tilt_deg: tilt.to_degrees(),
                limit_deg: self.cfg.max_tilt_rad.to_degrees(),
            });
        }
        if !self.inside_fence(&s.pos_world_m, self.cfg.hard_margin_m) {
            return Err(Violation::FarOutsideFence {
                pos_world_m: s.pos_world_m,
            });
        }
        if !self.inside_fence(&s.pos_world_m, 0.0) {
            return Err(Violation::OutsideFence {
                pos_world_m: s.pos_world_m,
            });
        }
        Ok(())
    }

    /// Checks the age of the latest estimate.
    pub fn check_age(&self, age_s: f64) -> Result<(), Violation> {
        if age_s.is_finite() && age_s <= self.cfg.stale_state_s {
            Ok(())
        } else {
            Err(Violation::Stale {
                age_s,
                limit_s: self.cfg.stale_state_s,
            })
        }
    }

    /// Samples `traj` every 10 ms over `[0, duration]`: inside the fence, within the tilt and
    /// thrust a vehicle of `mass_kg` with `max_thrust_n` may use.
    pub fn check_trajectory(
        &self,
        traj: &dyn Trajectory,
        mass_kg: f64,
        max_thrust_n: f64,
    ) -> Result<(), TrajectoryError> {
        let d = traj.duration_s().ok_or(TrajectoryError::Infinite)?;
        let n = (d / 0.01).ceil() as usize;
        let limit_n = self.cfg.max_reference_thrust_ratio * max_thrust_n;
        for k in 0..=n {
            let t = (k as f64 * 0.01).min(d);
            let f = traj.eval(t);
            let a = f.acc_world_m_s2;
            if !(f.pos_world_m.iter().chain(&a).all(|v| v.is_finite())) {
                return Err(TrajectoryError::NonFinite { t_s: t });
            }
            if !self.inside_fence(&f.pos_world_m, 0.0) {
                return Err(TrajectoryError::OutsideFence {
                    t_s: t,
                    pos_world_m: f.pos_world_m,
                    min: self.cfg.fence_min_m,
                    max: self.cfg.fence_max_m,
                });
            }
            let az = a[2] + GRAVITY_M_S2;
            let tilt = a[0].hypot(a[1]).atan2(az);
            if tilt > self.cfg.max_reference_tilt_rad {
                return Err(TrajectoryError::TooSteep {
                    t_s: t,
                    tilt_deg: tilt.to_degrees(),
                    limit_deg: self.cfg.max_reference_tilt_rad.to_degrees(),
                });
            }
            let thrust = mass_kg * (a[0] * a[0] + a[1] * a[1] + az * az).sqrt();
            if thrust > limit_n {
                return Err(TrajectoryError::TooMuchThrust {
                    t_s: t,
                    thrust_n: thrust,
                    limit_n,
                });
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::position::quat_from_euler_zyx;
    use taco_sim::traj::{AnyTrajectory, Hover, MinSnap};

    fn safety() -> Safety {
        Safety::new(SafetyConfig::default()).unwrap()
    }

    fn st(pos: [f64; 3], tilt_rad: f64) -> StateEstimate {
        StateEstimate {
            pos_world_m: pos,
            vel_world_m_s: [0.0; 3],
            quat_xyzw: quat_from_euler_zyx(tilt_rad, 0.0, 0.0),
            omega_body_rad_s: [0.0; 3],
        }
    }

    #[test]
    fn geofence() {
        let s = safety();
        assert_eq!(s.check_state(&st([0.0, 0.0, 1.0], 0.0)), Ok(()));
        let v = s.check_state(&st([2.1, 0.0, 1.0], 0.0)).unwrap_err();
        assert!(matches!(v, Violation::OutsideFence { .. }) && !v.needs_emergency_stop());
        let v = s.check_state(&st([0.0, 0.0, 2.6], 0.0)).unwrap_err();
        assert!(matches!(v, Violation::FarOutsideFence { .. }) && v.needs_emergency_stop());
        assert!(s.check_state(&st([0.0, -2.01, 1.0], 0.0)).is_err());
    }

    #[test]
    fn tilt_limit() {
        let s = safety();
        assert_eq!(s.check_state(&st([0.0, 0.0, 1.0], 0.9)), Ok(()));
        let v = s.check_state(&st([0.0, 0.0, 1.0], 1.1)).unwrap_err();
        assert!(matches!(v, Violation::Tilt { .. }) && v.needs_emergency_stop());
    }

    #[test]
    fn non_finite_state() {
        let v = safety()
            .check_state(&st([f64::NAN, 0.0, 1.0], 0.0))
            .unwrap_err();
        assert_eq!(v, Violation::NonFinite);
        assert!(v.needs_emergency_stop());
    }

    #[test]
    fn stale_state() {
        let s = safety();
        assert_eq!(s.check_age(0.05), Ok(()));
        let v = s.check_age(0.25).unwrap_err();
        assert!(matches!(v, Violation::Stale { .. }) && !v.needs_emergency_stop());
        assert!(s.check_age(f64::NAN).is_err());
        assert!(s.check_age(f64::INFINITY).is_err());
    }

    #[test]
    fn trajectories_are_checked_before_flight() {
        let s = safety();
        let ok = AnyTrajectory::from(
            MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]], 0.5).unwrap(),
        );
        assert_eq!(s.check_trajectory(&ok, 0.03, 0.58), Ok(()));
        let far = AnyTrajectory::from(
            MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [3.0, 0.0, 1.0]], 0.5).unwrap(),
        );
        assert!(matches!(
            s.check_trajectory(&far, 0.03, 0.58),
            Err(TrajectoryError::OutsideFence { .. })
        ));
        let fast = AnyTrajectory::from(
            MinSnap::with_avg_speed(&[[0.0, 0.0, 1.0], [1.5, 0.0, 1.0]], 4.0).unwrap(),
        );
        assert!(matches!(
            s.check_trajectory(&fast, 0.03, 0.58),
            Err(TrajectoryError::TooSteep { .. })
        ));
        let climb = AnyTrajectory::from(
            MinSnap::with_avg_speed(&[[0.0, 0.0, 0.2], [0.0, 0.0, 1.9]], 3.0).unwrap(),
        );
        assert!(matches!(
            s.check_trajectory(&climb, 0.03, 0.58),
            Err(TrajectoryError::TooMuchThrust { .. })
        ));
        let hover = AnyTrajectory::from(Hover {
            pos_world_m: [0.0, 0.0, 1.0],
        });
        assert_eq!(
            s.check_trajectory(&hover, 0.03, 0.58),
            Err(TrajectoryError::Infinite)
        );
    }

    #[test]
    fn config_is_validated() {
        let field = |c: SafetyConfig| Safety::new(c).unwrap_err().field;
        let mut c = SafetyConfig::default();
        c.fence_min_m[1] = 3.0;
        assert_eq!(field(c), "fence_max_m[1]");
        assert!(Safety::new(c).unwrap_err().msg.contains("axis 1"));
        c.fence_min_m[1] = f64::NAN;
        assert_eq!(field(c), "fence_min_m[1]");
        let d = SafetyConfig::default();
        for (c, want) in [
            (
                SafetyConfig {
                    stale_state_s: 0.0,
                    ..d
                },
                "stale_state_s",
            ),
            (
                SafetyConfig {
                    hard_margin_m: f64::NAN,
                    ..d
                },
                "hard_margin_m",
            ),
            (
                SafetyConfig {
                    blind_descent_s: -1.0,
                    ..d
                },
                "blind_descent_s",
            ),
            (
                SafetyConfig {
                    max_tilt_rad: 4.0,
                    ..d
                },
                "max_tilt_rad",
            ),
            (
                SafetyConfig {
                    max_reference_tilt_rad: 1.5,
                    ..d
                },
                "max_reference_tilt_rad",
            ),
            (
                SafetyConfig {
                    max_reference_thrust_ratio: 1.5,
                    ..d
                },
                "max_reference_thrust_ratio",
            ),
        ] {
            assert_eq!(field(c), want);
        }
        assert!(Safety::new(d).is_ok());
    }
}
