//! Gain selection by iterative random search on the learned predictor F̂ (TACO §IV-B), and
//! its cascade variant for swarm-scale serving (issue 14).
//!
//! For every vehicle: N gain candidates uniform in [g_min, g_max]; then, per iteration, N_r
//! Gaussian perturbations of the best candidate so far plus N fresh uniform samples. The cost of
//! a candidate is the predicted J = wᵀ F̂(g, o, τ̄). All candidates of all vehicles of a call are
//! evaluated in one batched forward pass per iteration.
//!
//! [`SearchMode::Cascade`] runs the same rounds on a small screening predictor F̂_s distilled
//! from F̂ (models/train/distill.py), adds the anchors (the vehicle's current gains, when sent,
//! and the nominal gains) to the first round together with N_r perturbations of the current
//! gains (warm start: gains change slowly between replans), and re-evaluates the `confirm`
//! best screened candidates plus the anchors on F̂, whose cost makes the choice. The answer's
//! prediction is always F̂'s.
//!
//! Synchronous, I/O-free and deterministic: every query carries its own RNG stream
//! ([`RngStream`]: seed, stream), so its result does not depend on the other queries it is
//! batched with (the server coalesces concurrent requests into shared forward passes; a
//! request's vehicle `i` uses the stream (request seed, i)).

pub mod adapt;
pub mod api;
pub mod select;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use taco_core::{FieldError, GainBounds, NUM_GAINS, NUM_MEASURES, SearchBudget, cost};

use select::nominal_in;
pub use taco_core::SearchMode;

/// Anything that maps model input rows `[g (8) | context]` to predicted measures in one call
/// (the ONNX predictor, or an analytic stand-in in tests).
pub trait BatchPredictor {
    type Error: std::error::Error + Send + Sync + 'static;
    /// Row width D (8 gains + context).
    fn input_dim(&self) -> usize;
    /// `x` holds `rows` rows of `input_dim()` values.
    fn predict(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>, Self::Error>;
}

/// Anything that maps proposal input rows `[context | w]` to K gain vectors each (the ONNX
/// proposal network π of [`SearchMode::Proposal`], or a stand-in in tests).
pub trait GainProposer {
    type Error: std::error::Error + Send + Sync + 'static;
    /// Row width (the predictor's context + [`NUM_MEASURES`] weights).
    fn input_dim(&self) -> usize;
    /// K: gain vectors per row.
    fn heads(&self) -> usize;
    /// `x` holds `rows` rows of `input_dim()` values; row r's K proposals are entries
    /// r·K .. (r+1)·K of the result.
    fn propose(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_GAINS]>, Self::Error>;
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
    /// The gains the vehicle flies now (Cascade: warm start and an anchor; ignored in Full).
    pub current: Option<[f64; NUM_GAINS]>,
}

/// The search's answer for one vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Choice {
    pub gains: [f64; NUM_GAINS],
    pub predicted: [f32; NUM_MEASURES],
    /// Predicted J = wᵀc.
    pub cost: f64,
    /// The horizon guard's J for these gains (searches with a [`Guard`] only).
    pub guard_cost: Option<f64>,
    /// What the search minimised: `cost`, plus λ·`guard_cost` with a guard.
    pub score: f64,
}

/// A horizon guard (issue 13): a second predictor with F̂'s inputs and measures, trained on a
/// longer horizon (models/train/train.py `--horizon-steps`), evaluated on every candidate row
/// F̂ sees; the search minimises J_F̂ + λ·J_guard. F̂ looks 1 s ahead, and gains that hold the
/// vehicle for 1 s can still let it diverge after it (a position loop's damping ratio
/// kv / (2√kp) near 0: the crashes of docs/results.md); the guard sees that damage.
pub struct Guard<'a, P> {
    pub predictor: &'a mut P,
    /// λ ≥ 0, finite.
    pub weight: f64,
}

/// Counters of one search call.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SearchStats {
    pub forward_passes: usize,
    /// Rows on F̂.
    pub rows_evaluated: usize,
    /// Rows on the screening predictor F̂_s (Cascade).
    pub screen_rows_evaluated: usize,
    /// Rows on the proposal network π (Proposal: one per vehicle).
    pub proposal_rows_evaluated: usize,
    /// Rows on the horizon guard (the same rows as F̂'s rounds, with a [`Guard`]).
    pub guard_rows_evaluated: usize,
}

/// Checks the bounds, the budget and every query against a predictor of row width `d`.
fn check_inputs<E: std::error::Error>(
    d: usize,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
) -> Result<(), SearchError<E>> {
    bounds.validate().map_err(|e| e.under("gain_bounds"))?;
    cfg.validate()?;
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
        if let Some(g) = &q.current {
            for (k, v) in g.iter().enumerate() {
                let [lo, hi] = bounds.0[k];
                if !(lo..=hi).contains(v) {
                    return Err(invalid(
                        format!("vehicles[{i}].current_gains[{k}]"),
                        format!("{v} is outside the bounds [{lo}, {hi}]"),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// A Gaussian perturbation of `centre` (σ = `std` × each gain's bound width), clamped to the
/// bounds; one normal draw per gain, in gain order (the draw datagen's local labels use too).
fn perturb(
    centre: &[f64; NUM_GAINS],
    bounds: &GainBounds,
    std: f64,
    rng: &mut impl Rng,
) -> [f64; NUM_GAINS] {
    taco_sim::datagen::perturbed_gains(centre, &bounds.0, std, rng)
}

/// Fills `x` with one row `[g | context]` per candidate; `owner[j]` is row j's query.
fn rows(
    x: &mut Vec<f32>,
    cands: &[[f64; NUM_GAINS]],
    owner: &[usize],
    queries: &[Query],
    d: usize,
) {
    x.clear();
    x.reserve(cands.len() * d);
    for (g, &i) in cands.iter().zip(owner) {
        x.extend(g.iter().map(|v| *v as f32));
        x.extend_from_slice(&queries[i].context);
    }
}

/// One forward pass of the `n` rows in `x`, checked to return `n` rows (`what` names the
/// predictor in the error).
fn pass<P: BatchPredictor>(
    predictor: &mut P,
    x: &[f32],
    n: usize,
    what: &str,
) -> Result<Vec<[f32; NUM_MEASURES]>, SearchError<P::Error>> {
    let c = predictor.predict(x, n).map_err(SearchError::Predictor)?;
    if c.len() != n {
        return Err(invalid(what, format!("returned {} rows for {n}", c.len())));
    }
    Ok(c)
}

/// Keeps the candidate if its score — `cost`, plus λ·J_guard when `guard` = (J_guard, λ) — is
/// finite and below the best so far (NaN predictions never win; ties keep the earlier
/// candidate).
fn keep_best(
    best: &mut Option<Choice>,
    gains: [f64; NUM_GAINS],
    predicted: [f32; NUM_MEASURES],
    cost: f64,
    guard: Option<(f64, f64)>,
) {
    let (guard_cost, score) = match guard {
        Some((j_g, lambda)) => (Some(j_g), cost + lambda * j_g),
        None => (None, cost),
    };
    if cost.is_finite() && score.is_finite() && best.is_none_or(|b| score < b.score) {
        *best = Some(Choice {
            gains,
            predicted,
            cost,
            guard_cost,
            score,
        });
    }
}

/// Checks a guard's row width and weight against a predictor of row width `d`.
fn check_guard<P: BatchPredictor>(
    d: usize,
    guard: &Option<Guard<'_, P>>,
) -> Result<(), SearchError<P::Error>> {
    if let Some(g) = guard {
        if g.predictor.input_dim() != d {
            return Err(invalid(
                "guard.input_dim",
                format!(
                    "{} differs from the predictor's {d}",
                    g.predictor.input_dim()
                ),
            ));
        }
        if !(g.weight.is_finite() && g.weight >= 0.0) {
            return Err(invalid(
                "guard.weight",
                format!("must be finite and >= 0, got {}", g.weight),
            ));
        }
    }
    Ok(())
}

/// Every query's choice, or an error naming the first query without a finite cost.
fn choices<E: std::error::Error>(best: Vec<Option<Choice>>) -> Result<Vec<Choice>, SearchError<E>> {
    best.into_iter()
        .enumerate()
        .map(|(i, b)| {
            b.ok_or_else(|| {
                invalid(
                    format!("vehicles[{i}]"),
                    "the predictor gave no finite cost",
                )
            })
        })
        .collect()
}

/// Runs the search for every query with one batched forward pass per round ([`SearchMode::Full`]
/// budgets; a Cascade budget needs [`cascade_search`]).
pub fn search<P: BatchPredictor>(
    predictor: &mut P,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
) -> Result<(Vec<Choice>, SearchStats), SearchError<P::Error>> {
    search_guarded(predictor, None, bounds, queries, cfg)
}

/// [`search`] with an optional horizon [`Guard`] scoring every candidate beside F̂.
pub fn search_guarded<P: BatchPredictor>(
    predictor: &mut P,
    guard: Option<Guard<'_, P>>,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
) -> Result<(Vec<Choice>, SearchStats), SearchError<P::Error>> {
    let d = predictor.input_dim();
    check_inputs(d, bounds, queries, cfg)?;
    check_guard(d, &guard)?;
    if cfg.mode != SearchMode::Full {
        return Err(invalid(
            "mode",
            format!("{} needs a screening predictor", cfg.mode),
        ));
    }
    let mut stats = SearchStats::default();
    if queries.is_empty() {
        return Ok((Vec::new(), stats));
    }
    let best = rounds(predictor, guard, bounds, queries, cfg, &[], &mut stats)?;
    Ok((choices(best)?, stats))
}

/// The rounds of the random search on `predictor`, one batched pass each: round 0 evaluates
/// `start[i]` (extra candidates of query i, first; `start` may be empty) and N uniform samples,
/// every further round N_r perturbations of the best so far and N uniform samples. Returns
/// each query's best (`None`: no finite cost).
fn rounds<P: BatchPredictor>(
    predictor: &mut P,
    mut guard: Option<Guard<'_, P>>,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
    start: &[Vec<[f64; NUM_GAINS]>],
    stats: &mut SearchStats,
) -> Result<Vec<Option<Choice>>, SearchError<P::Error>> {
    let d = predictor.input_dim();
    let mut rngs: Vec<ChaCha8Rng> = queries.iter().map(|q| q.rng.rng()).collect();
    let mut best: Vec<Option<Choice>> = vec![None; queries.len()];
    let (mut cands, mut owner) = (Vec::new(), Vec::new());
    let mut x: Vec<f32> = Vec::new();
    for round in 0..=cfg.iterations {
        cands.clear();
        owner.clear();
        for (i, rng) in rngs.iter_mut().enumerate() {
            if round == 0 {
                for g in start.get(i).into_iter().flatten() {
                    cands.push(*g);
                    owner.push(i);
                }
            } else {
                for _ in 0..cfg.perturbations {
                    cands.push(match &best[i] {
                        Some(b) => perturb(&b.gains, bounds, cfg.perturbation_std, rng),
                        // No finite prediction yet: keep exploring.
                        None => uniform(bounds, rng),
                    });
                    owner.push(i);
                }
            }
            for _ in 0..cfg.uniform_samples {
                cands.push(uniform(bounds, rng));
                owner.push(i);
            }
        }
        rows(&mut x, &cands, &owner, queries, d);
        let c = pass(predictor, &x, cands.len(), "predictor")?;
        stats.forward_passes += 1;
        stats.rows_evaluated += cands.len();
        let guarded = match guard.as_mut() {
            Some(g) => {
                let gc = pass(g.predictor, &x, cands.len(), "guard")?;
                stats.forward_passes += 1;
                stats.guard_rows_evaluated += cands.len();
                Some((gc, g.weight))
            }
            None => None,
        };
        for (j, c) in c.iter().enumerate() {
            let w = &queries[owner[j]].weights;
            let g = guarded
                .as_ref()
                .map(|(gc, lambda)| (cost(w, &gc[j]), *lambda));
            keep_best(&mut best[owner[j]], cands[j], *c, cost(w, c), g);
        }
    }
    Ok(best)
}

/// The [`SearchMode::Cascade`] search (see the module docs): the random-search rounds on
/// `screen` (F̂_s), then one pass of the `cfg.confirm` best screened candidates and the anchors
/// of every query on `full` (F̂), whose cost picks the answer (ties: the earlier candidate;
/// anchors come first, the current gains before the nominal ones).
pub fn cascade_search<S, P>(
    screen: &mut S,
    full: &mut P,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
) -> Result<(Vec<Choice>, SearchStats), SearchError<S::Error>>
where
    S: BatchPredictor,
    P: BatchPredictor<Error = S::Error>,
{
    let d = full.input_dim();
    check_inputs(d, bounds, queries, cfg)?;
    if cfg.mode != SearchMode::Cascade {
        return Err(invalid(
            "mode",
            format!("expected cascade, got {}", cfg.mode),
        ));
    }
    if screen.input_dim() != d {
        return Err(invalid(
            "screen.input_dim",
            format!("{} differs from the predictor's {d}", screen.input_dim()),
        ));
    }
    let mut stats = SearchStats::default();
    if queries.is_empty() {
        return Ok((Vec::new(), stats));
    }
    let nominal = nominal_in(bounds);
    let anchors: Vec<Vec<[f64; NUM_GAINS]>> = queries
        .iter()
        .map(|q| q.current.into_iter().chain([nominal]).collect())
        .collect();
    let mut rngs: Vec<ChaCha8Rng> = queries.iter().map(|q| q.rng.rng()).collect();
    let std = cfg.perturbation_std;
    // Screen: the best so far (perturbation centre) and every non-anchor candidate's cost.
    let mut best: Vec<Option<Choice>> = vec![None; queries.len()];
    let mut screened: Vec<Vec<(f64, [f64; NUM_GAINS])>> = vec![Vec::new(); queries.len()];
    let (mut cands, mut owner, mut anchor_row) = (Vec::new(), Vec::new(), Vec::new());
    let mut x: Vec<f32> = Vec::new();
    for round in 0..=cfg.iterations {
        cands.clear();
        owner.clear();
        anchor_row.clear();
        for (i, rng) in rngs.iter_mut().enumerate() {
            let mut push = |g, is_anchor| {
                cands.push(g);
                owner.push(i);
                anchor_row.push(is_anchor);
            };
            if round == 0 {
                for a in &anchors[i] {
                    push(*a, true);
                }
                if let Some(c) = &queries[i].current {
                    for _ in 0..cfg.perturbations {
                        push(perturb(c, bounds, std, rng), false);
                    }
                }
            } else {
                for _ in 0..cfg.perturbations {
                    let g = match &best[i] {
                        Some(b) => perturb(&b.gains, bounds, std, rng),
                        None => uniform(bounds, rng),
                    };
                    push(g, false);
                }
            }
            for _ in 0..cfg.uniform_samples {
                push(uniform(bounds, rng), false);
            }
        }
        rows(&mut x, &cands, &owner, queries, d);
        let c = pass(screen, &x, cands.len(), "screen")?;
        stats.forward_passes += 1;
        stats.screen_rows_evaluated += cands.len();
        for (j, c) in c.iter().enumerate() {
            let i = owner[j];
            let j_cost = cost(&queries[i].weights, c);
            keep_best(&mut best[i], cands[j], *c, j_cost, None);
            if j_cost.is_finite() && !anchor_row[j] {
                screened[i].push((j_cost, cands[j]));
            }
        }
    }
    // Confirm on F̂: anchors first, then the best screened candidates (stable: ties keep the
    // earlier candidate).
    cands.clear();
    owner.clear();
    for (i, mut list) in screened.into_iter().enumerate() {
        list.sort_by(|a, b| a.0.total_cmp(&b.0));
        for g in anchors[i]
            .iter()
            .copied()
            .chain(list.into_iter().take(cfg.confirm).map(|(_, g)| g))
        {
            cands.push(g);
            owner.push(i);
        }
    }
    rows(&mut x, &cands, &owner, queries, d);
    let c = pass(full, &x, cands.len(), "predictor")?;
    stats.forward_passes += 1;
    stats.rows_evaluated += cands.len();
    let mut out: Vec<Option<Choice>> = vec![None; queries.len()];
    for (j, c) in c.iter().enumerate() {
        let i = owner[j];
        keep_best(
            &mut out[i],
            cands[j],
            *c,
            cost(&queries[i].weights, c),
            None,
        );
    }
    Ok((choices(out)?, stats))
}

/// The [`SearchMode::Proposal`] search (see its docs): one pass of π over every query, then
/// round 0 on `full` (F̂) with the anchors (current gains, when sent, then the nominal gains),
/// the K proposals (clamped into `bounds`) and N uniform samples, then `cfg.iterations` rounds
/// of N_r perturbations of the best so far plus N uniform samples. Ties keep the earlier
/// candidate, so a proposal wins only when F̂ predicts it strictly better than the anchors.
pub fn proposal_search<Q, P>(
    proposer: &mut Q,
    full: &mut P,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
) -> Result<(Vec<Choice>, SearchStats), SearchError<P::Error>>
where
    Q: GainProposer<Error = P::Error>,
    P: BatchPredictor,
{
    proposal_search_guarded(proposer, full, None, bounds, queries, cfg)
}

/// [`proposal_search`] with an optional horizon [`Guard`] scoring every candidate beside F̂.
pub fn proposal_search_guarded<Q, P>(
    proposer: &mut Q,
    full: &mut P,
    guard: Option<Guard<'_, P>>,
    bounds: &GainBounds,
    queries: &[Query],
    cfg: &SearchBudget,
) -> Result<(Vec<Choice>, SearchStats), SearchError<P::Error>>
where
    Q: GainProposer<Error = P::Error>,
    P: BatchPredictor,
{
    let d = full.input_dim();
    check_inputs(d, bounds, queries, cfg)?;
    check_guard(d, &guard)?;
    if cfg.mode != SearchMode::Proposal {
        return Err(invalid(
            "mode",
            format!("expected proposal, got {}", cfg.mode),
        ));
    }
    let width = d - NUM_GAINS + NUM_MEASURES;
    if proposer.input_dim() != width {
        return Err(invalid(
            "proposer.input_dim",
            format!(
                "{} differs from the predictor's context + {NUM_MEASURES} weights = {width}",
                proposer.input_dim()
            ),
        ));
    }
    let mut stats = SearchStats::default();
    if queries.is_empty() {
        return Ok((Vec::new(), stats));
    }
    let k = proposer.heads();
    let mut x: Vec<f32> = Vec::with_capacity(queries.len() * width);
    for q in queries {
        x.extend_from_slice(&q.context);
        x.extend(q.weights.iter().map(|w| *w as f32));
    }
    let proposed = proposer
        .propose(&x, queries.len())
        .map_err(SearchError::Predictor)?;
    if proposed.len() != queries.len() * k {
        return Err(invalid(
            "proposer",
            format!(
                "returned {} gain vectors for {} rows × {k} heads",
                proposed.len(),
                queries.len()
            ),
        ));
    }
    stats.proposal_rows_evaluated = queries.len();
    let nominal = nominal_in(bounds);
    // Round 0's anchors and proposals (non-finite heads skipped, the rest clamped).
    let start: Vec<Vec<[f64; NUM_GAINS]>> = queries
        .iter()
        .enumerate()
        .map(|(i, q)| {
            let heads = proposed[i * k..(i + 1) * k]
                .iter()
                .filter(|g| g.iter().all(|v| v.is_finite()))
                .map(|g| {
                    std::array::from_fn(|j| {
                        let [lo, hi] = bounds.0[j];
                        f64::from(g[j]).clamp(lo, hi)
                    })
                });
            q.current
                .into_iter()
                .chain([nominal])
                .chain(heads)
                .collect()
        })
        .collect();
    let best = rounds(full, guard, bounds, queries, cfg, &start, &mut stats)?;
    Ok((choices(best)?, stats))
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
            current: None,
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

    /// The screen of the cascade tests: the bowl with its minimum moved (a screen that is
    /// wrong in detail, as a distilled model is).
    fn off_bowl() -> Bowl {
        let mut b = bowl();
        b.target[0] += 1.5;
        b.target[6] -= 40.0;
        b
    }

    #[test]
    fn cascade_confirms_on_the_full_predictor_and_counts_its_rows() {
        let cfg = SearchBudget::CASCADE;
        let warm = Query {
            current: Some([10.0, 10.0, 20.0, 6.0, 6.0, 12.0, 400.0, 40.0]),
            ..query(0.0)
        };
        let qs = vec![query(0.0), warm.clone()];
        let (mut screen, mut full) = (off_bowl(), bowl());
        let (c, stats) = cascade_search(&mut screen, &mut full, &bounds(), &qs, &cfg).unwrap();
        let (s0, f0) = cfg.rows_per_vehicle(false, 0);
        let (s1, f1) = cfg.rows_per_vehicle(true, 0);
        assert_eq!(stats.screen_rows_evaluated, s0 + s1);
        assert_eq!(stats.rows_evaluated, f0 + f1);
        assert_eq!(stats.forward_passes, cfg.iterations + 2);
        assert_eq!((screen.calls, full.calls), (cfg.iterations + 1, 1));
        for ch in &c {
            // The prediction and cost are F̂'s (the bowl's), not the screen's.
            let row: Vec<f32> = ch.gains.iter().map(|v| *v as f32).chain([0.0; 3]).collect();
            let truth = full.predict(&row, 1).unwrap()[0];
            assert_eq!(ch.predicted, truth);
            assert!(ch.cost < 0.05, "{ch:?}");
        }
        // Never worse on F̂ than the anchors: the current and the nominal gains.
        for a in [warm.current.unwrap(), taco_core::Gains::NOMINAL.to_array()] {
            let row: Vec<f32> = a.iter().map(|v| *v as f32).chain([0.0; 3]).collect();
            assert!(c[1].cost <= f64::from(full.predict(&row, 1).unwrap()[0][0]));
        }
    }

    #[test]
    fn cascade_keeps_the_current_gains_when_nothing_screened_is_better() {
        // The vehicle already flies F̂'s optimum: no screened candidate can beat it on F̂.
        let target = bowl().target;
        let q = Query {
            current: Some(target),
            ..query(0.0)
        };
        let (c, _) = cascade_search(
            &mut off_bowl(),
            &mut bowl(),
            &bounds(),
            &[q],
            &SearchBudget::CASCADE,
        )
        .unwrap();
        assert_eq!(c[0].gains, target);
    }

    #[test]
    fn cascade_is_deterministic_and_independent_of_the_batch() {
        let cfg = SearchBudget::CASCADE;
        let on = |stream, current| Query {
            rng: RngStream::new(7, stream),
            current,
            ..query(0.5)
        };
        let warm = Some([5.0, 5.0, 10.0, 3.0, 3.0, 8.0, 500.0, 50.0]);
        let run = |qs: &[Query]| {
            cascade_search(&mut off_bowl(), &mut bowl(), &bounds(), qs, &cfg)
                .unwrap()
                .0
        };
        let alone = run(&[on(1, warm)]);
        let batch = run(&[query(0.0), on(1, warm), on(2, None)]);
        assert_eq!(alone[0], batch[1]);
        assert_eq!(alone, run(&[on(1, warm)]));
    }

    #[test]
    fn modes_need_their_search_and_the_current_gains_their_bounds() {
        let cascade = SearchBudget::CASCADE;
        let e = search(&mut bowl(), &bounds(), &[query(0.0)], &cascade).unwrap_err();
        assert!(
            matches!(e, SearchError::InvalidArgument(FieldError { ref field, .. }) if field == "mode")
        );
        let full = SearchBudget::default();
        let e = cascade_search(
            &mut off_bowl(),
            &mut bowl(),
            &bounds(),
            &[query(0.0)],
            &full,
        )
        .unwrap_err();
        assert!(
            matches!(e, SearchError::InvalidArgument(FieldError { ref field, .. }) if field == "mode")
        );
        let mut g = bowl().target;
        g[6] = 1e4;
        let q = Query {
            current: Some(g),
            ..query(0.0)
        };
        let e =
            cascade_search(&mut off_bowl(), &mut bowl(), &bounds(), &[q], &cascade).unwrap_err();
        assert!(
            matches!(e, SearchError::InvalidArgument(FieldError { ref field, .. }) if field == "vehicles[0].current_gains[6]")
        );
    }

    /// A proposal network stand-in: K fixed heads, one of them near the bowl's minimum
    /// (shifted by the context offset, so rows are told apart), and optionally a NaN head.
    struct Heads {
        heads: Vec<[f32; NUM_GAINS]>,
        calls: usize,
    }

    impl GainProposer for Heads {
        type Error = Never;
        fn input_dim(&self) -> usize {
            3 + NUM_MEASURES
        }
        fn heads(&self) -> usize {
            self.heads.len()
        }
        fn propose(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_GAINS]>, Never> {
            self.calls += 1;
            assert_eq!(x.len(), rows * self.input_dim());
            Ok((0..rows).flat_map(|_| self.heads.clone()).collect())
        }
    }

    fn heads() -> Heads {
        let t = bowl().target;
        let near: [f32; NUM_GAINS] =
            std::array::from_fn(|k| (t[k] + 0.02 * bounds().width(k)) as f32);
        Heads {
            heads: vec![
                [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 250.0, 35.0],
                near,
                [1e3; NUM_GAINS],
            ],
            calls: 0,
        }
    }

    #[test]
    fn proposal_search_refines_the_best_proposal_and_counts_its_rows() {
        let cfg = SearchBudget::PROPOSAL;
        let far = [18.0, 18.0, 28.0, 18.0, 18.0, 28.0, 210.0, 31.0];
        let warm = Query {
            current: Some(far),
            ..query(0.0)
        };
        let qs = vec![query(0.0), warm];
        let mut bowl_off = off_bowl();
        let mut pi = heads();
        let (c, stats) = proposal_search(&mut pi, &mut bowl_off, &bounds(), &qs, &cfg).unwrap();
        let k = pi.heads();
        assert_eq!(stats.proposal_rows_evaluated, 2);
        assert_eq!(
            stats.rows_evaluated,
            cfg.rows_per_vehicle(false, k).1 + cfg.rows_per_vehicle(true, k).1
        );
        assert_eq!(stats.forward_passes, cfg.iterations + 1);
        assert_eq!((pi.calls, bowl_off.calls), (1, cfg.iterations + 1));
        let t = off_bowl().target;
        for ch in &c {
            // Better than every anchor and head: the refinement moved towards the minimum.
            let near_cost: f64 = (0..NUM_GAINS)
                .map(|j| ((f64::from(heads().heads[1][j]) - t[j]) / bounds().width(j)).powi(2))
                .sum();
            assert!(ch.cost < near_cost, "{ch:?}");
            for (j, g) in ch.gains.iter().enumerate() {
                let [lo, hi] = bounds().0[j];
                assert!((lo..=hi).contains(g), "gain {j} = {g} outside the bounds");
            }
        }
    }

    #[test]
    fn proposal_search_keeps_the_current_gains_and_skips_non_finite_heads() {
        let target = bowl().target;
        let q = Query {
            current: Some(target),
            ..query(0.0)
        };
        let mut pi = heads();
        pi.heads.push([f32::NAN; NUM_GAINS]);
        let (c, _) = proposal_search(
            &mut pi,
            &mut bowl(),
            &bounds(),
            &[q],
            &SearchBudget::PROPOSAL,
        )
        .unwrap();
        assert_eq!(c[0].gains, target);
    }

    #[test]
    fn proposal_search_is_deterministic_and_checks_its_inputs() {
        let cfg = SearchBudget::PROPOSAL;
        let on = |stream| Query {
            rng: RngStream::new(9, stream),
            ..query(0.5)
        };
        let run = |qs: &[Query]| {
            proposal_search(&mut heads(), &mut bowl(), &bounds(), qs, &cfg)
                .unwrap()
                .0
        };
        let alone = run(&[on(1)]);
        assert_eq!(alone[0], run(&[query(0.0), on(1), on(2)])[1]);
        assert_eq!(alone, run(&[on(1)]));
        let field = |e: SearchError<Never>| match e {
            SearchError::InvalidArgument(FieldError { field, .. }) => field,
            other => panic!("expected InvalidArgument, got {other:?}"),
        };
        let full = SearchBudget::default();
        let e = proposal_search(&mut heads(), &mut bowl(), &bounds(), &[on(1)], &full);
        assert_eq!(field(e.unwrap_err()), "mode");
        let mut wide = bowl();
        wide.context = 4;
        let q = Query {
            context: vec![0.0; 4],
            ..on(1)
        };
        let e = proposal_search(&mut heads(), &mut wide, &bounds(), &[q], &cfg);
        assert_eq!(field(e.unwrap_err()), "proposer.input_dim");
    }

    /// A bowl whose minimum is somewhere else: the guard of the tests below.
    fn other_bowl() -> Bowl {
        Bowl {
            target: [2.0, 2.0, 4.0, 8.0, 8.0, 12.0, 300.0, 40.0],
            ..bowl()
        }
    }

    /// Distance of `g` to `t` in normalised units.
    fn dist(g: &[f64; NUM_GAINS], t: &[f64; NUM_GAINS]) -> f64 {
        (0..NUM_GAINS)
            .map(|k| ((g[k] - t[k]) / bounds().width(k)).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    #[test]
    fn a_guard_moves_the_choice_and_reports_f_hat_and_the_guard_apart() {
        let cfg = SearchBudget {
            iterations: 3,
            ..Default::default()
        };
        let qs = vec![query(0.0), query(0.5)];
        let (plain, plain_stats) = search(&mut bowl(), &bounds(), &qs, &cfg).unwrap();
        let mut g = other_bowl();
        let guard = Guard {
            predictor: &mut g,
            weight: 10.0,
        };
        let (guarded, stats) =
            search_guarded(&mut bowl(), Some(guard), &bounds(), &qs, &cfg).unwrap();
        assert_eq!(stats.guard_rows_evaluated, stats.rows_evaluated);
        assert_eq!(stats.rows_evaluated, plain_stats.rows_evaluated);
        assert_eq!(stats.forward_passes, 2 * plain_stats.forward_passes);
        assert_eq!(g.calls, cfg.iterations + 1);
        let (a, b) = (bowl().target, other_bowl().target);
        for (p, c) in plain.iter().zip(&guarded) {
            assert_eq!(p.guard_cost, None);
            assert_eq!(p.score, p.cost);
            // λ = 10 pulls the choice to the guard's minimum; the prediction stays F̂'s.
            assert!(dist(&c.gains, &b) < dist(&c.gains, &a), "{c:?}");
            assert!(dist(&p.gains, &a) < dist(&p.gains, &b), "{p:?}");
            let j_g = c.guard_cost.expect("a guarded choice has the guard's J");
            assert!((c.score - (c.cost + 10.0 * j_g)).abs() < 1e-9);
            assert!(c.cost > p.cost, "F̂'s own J is worse away from its minimum");
        }
    }

    #[test]
    fn a_zero_weight_guard_changes_no_choice() {
        let cfg = SearchBudget::PROPOSAL;
        let qs = vec![query(0.0), query(1.0)];
        let (plain, _) = proposal_search(&mut heads(), &mut bowl(), &bounds(), &qs, &cfg).unwrap();
        let mut g = other_bowl();
        let guard = Guard {
            predictor: &mut g,
            weight: 0.0,
        };
        let (zero, stats) =
            proposal_search_guarded(&mut heads(), &mut bowl(), Some(guard), &bounds(), &qs, &cfg)
                .unwrap();
        assert_eq!(stats.guard_rows_evaluated, stats.rows_evaluated);
        for (p, z) in plain.iter().zip(&zero) {
            assert_eq!(
                (p.gains, p.predicted, p.cost),
                (z.gains, z.predicted, z.cost)
            );
            assert!(z.guard_cost.is_some());
        }
    }

    #[test]
    fn a_bad_guard_is_refused_by_name() {
        let cfg = SearchBudget::default();
        let mut narrow = Bowl {
            context: 2,
            ..other_bowl()
        };
        let e = search_guarded(
            &mut bowl(),
            Some(Guard {
                predictor: &mut narrow,
                weight: 1.0,
            }),
            &bounds(),
            &[query(0.0)],
            &cfg,
        );
        assert!(matches!(e, Err(SearchError::InvalidArgument(f)) if f.field == "guard.input_dim"));
        for w in [-1.0, f64::NAN, f64::INFINITY] {
            let mut g = other_bowl();
            let e = search_guarded(
                &mut bowl(),
                Some(Guard {
                    predictor: &mut g,
                    weight: w,
                }),
                &bounds(),
                &[query(0.0)],
                &cfg,
            );
            assert!(
                matches!(e, Err(SearchError::InvalidArgument(f)) if f.field == "guard.weight"),
                "weight {w}"
            );
        }
    }
}
