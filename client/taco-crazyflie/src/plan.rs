//! Flight plans: take-off to the trajectory's start, hold, track, hold, land — one reference
//! over the whole flight (a [`Trajectory`], so the gain requests' 1 s lookahead runs across
//! leg boundaries), plus the abort landing from wherever the vehicle is.

use std::sync::Arc;

use taco_sim::traj::{AnyTrajectory, FlatOutput, Trajectory};

/// A rest-to-rest straight move with a quintic (minimum-jerk) time law.
#[derive(Debug, Clone, PartialEq)]
pub struct Transit {
    pub from_world_m: [f64; 3],
    pub to_world_m: [f64; 3],
    pub duration_s: f64,
    pub yaw_rad: f64,
}

impl Transit {
    /// A move at most `max_speed_m_s` fast (the quintic's peak speed is 1.875 d/T), at least
    /// `min_s` long.
    pub fn new(from: [f64; 3], to: [f64; 3], max_speed_m_s: f64, min_s: f64, yaw_rad: f64) -> Self {
        let d = (0..3)
            .map(|k| (to[k] - from[k]).powi(2))
            .sum::<f64>()
            .sqrt();
        Self {
            from_world_m: from,
            to_world_m: to,
            duration_s: (1.875 * d / max_speed_m_s).max(min_s),
            yaw_rad,
        }
    }

    /// Standing still at `p` for `duration_s`.
    pub fn hold(p: [f64; 3], duration_s: f64, yaw_rad: f64) -> Self {
        Self {
            from_world_m: p,
            to_world_m: p,
            duration_s,
            yaw_rad,
        }
    }
}

impl Trajectory for Transit {
    fn eval(&self, t_s: f64) -> FlatOutput {
        let tt = self.duration_s;
        let s = (t_s / tt).clamp(0.0, 1.0);
        let inside = t_s > 0.0 && t_s < tt;
        // p(s) = 10s³ − 15s⁴ + 6s⁵ and its derivatives in s.
        let (s2, s3) = (s * s, s * s * s);
        let h = [
            10.0 * s3 - 15.0 * s3 * s + 6.0 * s3 * s2,
            30.0 * s2 - 60.0 * s3 + 30.0 * s2 * s2,
            60.0 * s - 180.0 * s2 + 120.0 * s3,
            60.0 - 360.0 * s + 360.0 * s2,
            -360.0 + 720.0 * s,
        ];
        let d: [f64; 3] = std::array::from_fn(|k| self.to_world_m[k] - self.from_world_m[k]);
        let der = |n: usize| -> [f64; 3] {
            if !inside {
                return [0.0; 3];
            }
            let f = h[n] / tt.powi(n as i32);
            d.map(|c| c * f)
        };
        FlatOutput {
            pos_world_m: std::array::from_fn(|k| self.from_world_m[k] + d[k] * h[0]),
            vel_world_m_s: der(1),
            acc_world_m_s2: der(2),
            jerk_world_m_s3: der(3),
            snap_world_m_s4: der(4),
            yaw_rad: self.yaw_rad,
            yaw_rate_rad_s: 0.0,
        }
    }

    fn duration_s(&self) -> Option<f64> {
        Some(self.duration_s)
    }
}

/// What a leg is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegKind {
    TakeOff,
    Hold,
    Track,
    Land,
}

#[derive(Debug, Clone)]
pub enum LegReference {
    Transit(Transit),
    Trajectory(Arc<AnyTrajectory>),
}

impl LegReference {
    fn eval(&self, t_s: f64) -> FlatOutput {
        match self {
            Self::Transit(t) => t.eval(t_s),
            Self::Trajectory(t) => t.eval(t_s),
        }
    }
}

/// One leg of a plan.
#[derive(Debug, Clone)]
pub struct Leg {
    pub kind: LegKind,
    pub reference: LegReference,
    pub duration_s: f64,
    /// Whether the gain loop runs during this leg.
    pub tune: bool,
}

/// Settings of the planned legs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanConfig {
    pub takeoff_speed_m_s: f64,
    pub land_speed_m_s: f64,
    /// Hover at the trajectory start before tracking, s.
    pub hold_start_s: f64,
    /// Hover at the end before landing, s.
    pub hold_end_s: f64,
    /// The landing reference ends this far below the ground (so the vehicle settles), m.
    pub land_below_ground_m: f64,
}

impl Default for PlanConfig {
    fn default() -> Self {
        Self {
            takeoff_speed_m_s: 0.5,
            land_speed_m_s: 0.3,
            hold_start_s: 1.0,
            hold_end_s: 0.5,
            land_below_ground_m: 0.1,
        }
    }
}

/// Legs back to back on one time axis (seconds from the plan's start).
#[derive(Debug, Clone)]
pub struct Plan {
    legs: Vec<Leg>,
    starts_s: Vec<f64>,
    total_s: f64,
    pub ground_z_m: f64,
}

impl Plan {
    fn from_legs(legs: Vec<Leg>, ground_z_m: f64) -> Self {
        let mut starts_s = Vec::with_capacity(legs.len());
        let mut t = 0.0;
        for l in &legs {
            starts_s.push(t);
            t += l.duration_s;
        }
        Self {
            legs,
            starts_s,
            total_s: t,
            ground_z_m,
        }
    }

    /// The whole flight from the vehicle resting at `start_world_m`: straight up to the
    /// trajectory's start height, across to its start, hold, track, hold, straight down.
    pub fn flight(start_world_m: [f64; 3], traj: Arc<AnyTrajectory>, cfg: &PlanConfig) -> Self {
        let ground = start_world_m[2];
        let duration = traj.duration_s().unwrap_or(0.0);
        let first = traj.eval(0.0);
        let last = traj.eval(duration);
        let (p0, p1) = (first.pos_world_m, last.pos_world_m);
        let mut legs = Vec::new();
        let above = [start_world_m[0], start_world_m[1], p0[2]];
        let leg = |kind, t: Transit, tune| Leg {
            kind,
            duration_s: t.duration_s,
            reference: LegReference::Transit(t),
            tune,
        };
        legs.push(leg(
            LegKind::TakeOff,
            Transit::new(
                start_world_m,
                above,
                cfg.takeoff_speed_m_s,
                1.5,
                first.yaw_rad,
            ),
            false,
        ));
        if (above[0] - p0[0]).hypot(above[1] - p0[1]) > 0.02 {
            legs.push(leg(
                LegKind::TakeOff,
                Transit::new(above, p0, cfg.takeoff_speed_m_s, 1.0, first.yaw_rad),
                false,
            ));
        }
        legs.push(leg(
            LegKind::Hold,
            Transit::hold(p0, cfg.hold_start_s, first.yaw_rad),
            true,
        ));
        legs.push(Leg {
            kind: LegKind::Track,
            reference: LegReference::Trajectory(traj),
            duration_s: duration,
            tune: true,
        });
        legs.push(leg(
            LegKind::Hold,
            Transit::hold(p1, cfg.hold_end_s, last.yaw_rad),
            true,
        ));
        let down = [p1[0], p1[1], ground - cfg.land_below_ground_m];
        legs.push(leg(
            LegKind::Land,
            Transit::new(p1, down, cfg.land_speed_m_s, 1.0, last.yaw_rad),
            false,
        ));
        Self::from_legs(legs, ground)
    }

    /// An abort landing: brake to a hover where the vehicle is, then straight down.
    pub fn landing(
        from_world_m: [f64; 3],
        ground_z_m: f64,
        yaw_rad: f64,
        cfg: &PlanConfig,
    ) -> Self {
        let down = [
            from_world_m[0],
            from_world_m[1],
            ground_z_m - cfg.land_below_ground_m,
        ];
        let legs = vec![
            Leg {
                kind: LegKind::Hold,
                reference: LegReference::Transit(Transit::hold(from_world_m, 0.5, yaw_rad)),
                duration_s: 0.5,
                tune: false,
            },
            {
                let t = Transit::new(from_world_m, down, cfg.land_speed_m_s, 1.0, yaw_rad);
                Leg {
                    kind: LegKind::Land,
                    duration_s: t.duration_s,
                    reference: LegReference::Transit(t),
                    tune: false,
                }
            },
        ];
        Self::from_legs(legs, ground_z_m)
    }

    pub fn legs(&self) -> &[Leg] {
        &self.legs
    }

    pub fn total_s(&self) -> f64 {
        self.total_s
    }

    /// The leg index at plan time `t_s` (the last leg after the end) and the leg-local time.
    pub fn leg_at(&self, t_s: f64) -> (usize, f64) {
        let i = self
            .starts_s
            .partition_point(|s| *s <= t_s)
            .saturating_sub(1);
        (i, t_s - self.starts_s[i])
    }

    pub fn leg(&self, i: usize) -> &Leg {
        &self.legs[i]
    }
}

impl Trajectory for Plan {
    fn eval(&self, t_s: f64) -> FlatOutput {
        let (i, tau) = self.leg_at(t_s.max(0.0));
        self.legs[i].reference.eval(tau)
    }

    fn duration_s(&self) -> Option<f64> {
        Some(self.total_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use taco_sim::traj::MinSnap;

    #[test]
    fn transit_is_rest_to_rest_and_respects_the_speed() {
        let t = Transit::new([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.5, 0.5, 0.0);
        assert!((t.duration_s - 3.75).abs() < 1e-12);
        assert_eq!(t.eval(0.0).vel_world_m_s, [0.0; 3]);
        assert_eq!(t.eval(t.duration_s).pos_world_m, [0.0, 0.0, 1.0]);
        let mid = t.eval(t.duration_s / 2.0);
        assert!((mid.pos_world_m[2] - 0.5).abs() < 1e-12);
        assert!((mid.vel_world_m_s[2] - 0.5).abs() < 1e-12);
        // Derivatives agree with finite differences.
        let (a, b) = (t.eval(1.0), t.eval(1.0 + 1e-6));
        assert!(((b.pos_world_m[2] - a.pos_world_m[2]) / 1e-6 - a.vel_world_m_s[2]).abs() < 1e-5);
        assert!(
            ((b.vel_world_m_s[2] - a.vel_world_m_s[2]) / 1e-6 - a.acc_world_m_s2[2]).abs() < 1e-5
        );
        assert_eq!(t.eval(10.0).acc_world_m_s2, [0.0; 3]);
    }

    #[test]
    fn flight_plan_legs_join_up() {
        let traj = Arc::new(AnyTrajectory::from(
            MinSnap::with_avg_speed(&[[0.5, 0.0, 1.0], [1.0, 0.5, 1.0]], 0.5).unwrap(),
        ));
        let p = Plan::flight([0.0, 0.0, 0.0], traj.clone(), &PlanConfig::default());
        let kinds: Vec<LegKind> = p.legs().iter().map(|l| l.kind).collect();
        use LegKind::*;
        assert_eq!(kinds, [TakeOff, TakeOff, Hold, Track, Hold, Land]);
        assert_eq!(p.eval(0.0).pos_world_m, [0.0, 0.0, 0.0]);
        // Continuous across every boundary.
        let mut t = 0.0;
        for l in p.legs() {
            t += l.duration_s;
            let (a, b) = (p.eval(t - 1e-9), p.eval(t + 1e-9));
            for k in 0..3 {
                assert!((a.pos_world_m[k] - b.pos_world_m[k]).abs() < 1e-6, "at {t}");
            }
        }
        let end = p.eval(p.total_s() + 1.0).pos_world_m;
        assert!((end[2] + 0.1).abs() < 1e-12);
        let (i, tau) = p.leg_at(p.starts_s[3] + 0.2);
        assert_eq!((i, p.leg(i).kind), (3, Track));
        assert!((tau - 0.2).abs() < 1e-12);
        assert!(
            (p.eval(p.starts_s[3] + 0.2).pos_world_m[0] - traj.eval(0.2).pos_world_m[0]).abs()
                < 1e-12
        );
    }

    #[test]
    fn landing_plan_goes_straight_down() {
        let p = Plan::landing([0.3, -0.2, 0.8], 0.0, 0.0, &PlanConfig::default());
        assert_eq!(p.eval(0.2).pos_world_m, [0.3, -0.2, 0.8]);
        let e = p.eval(p.total_s()).pos_world_m;
        assert_eq!([e[0], e[1]], [0.3, -0.2]);
        assert!((e[2] + 0.1).abs() < 1e-12);
    }
}
