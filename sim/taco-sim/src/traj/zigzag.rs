//! DATT-style piecewise-linear zigzag (Huang et al., DATT, `learning/refs/random_zigzag.py`;
//! peers.md §2.2). The position interpolates linearly between knots, starting at the centre at
//! t = 0; knot values alternate in sign per axis (U(0, D_a), U(−D_a, 0), …), segment durations
//! are U(min_dt, max_dt). Velocity is piecewise constant; acceleration, jerk and snap are reported
//! as zero and yaw is 0 — deliberately dynamically infeasible. At a knot the segment ending
//! there is used (DATT's `searchsorted`); after the last knot the last knot is held.

use rand::Rng;
use serde::{Deserialize, Serialize};

use super::{FlatOutput, Trajectory};

/// Invalid zigzag construction.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ZigZagError {
    #[error("axis {axis}: a zigzag needs at least one knot")]
    NoKnots { axis: usize },
    #[error("axis {axis}: {knots} knots but {durations} durations")]
    LengthMismatch {
        axis: usize,
        knots: usize,
        durations: usize,
    },
    #[error("axis {axis}, segment {segment}: duration {value} s must be finite and positive")]
    BadDuration {
        axis: usize,
        segment: usize,
        value: f64,
    },
    #[error("non-finite value in {what}")]
    NonFinite { what: &'static str },
    #[error("invalid zigzag config: {0}")]
    BadConfig(&'static str),
}

/// Random zigzag parameters (DATT defaults: D = (1, 0, 0), dt ∈ [0.6, 1.5] s, 100 knots).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ZigZagConfig {
    /// Per-axis amplitude D_a ≥ 0 (DATT `max_D`), metres.
    pub amplitude_m: [f64; 3],
    pub min_dt_s: f64,
    pub max_dt_s: f64,
    /// Knots per axis (DATT: 100).
    pub num_knots: usize,
    /// Independent segment timings per axis (DATT `diff_axis`).
    pub independent_axis_timing: bool,
    /// Centre of the zigzag and position at t = 0.
    pub centre_world_m: [f64; 3],
}

impl Default for ZigZagConfig {
    fn default() -> Self {
        Self {
            amplitude_m: [1.0, 0.0, 0.0],
            min_dt_s: 0.6,
            max_dt_s: 1.5,
            num_knots: 100,
            independent_axis_timing: false,
            centre_world_m: [0.0; 3],
        }
    }
}

/// One axis: knot times 0 = t_0 < t_1 < … and offsets from the centre (offset_0 = 0).
#[derive(Debug, Clone, PartialEq)]
struct Axis {
    knot_times_s: Vec<f64>,
    offsets_m: Vec<f64>,
    /// Slope of segment k (between knots k and k+1), m/s.
    slopes_m_s: Vec<f64>,
}

impl Axis {
    fn new(axis: usize, knots_m: &[f64], durations_s: &[f64]) -> Result<Self, ZigZagError> {
        if knots_m.is_empty() {
            return Err(ZigZagError::NoKnots { axis });
        }
        if knots_m.len() != durations_s.len() {
            return Err(ZigZagError::LengthMismatch {
                axis,
                knots: knots_m.len(),
                durations: durations_s.len(),
            });
        }
        if !knots_m.iter().all(|v| v.is_finite()) {
            return Err(ZigZagError::NonFinite { what: "knots" });
        }
        let mut knot_times_s = vec![0.0];
        let mut offsets_m = vec![0.0];
        let mut slopes_m_s = Vec::with_capacity(knots_m.len());
        for (segment, (&k, &d)) in knots_m.iter().zip(durations_s).enumerate() {
            if !(d.is_finite() && d > 0.0) {
                return Err(ZigZagError::BadDuration {
                    axis,
                    segment,
                    value: d,
                });
            }
            slopes_m_s.push((k - offsets_m[segment]) / d);
            knot_times_s.push(knot_times_s[segment] + d);
            offsets_m.push(k);
        }
        Ok(Self {
            knot_times_s,
            offsets_m,
            slopes_m_s,
        })
    }

    /// (offset, velocity) at `t_s`.
    #[inline]
    fn eval(&self, t_s: f64) -> (f64, f64) {
        let n = self.slopes_m_s.len();
        if t_s.is_nan() || t_s < 0.0 {
            return (0.0, 0.0);
        }
        if t_s > self.knot_times_s[n] {
            return (self.offsets_m[n], 0.0);
        }
        // First segment whose end time is ≥ t.
        let k = self.knot_times_s[1..].partition_point(|&e| e < t_s);
        let v = self.slopes_m_s[k];
        (self.offsets_m[k] + v * (t_s - self.knot_times_s[k]), v)
    }
}

/// Serialised form: the constructor arguments.
#[derive(Serialize, Deserialize)]
struct ZigZagRepr {
    centre_world_m: [f64; 3],
    knots_m: [Vec<f64>; 3],
    durations_s: [Vec<f64>; 3],
}

/// Piecewise-linear zigzag reference around a centre point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(try_from = "ZigZagRepr", into = "ZigZagRepr")]
pub struct ZigZag {
    centre_world_m: [f64; 3],
    axes: [Axis; 3],
}

impl TryFrom<ZigZagRepr> for ZigZag {
    type Error = ZigZagError;
    fn try_from(r: ZigZagRepr) -> Result<Self, Self::Error> {
        Self::new_per_axis(r.centre_world_m, r.knots_m, r.durations_s)
    }
}

impl From<ZigZag> for ZigZagRepr {
    fn from(z: ZigZag) -> Self {
        Self {
            centre_world_m: z.centre_world_m,
            knots_m: z.axes.each_ref().map(|a| a.offsets_m[1..].to_vec()),
            durations_s: z
                .axes
                .each_ref()
                .map(|a| a.knot_times_s.windows(2).map(|w| w[1] - w[0]).collect()),
        }
    }
}

impl ZigZag {
    /// Shared timing: knot k (offset from `centre_world_m`) is reached at Σ_{i≤k} `durations_s[i]`;
    /// the position at t = 0 is the centre.
    pub fn new(
        centre_world_m: [f64; 3],
        knots_m: &[[f64; 3]],
        durations_s: &[f64],
    ) -> Result<Self, ZigZagError> {
        let per_axis: [Vec<f64>; 3] =
            std::array::from_fn(|a| knots_m.iter().map(|k| k[a]).collect());
        Self::new_per_axis(
            centre_world_m,
            per_axis,
            [
                durations_s.to_vec(),
                durations_s.to_vec(),
                durations_s.to_vec(),
            ],
        )
    }

    /// Independent knots and timings per axis (DATT `diff_axis = True`).
    pub fn new_per_axis(
        centre_world_m: [f64; 3],
        knots_m: [Vec<f64>; 3],
        durations_s: [Vec<f64>; 3],
    ) -> Result<Self, ZigZagError> {
        if !centre_world_m.iter().all(|v| v.is_finite()) {
            return Err(ZigZagError::NonFinite { what: "centre" });
        }
        let x = Axis::new(0, &knots_m[0], &durations_s[0])?;
        let y = Axis::new(1, &knots_m[1], &durations_s[1])?;
        let z = Axis::new(2, &knots_m[2], &durations_s[2])?;
        Ok(Self {
            centre_world_m,
            axes: [x, y, z],
        })
    }

    /// Samples DATT's random zigzag: per axis, even knots U(0, D_a), odd knots U(−D_a, 0);
    /// durations U(min_dt, max_dt), shared unless `independent_axis_timing`.
    pub fn random(config: &ZigZagConfig, rng: &mut impl Rng) -> Result<Self, ZigZagError> {
        let ZigZagConfig {
            amplitude_m,
            min_dt_s,
            max_dt_s,
            num_knots,
            independent_axis_timing,
            centre_world_m,
        } = *config;
        if num_knots == 0 {
            return Err(ZigZagError::BadConfig("num_knots must be ≥ 1"));
        }
        if !(min_dt_s.is_finite() && max_dt_s.is_finite() && min_dt_s > 0.0 && min_dt_s <= max_dt_s)
        {
            return Err(ZigZagError::BadConfig("need 0 < min_dt_s ≤ max_dt_s"));
        }
        if !amplitude_m.iter().all(|a| a.is_finite() && *a >= 0.0) {
            return Err(ZigZagError::BadConfig("amplitudes must be finite and ≥ 0"));
        }
        let durations = |rng: &mut dyn rand::RngCore| -> Vec<f64> {
            (0..num_knots)
                .map(|_| min_dt_s + (max_dt_s - min_dt_s) * rng.random::<f64>())
                .collect()
        };
        let shared = durations(rng);
        let durations_s: [Vec<f64>; 3] = if independent_axis_timing {
            [shared, durations(rng), durations(rng)]
        } else {
            [shared.clone(), shared.clone(), shared]
        };
        let knots_m: [Vec<f64>; 3] = std::array::from_fn(|a| {
            (0..num_knots)
                .map(|k| {
                    let u = amplitude_m[a] * rng.random::<f64>();
                    if k % 2 == 0 { u } else { -u }
                })
                .collect()
        });
        Self::new_per_axis(centre_world_m, knots_m, durations_s)
    }

    /// Centre (position at t = 0).
    pub fn centre_world_m(&self) -> [f64; 3] {
        self.centre_world_m
    }

    /// Knot times of `axis` (0 = t_0 first).
    pub fn knot_times_s(&self, axis: usize) -> &[f64] {
        &self.axes[axis].knot_times_s
    }

    /// Knot offsets from the centre of `axis` (first entry 0, the start).
    pub fn knot_offsets_m(&self, axis: usize) -> &[f64] {
        &self.axes[axis].offsets_m
    }
}

impl Trajectory for ZigZag {
    #[inline]
    fn eval(&self, t_s: f64) -> FlatOutput {
        let [x, y, z] = self.axes.each_ref().map(|a| a.eval(t_s));
        let c = self.centre_world_m;
        FlatOutput {
            pos_world_m: [c[0] + x.0, c[1] + y.0, c[2] + z.0],
            vel_world_m_s: [x.1, y.1, z.1],
            ..FlatOutput::default()
        }
    }

    fn duration_s(&self) -> Option<f64> {
        Some(
            self.axes
                .iter()
                .map(|a| a.knot_times_s[a.knot_times_s.len() - 1])
                .fold(0.0, f64::max),
        )
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // per-axis indexing reads more clearly in tests
mod tests {
    use super::*;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn explicit_knots() {
        let z = ZigZag::new(
            [1.0, 2.0, 3.0],
            &[[1.0, 0.0, 0.5], [-1.0, 0.0, -0.5]],
            &[1.0, 2.0],
        )
        .unwrap();
        assert_eq!(z.eval(0.0).pos_world_m, [1.0, 2.0, 3.0]);
        assert_eq!(z.eval(0.5).pos_world_m, [1.5, 2.0, 3.25]);
        assert_eq!(z.eval(0.5).vel_world_m_s, [1.0, 0.0, 0.5]);
        // At the knot the segment ending there is used.
        assert_eq!(z.eval(1.0).vel_world_m_s, [1.0, 0.0, 0.5]);
        assert_eq!(z.eval(2.0).pos_world_m, [1.0, 2.0, 3.0]);
        assert_eq!(z.eval(2.0).vel_world_m_s, [-1.0, 0.0, -0.5]);
        assert_eq!(z.eval(3.0).pos_world_m, [0.0, 2.0, 2.5]);
        let end = z.eval(10.0);
        assert_eq!(end.pos_world_m, [0.0, 2.0, 2.5]);
        assert_eq!(end.vel_world_m_s, [0.0; 3]);
        assert_eq!(z.eval(-1.0).pos_world_m, [1.0, 2.0, 3.0]);
        assert_eq!(z.duration_s(), Some(3.0));
        let f = z.eval(0.7);
        assert_eq!(
            (f.acc_world_m_s2, f.jerk_world_m_s3, f.snap_world_m_s4),
            ([0.0; 3], [0.0; 3], [0.0; 3])
        );
        assert_eq!((f.yaw_rad, f.yaw_rate_rad_s), (0.0, 0.0));
        let json = serde_json::to_string(&z).unwrap();
        assert_eq!(serde_json::from_str::<ZigZag>(&json).unwrap(), z);
        assert!(matches!(
            ZigZag::new([0.0; 3], &[], &[]),
            Err(ZigZagError::NoKnots { axis: 0 })
        ));
        assert!(matches!(
            ZigZag::new([0.0; 3], &[[1.0; 3]], &[0.0]),
            Err(ZigZagError::BadDuration { .. })
        ));
        assert!(matches!(
            ZigZag::new([0.0; 3], &[[1.0; 3]], &[1.0, 1.0]),
            Err(ZigZagError::LengthMismatch { .. })
        ));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        #[test]
        fn random_zigzag_properties(seed in any::<u64>(), indep in any::<bool>(), t in -1.0f64..200.0) {
            let cfg = ZigZagConfig {
                amplitude_m: [1.0, 0.5, 0.0],
                independent_axis_timing: indep,
                centre_world_m: [0.5, -0.5, 1.0],
                ..ZigZagConfig::default()
            };
            let z = ZigZag::random(&cfg, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap();
            prop_assert_eq!(&z, &ZigZag::random(&cfg, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap());
            for a in 0..3 {
                let times = z.knot_times_s(a);
                let offs = z.knot_offsets_m(a);
                prop_assert_eq!(times.len(), 101);
                for (k, w) in times.windows(2).enumerate() {
                    let d = w[1] - w[0];
                    prop_assert!((0.6 - 1e-12..=1.5 + 1e-12).contains(&d));
                    let o = offs[k + 1];
                    prop_assert!(o.abs() <= cfg.amplitude_m[a]);
                    let sign_ok = if k % 2 == 0 { o >= 0.0 } else { o <= 0.0 };
                    prop_assert!(sign_ok);
                }
                if !indep {
                    prop_assert_eq!(times, z.knot_times_s(0));
                }
            }
            // Velocity integrates to the position: a finite difference inside a segment.
            let f = z.eval(t);
            let h = 1e-7;
            let g = z.eval(t + h);
            for a in 0..3 {
                if f.vel_world_m_s[a] == g.vel_world_m_s[a] {
                    let fd = (g.pos_world_m[a] - f.pos_world_m[a]) / h;
                    prop_assert!((fd - f.vel_world_m_s[a]).abs() < 1e-6);
                }
            }
            prop_assert_eq!(f.pos_world_m[2], 1.0);
        }
    }
}
