//! Random smooth polynomial trajectories through fixed waypoints (peers.md §2.3, "null-space
//! sampling"): ĉ = ĉ* + N z with z ~ 𝒩(0, σ² I) per axis. Because A N = 0 every sample passes
//! the same waypoints, keeps C⁴ continuity and the zero v/a/j end conditions; only the shape
//! between waypoints changes. N is orthonormal in segment-normalised coefficients (metres), so σ
//! is in metres (see [`crate::traj::minsnap`] for the scaling). Yaw stays 0.

use nalgebra::DVector;
use rand::Rng;
use rand_distr::StandardNormal;

use super::minsnap::{MinSnap, MinSnapError};
use super::piecewise::PiecewisePolynomial;

/// Draws null-space coordinates z ~ 𝒩(0, σ² I) (2m − 2 per axis) for x, y and z.
pub fn sample_null_space_coords(
    minsnap: &MinSnap,
    sigma_m: f64,
    rng: &mut impl Rng,
) -> Result<[DVector<f64>; 3], MinSnapError> {
    if !(sigma_m.is_finite() && sigma_m >= 0.0) {
        return Err(MinSnapError::BadSigma(sigma_m));
    }
    let d = minsnap.null_space_dim();
    Ok(std::array::from_fn(|_| {
        DVector::from_iterator(
            d,
            (0..d).map(|_| sigma_m * rng.sample::<f64, _>(StandardNormal)),
        )
    }))
}

/// A MinSnap problem together with one random null-space perturbation of it.
#[derive(Debug, Clone)]
pub struct RandomPolynomial {
    minsnap: MinSnap,
    z: [DVector<f64>; 3],
    poly: PiecewisePolynomial,
}

impl RandomPolynomial {
    /// Perturbs a solved MinSnap problem by z ~ 𝒩(0, σ² I).
    pub fn sample(
        minsnap: MinSnap,
        sigma_m: f64,
        rng: &mut impl Rng,
    ) -> Result<Self, MinSnapError> {
        let z = sample_null_space_coords(&minsnap, sigma_m, rng)?;
        let poly = minsnap.polynomial_at(&z)?;
        Ok(Self { minsnap, z, poly })
    }

    /// MinSnap through `waypoints_m` at constant `v_avg_m_s`, then perturbed by σ.
    pub fn through_waypoints(
        waypoints_m: &[[f64; 3]],
        v_avg_m_s: f64,
        sigma_m: f64,
        rng: &mut impl Rng,
    ) -> Result<Self, MinSnapError> {
        Self::sample(
            MinSnap::with_avg_speed(waypoints_m, v_avg_m_s)?,
            sigma_m,
            rng,
        )
    }

    /// The underlying MinSnap problem (ĉ*, A, N, …).
    pub fn minsnap(&self) -> &MinSnap {
        &self.minsnap
    }

    /// The drawn null-space coordinates per axis (metres).
    pub fn z(&self) -> &[DVector<f64>; 3] {
        &self.z
    }

    /// The perturbed trajectory.
    pub fn polynomial(&self) -> &PiecewisePolynomial {
        &self.poly
    }

    /// Keeps only the perturbed trajectory.
    pub fn into_polynomial(self) -> PiecewisePolynomial {
        self.poly
    }
}

super::trajectory_of_polynomial!(RandomPolynomial);

#[cfg(test)]
#[allow(clippy::needless_range_loop)] // per-axis indexing reads more clearly in tests
mod tests {
    use super::*;
    use crate::traj::minsnap::tests::check_spline;
    use proptest::prelude::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn sigma_zero_is_minsnap_and_bad_sigma_errors() {
        let wps = [[0.0, 0.0, 1.0], [1.0, 1.0, 1.0], [2.0, 0.0, 1.5]];
        let ms = MinSnap::with_avg_speed(&wps, 1.0).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let r = RandomPolynomial::sample(ms.clone(), 0.0, &mut rng).unwrap();
        assert_eq!(r.polynomial(), ms.polynomial());
        assert_eq!(
            RandomPolynomial::sample(ms, -1.0, &mut rng).unwrap_err(),
            MinSnapError::BadSigma(-1.0)
        );
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(32))]

        #[test]
        fn random_polynomials_keep_waypoints_and_smoothness(
            seed in any::<u64>(),
            n in 2usize..6,
            sigma in 0.0f64..0.5,
        ) {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let sampler = crate::traj::WaypointSampler::new([-2.0, -2.0, 0.5], [2.0, 2.0, 2.0], 0.5, 2.0).unwrap();
            let wps = sampler.sample(n, Some([0.0, 0.0, 1.0]), &mut rng).unwrap();
            let r = RandomPolynomial::through_waypoints(&wps, 2.0, sigma, &mut rng).unwrap();
            prop_assert_eq!(r.z()[0].len(), 2 * n - 4);
            check_spline(r.polynomial(), r.minsnap().waypoints_m())?;
            // Same seed → same trajectory.
            let mut rng2 = ChaCha8Rng::seed_from_u64(seed);
            let wps2 = sampler.sample(n, Some([0.0, 0.0, 1.0]), &mut rng2).unwrap();
            let r2 = RandomPolynomial::through_waypoints(&wps2, 2.0, sigma, &mut rng2).unwrap();
            prop_assert_eq!(r2.polynomial(), r.polynomial());
        }
    }
}
