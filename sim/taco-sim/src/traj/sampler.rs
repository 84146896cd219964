//! Random waypoints for data generation (after RotorPy's `sample_waypoints`, rotorpy.md §5): n
//! points in an axis-aligned box with consecutive spacing in [min_dist, max_dist]. Each new point
//! is drawn uniformly from the box intersected with the cube of half-width max_dist around the
//! previous point and rejected until its distance is in range; after `max_tries` rejections the
//! sampler gives up with [`SamplerError::Exhausted`]. Unlike RotorPy, the distance check is
//! always applied and only to the previous point (RotorPy checks all points, and only when
//! collision checking is on).

use rand::Rng;
use serde::{Deserialize, Serialize};

/// Invalid sampler settings or a failed draw.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SamplerError {
    #[error("box corners must be finite with min ≤ max on every axis: {min:?} .. {max:?}")]
    InvalidBox { min: [f64; 3], max: [f64; 3] },
    #[error("need 0 ≤ min_dist ≤ max_dist (finite, max_dist > 0), got [{min_m}, {max_m}] m")]
    InvalidDistances { min_m: f64, max_m: f64 },
    #[error("start point {0:?} lies outside the sampling box")]
    StartOutsideBox([f64; 3]),
    #[error("could not place waypoint {index} after {tries} tries")]
    Exhausted { index: usize, tries: usize },
}

/// Waypoint sampler settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct WaypointSampler {
    pub box_min_m: [f64; 3],
    pub box_max_m: [f64; 3],
    pub min_dist_m: f64,
    pub max_dist_m: f64,
    /// Draws per waypoint before giving up (RotorPy: 1000).
    pub max_tries: usize,
}

impl WaypointSampler {
    /// Validated sampler with `max_tries = 1000`.
    pub fn new(
        box_min_m: [f64; 3],
        box_max_m: [f64; 3],
        min_dist_m: f64,
        max_dist_m: f64,
    ) -> Result<Self, SamplerError> {
        let s = Self {
            box_min_m,
            box_max_m,
            min_dist_m,
            max_dist_m,
            max_tries: 1000,
        };
        s.validate()?;
        Ok(s)
    }

    /// Same sampler with a different per-waypoint try budget.
    pub fn with_max_tries(mut self, max_tries: usize) -> Self {
        self.max_tries = max_tries;
        self
    }

    fn validate(&self) -> Result<(), SamplerError> {
        let ok_box = (0..3).all(|a| {
            self.box_min_m[a].is_finite()
                && self.box_max_m[a].is_finite()
                && self.box_min_m[a] <= self.box_max_m[a]
        });
        if !ok_box {
            return Err(SamplerError::InvalidBox {
                min: self.box_min_m,
                max: self.box_max_m,
            });
        }
        if !(self.min_dist_m >= 0.0
            && self.max_dist_m.is_finite()
            && self.max_dist_m > 0.0
            && self.min_dist_m <= self.max_dist_m)
        {
            return Err(SamplerError::InvalidDistances {
                min_m: self.min_dist_m,
                max_m: self.max_dist_m,
            });
        }
        Ok(())
    }

    /// Whether `p` lies in the (closed) box.
    pub fn contains(&self, p: &[f64; 3]) -> bool {
        (0..3).all(|a| self.box_min_m[a] <= p[a] && p[a] <= self.box_max_m[a])
    }

    /// `n` waypoints; the first is `start_m` if given (it must lie in the box), else uniform.
    pub fn sample(
        &self,
        n: usize,
        start_m: Option<[f64; 3]>,
        rng: &mut impl Rng,
    ) -> Result<Vec<[f64; 3]>, SamplerError> {
        self.validate()?;
        let mut out = Vec::with_capacity(n);
        if n == 0 {
            return Ok(out);
        }
        let uniform = |lo: [f64; 3], hi: [f64; 3], rng: &mut dyn rand::RngCore| -> [f64; 3] {
            std::array::from_fn(|a| lo[a] + (hi[a] - lo[a]) * rng.random::<f64>())
        };
        match start_m {
            Some(s) if !self.contains(&s) => return Err(SamplerError::StartOutsideBox(s)),
            Some(s) => out.push(s),
            None => out.push(uniform(self.box_min_m, self.box_max_m, rng)),
        }
        while out.len() < n {
            let prev = out[out.len() - 1];
            let lo: [f64; 3] =
                std::array::from_fn(|a| self.box_min_m[a].max(prev[a] - self.max_dist_m));
            let hi: [f64; 3] =
                std::array::from_fn(|a| self.box_max_m[a].min(prev[a] + self.max_dist_m));
            let mut placed = false;
            for _ in 0..self.max_tries {
                let p = uniform(lo, hi, rng);
                let d = (0..3).map(|a| (p[a] - prev[a]).powi(2)).sum::<f64>().sqrt();
                if self.min_dist_m <= d && d <= self.max_dist_m {
                    out.push(p);
                    placed = true;
                    break;
                }
            }
            if !placed {
                return Err(SamplerError::Exhausted {
                    index: out.len(),
                    tries: self.max_tries,
                });
            }
        }
        Ok(out)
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
    fn errors() {
        assert!(matches!(
            WaypointSampler::new([0.0; 3], [-1.0, 1.0, 1.0], 0.5, 1.0),
            Err(SamplerError::InvalidBox { .. })
        ));
        assert!(matches!(
            WaypointSampler::new([0.0; 3], [1.0; 3], 2.0, 1.0),
            Err(SamplerError::InvalidDistances { .. })
        ));
        let s = WaypointSampler::new([0.0; 3], [1.0; 3], 0.5, 1.0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(
            s.sample(3, Some([2.0, 0.0, 0.0]), &mut rng),
            Err(SamplerError::StartOutsideBox([2.0, 0.0, 0.0]))
        );
        // Spacing ≥ 5 m cannot fit in a 1 m box.
        let tight = WaypointSampler::new([0.0; 3], [1.0; 3], 5.0, 6.0)
            .unwrap()
            .with_max_tries(50);
        assert_eq!(
            tight.sample(2, None, &mut rng),
            Err(SamplerError::Exhausted {
                index: 1,
                tries: 50
            })
        );
        assert_eq!(s.sample(0, None, &mut rng), Ok(vec![]));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        #[test]
        fn samples_in_box_with_spacing(
            seed in any::<u64>(),
            n in 1usize..8,
            min_d in 0.0f64..1.0,
            extra in 0.1f64..2.0,
            use_start in any::<bool>(),
            planar in any::<bool>(),
        ) {
            let zmax = if planar { 1.0 } else { 3.0 };
            let s = WaypointSampler::new([-2.0, -2.0, 1.0], [2.0, 2.0, zmax], min_d, min_d + extra).unwrap();
            let start = use_start.then_some([0.5, -0.5, 1.0]);
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let pts = s.sample(n, start, &mut rng).unwrap();
            prop_assert_eq!(pts.len(), n);
            if let Some(st) = start {
                prop_assert_eq!(pts[0], st);
            }
            for p in &pts {
                prop_assert!(s.contains(p));
            }
            for w in pts.windows(2) {
                let d = (0..3).map(|a| (w[1][a] - w[0][a]).powi(2)).sum::<f64>().sqrt();
                prop_assert!(s.min_dist_m <= d && d <= s.max_dist_m);
            }
            let again = s.sample(n, start, &mut ChaCha8Rng::seed_from_u64(seed)).unwrap();
            prop_assert_eq!(again, pts);
        }
    }
}
