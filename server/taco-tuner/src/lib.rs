//! Gain selection by iterative random search on the learned predictor F̂ (TACO §IV-B).
//!
//! For every vehicle: N gain candidates uniform in [g_min, g_max]; then, per iteration, N_r
//! Gaussian perturbations of the best candidate so far plus N fresh uniform samples. The cost of
//! a candidate is the predicted J = wᵀ F̂(g, o, τ̄). All candidates of all vehicles of a call are
//! evaluated in one batched forward pass per iteration.
//!
//! Synchronous, I/O-free and deterministic: every query carries its own RNG stream
//! ([`RngStream`]: seed, stream), so its result does not depend on the other queries it is
//! batched with (the server coalesces concurrent requests into shared forward passes; a
//! request's vehicle `i` uses the stream (request seed, i)).

pub mod adapt;
pub mod api;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use taco_core::{FieldError, GainBounds, NUM_GAINS, NUM_MEASURES, SearchBudget, cost};

/// Anything that maps model input rows `[g (8) | context]` to predicted measures in one call
/// (the ONNX predictor, or an analytic stand-in in tests).
pub trait BatchPredictor {
    type Error: std::error::Error + Send + Sync + 'static;
    /// Row width D (8 gains + context).
    fn input_dim(&self) -> usize;
    /// `x` holds `rows` rows of `input_dim()` values.
    fn predict(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>, Self::Error>;
}

/// Errors of a search; each names what is wrong.
#[derive(Debug, thiserror::Error)]
pub enum SearchError<E: std::error::Error + 'static> {
    #[error("invalid argument `{}`: {}", .0.field, .0.msg)]
    InvalidArgument(#[from] FieldError),
    #[error("predictor failed: {0}")]
    Predictor(#[source] E),
}

fn invalid<E: std::error::Error>(
    field: impl Into<String>,
    msg: impl Into<String>,
) -> SearchError<E> {
    SearchError::InvalidArgument(FieldError::new(field, msg))
}

/// A uniform draw from the box (a fixed gain where lo = hi).
fn uniform(bounds: &GainBounds, rng: &mut impl Rng) -> [f64; NUM_GAINS] {
    std::array::from_fn(|k| {
        let [lo, hi] = bounds.0[k];
        if lo == hi {
            lo
        } else {
            rng.random_range(lo..=hi)
        }
    })
}

/// The random numbers of one query: ChaCha8 seeded with `seed`, on stream `stream`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default)]
pub struct RngStream {
    pub seed: u64,
    pub stream: u64,
}

impl RngStream {
    pub fn new(seed: u64, stream: u64) -> Self {
        Self { seed, stream }
    }

    fn rng(self) -> ChaCha8Rng {
        let mut r = ChaCha8Rng::seed_from_u64(self.seed);
        r.set_stream(self.stream);
        r
    }
}

/// One vehicle's question as the search sees it: the model input after the gains (o and τ̄,
/// or o and e_p; see [`taco_core::VehicleQuery::context`]), its cost weights w and its random stream.
#[derive(Debug, Clone, PartialEq)]
pub struct Query {
    pub context: Vec<f32>,
    pub weights: [f64; NUM_MEASURES],
    pub rng: RngStream,
}

/// The search's answer for one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    pub gains: [f64; NUM_GAINS],
    pub predicted: [f32; NUM_MEASURES],
    /// Predicted J = wᵀc.
    pub cost: f64,
}

/// Counters of one search call.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SearchStats {
    pub forward_passes: usize,
    pub rows_evaluated: usize,
}

/// Runs the search for every query with one batched forward pass per round.
pub fn search<P: BatchPredictor>(
    predictor: &mut P,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
) -> Result<(Vec<Choice>, SearchStats), SearchError<P::Error>> {
    bounds.validate().map_err(|e| e.under("gain_bounds"))?;
    cfg.validate()?;
    let d = predictor.input_dim();
    if d < NUM_GAINS {
        return Err(invalid(
            "predictor.input_dim",
            format!("{d} is smaller than the {NUM_GAINS} gains"),
        ));
    }
    for (i, q) in queries.iter().enumerate() {
        if q.context.len() != d - NUM_GAINS {
            return Err(invalid(
                format!("vehicles[{i}].context"),
                format!("expected {} values, got {}", d - NUM_GAINS, q.context.len()),
            ));
        }
        if let Some(k) = q.context.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!("vehicles[{i}].context[{k}]"), "not finite"));
        }
        if let Some(k) = q.weights.iter().position(|v| !v.is_finite()) {
            return Err(invalid(format!("vehicles[{i}].weights[{k}]"), "not finite"));
        }
    }
    let mut stats = SearchStats::default();
    if queries.is_empty() {
        return Ok((Vec::new(), stats));
    }
    let mut rngs: Vec<ChaCha8Rng> = queries.iter().map(|q| q.rng.rng()).collect();
    let mut best: Vec<Option<Choice>> = vec![None; queries.len()];
    let mut cands: Vec<[f64; NUM_GAINS]> = Vec::new();
    let mut x: Vec<f32> = Vec::new();
    for round in 0..=cfg.iterations {
        cands.clear();
        let per = if round == 0 {
            cfg.uniform_samples
        } else {
            cfg.uniform_samples + cfg.perturbations
        };
        for (i, rng) in rngs.iter_mut().enumerate() {
            if round > 0 {
                for _ in 0..cfg.perturbations {
                    cands.push(match &best[i] {
                        Some(b) => std::array::from_fn(|k| {
                            let n: f64 = StandardNormal.sample(rng);
                            let [lo, hi] = bounds.0[k];
                            (b.gains[k] + n * cfg.perturbation_std * bounds.width(k)).clamp(lo, hi)
                        }),
                        // No finite prediction yet: keep exploring.
                        None => uniform(bounds, rng),
                    });
                }
            }
            for _ in 0..cfg.uniform_samples {
                cands.push(uniform(bounds, rng));
            }
        }
        x.clear();
        x.reserve(cands.len() * d);
        for (j, g) in cands.iter().enumerate() {
            x.extend(g.iter().map(|v| *v as f32));
            x.extend_from_slice(&queries[j / per].context);
        }
        let c = predictor
            .predict(&x, cands.len())
            .map_err(SearchError::Predictor)?;
        if c.len() != cands.len() {
            return Err(invalid(
                "predictor",
                format!("returned {} rows for {}", c.len(), cands.len()),
            ));
        }
        stats.forward_passes += 1;
        stats.rows_evaluated += cands.len();
        for (j, (g, c)) in cands.iter().zip(&c).enumerate() {
            let i = j / per;
            let j_cost = cost(&queries[i].weights, c);
            // NaN predictions never win; ties keep the earlier candidate.
            if j_cost.is_finite() && best[i].is_none_or(|b| j_cost < b.cost) {
                best[i] = Some(Choice {
                    gains: *g,
                    predicted: *c,
                    cost: j_cost,
                });
            }
        }
    }
    let out = best
        .into_iter()
        .enumerate()
        .map(|(i, b)| {
            b.ok_or_else(|| {
                invalid(
                    format!("vehicles[{i}]"),
                    "the predictor gave no finite cost",
                )
            })
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((out, stats))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// c_0 = Σ ((g_k − g*_k) / width_k)² plus a context-dependent offset; other outputs 0.
    struct Bowl {
        target: [f64; NUM_GAINS],
        bounds: GainBounds,
        context: usize,
        calls: usize,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("bowl")]
    struct Never;

    impl BatchPredictor for Bowl {
        type Error = Never;
        fn input_dim(&self) -> usize {
            NUM_GAINS + self.context
        }
        fn predict(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>, Never> {
            self.calls += 1;
            let d = self.input_dim();
            assert_eq!(x.len(), rows * d);
            Ok(x.chunks(d)
                .map(|r| {
                    let mut c = [0.0f32; NUM_MEASURES];
                    let s: f64 = (0..NUM_GAINS)
                        .map(|k| {
                            ((f64::from(r[k]) - self.target[k]) / self.bounds.width(k)).powi(2)
                        })
                        .sum();
                    c[0] = (s + f64::from(r[NUM_GAINS])) as f32;
                    c
                })
                .collect())
        }
    }

    fn bounds() -> GainBounds {
        taco_core::TRAINING_GAIN_BOUNDS
    }

    fn bowl() -> Bowl {
        Bowl {
            target: [6.5, 6.5, 15.0, 4.0, 4.0, 9.0, 544.0, 46.64],
            bounds: bounds(),
            context: 3,
            calls: 0,
        }
    }

    fn query(offset: f32) -> Query {
        let mut w = [0.0; NUM_MEASURES];
        w[0] = 1.0;
        Query {
            context: vec![offset, 0.0, 0.0],
            weights: w,
            rng: RngStream::new(42, 0),
        }
    }

    #[test]
    fn finds_the_bowl_minimum_and_refines() {
        let mut p = bowl();
        let qs = vec![query(0.0), query(1.0)];
        let coarse = SearchBudget {
            iterations: 0,
            ..Default::default()
        };
        let (c0, s0) = search(&mut p, &bounds(), &qs, &coarse).unwrap();
        let fine = SearchBudget {
            iterations: 4,
            ..Default::default()
        };
        let (c1, s1) = search(&mut p, &bounds(), &qs, &fine).unwrap();
        assert_eq!(s0.forward_passes, 1);
        assert_eq!(s1.forward_passes, 5);
        assert_eq!(s1.rows_evaluated, 2 * fine.candidates_per_vehicle());
        for i in 0..2 {
            assert!(c1[i].cost <= c0[i].cost);
            // Excess over the context offset, in normalised units.
            assert!(
                c1[i].cost - f64::from(qs[i].context[0]) < 0.02,
                "{:?}",
                c1[i]
            );
            for k in 0..NUM_GAINS {
                let [lo, hi] = bounds().0[k];
                assert!((lo..=hi).contains(&c1[i].gains[k]));
            }
        }
    }

    #[test]
    fn deterministic_and_independent_of_the_batch() {
        let cfg = SearchBudget::default();
        let on = |seed, stream| Query {
            rng: RngStream::new(seed, stream),
            ..query(0.5)
        };
        let alone = search(&mut bowl(), &bounds(), &[on(42, 1)], &cfg)
            .unwrap()
            .0;
        // The same query at another position of a bigger batch, next to other streams.
        let batch = search(
            &mut bowl(),
            &bounds(),
            &[query(0.0), on(42, 1), query(2.0)],
            &cfg,
        )
        .unwrap()
        .0;
        assert_eq!(alone[0], batch[1]);
        let again = search(&mut bowl(), &bounds(), &[on(42, 1)], &cfg)
            .unwrap()
            .0;
        assert_eq!(alone, again);
        for other in [on(43, 1), on(42, 2)] {
            let other = search(&mut bowl(), &bounds(), &[other], &cfg).unwrap().0;
            assert_ne!(alone[0].gains, other[0].gains);
        }
    }

    #[test]
    fn invalid_arguments_name_the_field() {
        let mut p = bowl();
        let err = |r: Result<(Vec<Choice>, SearchStats), SearchError<Never>>| match r {
            Err(SearchError::InvalidArgument(FieldError { field, .. })) => field,
            other => panic!("expected InvalidArgument, got {other:?}"),
        };
        let cfg = SearchBudget::default();
        assert_eq!(
            err(search(
                &mut p,
                &bounds(),
                &[Query {
                    context: vec![0.0; 2],
                    ..query(0.0)
                }],
                &cfg
            )),
            "vehicles[0].context"
        );
        assert_eq!(
            err(search(
                &mut p,
                &bounds(),
                &[query(0.0), query(f32::NAN)],
                &cfg
            )),
            "vehicles[1].context[0]"
        );
        let mut q = query(0.0);
        q.weights[3] = f64::INFINITY;
        assert_eq!(
            err(search(&mut p, &bounds(), &[q], &cfg)),
            "vehicles[0].weights[3]"
        );
        let mut b = bounds();
        b.0[6] = [600.0, 200.0];
        assert_eq!(
            err(search(&mut p, &b, &[query(0.0)], &cfg)),
            "gain_bounds[6]"
        );
        assert_eq!(
            err(search(
                &mut p,
                &bounds(),
                &[query(0.0)],
                &SearchBudget {
                    uniform_samples: 0,
                    ..cfg
                }
            )),
            "uniform_samples"
        );
        assert_eq!(
            err(search(
                &mut p,
                &bounds(),
                &[query(0.0)],
                &SearchBudget {
                    iterations: 1 << 20,
                    ..cfg
                }
            )),
            "budget"
        );
        assert_eq!(
            err(search(
                &mut p,
                &bounds(),
                &[query(0.0)],
                &SearchBudget {
                    perturbation_std: f64::NAN,
                    ..cfg
                }
            )),
            "perturbation_std"
        );
        assert_eq!(p.calls, 0, "invalid requests must not reach the predictor");
    }
}
