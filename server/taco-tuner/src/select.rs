//! Safe selection (issue 13): the last step of every search mode, which decides between the
//! search's answer and the safe candidates.
//!
//! The search minimises F̂'s predicted cost over thousands of candidates, so its answer is
//! exactly where F̂'s errors are most optimistic (the "optimiser's curse"; in closed loop the
//! flights where TACO does worse than the nominal gains). [`Selection::Pessimistic`] scores the
//! search's answer, the vehicle's current gains (when sent) and the nominal gains on every member
//! of an ensemble of predictors (F̂ first, then members trained on other data orders and
//! resamples) and answers with the lowest
//!
//! ```text
//! s(g) = mean_m J_m(g) + κ · std_m J_m(g),   J_m = wᵀ F̂_m(g, o, τ̄)
//! ```
//!
//! (a lower confidence bound on the improvement, as in pessimistic offline optimisation, e.g.
//! Kidambi et al. 2020, MOReL; Yu et al. 2020, MOPO). Where the members agree the search's
//! answer keeps its predicted advantage; where they disagree it must beat the safe candidates
//! by κ standard deviations. The reported prediction is F̂'s (member 0), as for
//! [`Selection::Argmin`].

use taco_core::{Answer, GainBounds, Gains, NUM_GAINS, NUM_MEASURES, Selection, cost};

use crate::{BatchPredictor, Choice, Query, SearchError, invalid, pass, rows};

/// The answer of one vehicle after the selection rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Selected {
    pub gains: [f64; NUM_GAINS],
    /// F̂'s prediction for the answer.
    pub predicted: [f32; NUM_MEASURES],
    /// F̂'s J = wᵀc for the answer.
    pub cost: f64,
    /// The rule that answered.
    pub selection: Selection,
    /// Which candidate it answered with.
    pub answer: Answer,
    /// The ensemble's mean and standard deviation of J for the answer (pessimistic rule only).
    pub ensemble: Option<(f64, f64)>,
    /// The horizon guard's J for the answer (a guarded search's answer only).
    pub guard_cost: Option<f64>,
}

impl Selected {
    /// The search's choice as the argmin rule's answer.
    pub fn argmin(c: &Choice) -> Self {
        Self {
            gains: c.gains,
            predicted: c.predicted,
            cost: c.cost,
            selection: Selection::Argmin,
            answer: Answer::Search,
            ensemble: None,
            guard_cost: c.guard_cost,
        }
    }
}

/// Settings of the pessimistic rule.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PessimisticRule {
    /// κ ≥ 0: standard deviations of the ensemble's J a candidate pays (0: the ensemble mean).
    pub kappa: f64,
}

impl PessimisticRule {
    pub fn validate(&self) -> Result<(), taco_core::FieldError> {
        if !(self.kappa.is_finite() && self.kappa >= 0.0) {
            return Err(taco_core::FieldError::new(
                "kappa",
                format!("must be finite and >= 0, got {}", self.kappa),
            ));
        }
        Ok(())
    }
}

/// The nominal gains moved into `bounds`.
pub fn nominal_in(bounds: &GainBounds) -> [f64; NUM_GAINS] {
    let g = Gains::NOMINAL.to_array();
    std::array::from_fn(|k| g[k].clamp(bounds.0[k][0], bounds.0[k][1]))
}

/// Rows the pessimistic rule evaluates on each ensemble member (F̂ included) for a vehicle
/// (`warm`: it sent its current gains).
pub fn pessimistic_rows(warm: bool) -> usize {
    2 + usize::from(warm)
}

/// [`Selection::Pessimistic`] over `choices` (the search's answers, one per query): the
/// candidates of query i are its choice, its current gains (when sent) and the nominal gains,
/// in that order (ties keep the earlier one); one batched pass per member. Returns the answers
/// and the rows evaluated on each member. A candidate with a non-finite cost on any member never
/// answers; if all do, the search's choice answers.
pub fn pessimistic<P: BatchPredictor>(
    primary: &mut P,
    others: &mut [P],
    bounds: &GainBounds,
    queries: &[Query],
    choices: &[Choice],
    rule: &PessimisticRule,
) -> Result<(Vec<Selected>, usize), SearchError<P::Error>> {
    rule.validate()?;
    if others.is_empty() {
        return Err(invalid(
            "selection",
            "the pessimistic rule needs an ensemble of at least 2 predictors",
        ));
    }
    if choices.len() != queries.len() {
        return Err(invalid(
            "choices",
            format!("{} choices for {} queries", choices.len(), queries.len()),
        ));
    }
    let d = primary.input_dim();
    if let Some(m) = others.iter().position(|p| p.input_dim() != d) {
        return Err(invalid(
            format!("ensemble[{}].input_dim", m + 1),
            format!("{} differs from the predictor's {d}", others[m].input_dim()),
        ));
    }
    let nominal = nominal_in(bounds);
    let (mut cands, mut owner, mut kind) = (Vec::new(), Vec::new(), Vec::new());
    for (i, (q, c)) in queries.iter().zip(choices).enumerate() {
        cands.push(c.gains);
        owner.push(i);
        kind.push(Answer::Search);
        if let Some(g) = q.current {
            cands.push(g);
            owner.push(i);
            kind.push(Answer::CurrentGains);
        }
        cands.push(nominal);
        owner.push(i);
        kind.push(Answer::NominalGains);
    }
    let mut x = Vec::new();
    rows(&mut x, &cands, &owner, queries, d);
    let n = cands.len();
    let first = pass(primary, &x, n, "predictor")?;
    let mut costs: Vec<Vec<f64>> = vec![
        first
            .iter()
            .zip(&owner)
            .map(|(c, &i)| cost(&queries[i].weights, c))
            .collect(),
    ];
    for (m, p) in others.iter_mut().enumerate() {
        let c = pass(p, &x, n, &format!("ensemble[{}]", m + 1))?;
        costs.push(
            c.iter()
                .zip(&owner)
                .map(|(c, &i)| cost(&queries[i].weights, c))
                .collect(),
        );
    }
    let members = costs.len() as f64;
    /// A query's best finalist so far: score, row, (mean, std).
    type Best = Option<(f64, usize, (f64, f64))>;
    let mut out: Vec<Best> = vec![None; queries.len()];
    for j in 0..n {
        let js: Vec<f64> = costs.iter().map(|c| c[j]).collect();
        if js.iter().any(|v| !v.is_finite()) {
            continue;
        }
        let mean = js.iter().sum::<f64>() / members;
        let std = (js.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / members).sqrt();
        let score = mean + rule.kappa * std;
        let best = &mut out[owner[j]];
        if best.is_none_or(|(s, _, _)| score < s) {
            *best = Some((score, j, (mean, std)));
        }
    }
    let selected = out
        .into_iter()
        .enumerate()
        .map(|(i, b)| match b {
            Some((_, j, stats)) => Selected {
                gains: cands[j],
                predicted: first[j],
                cost: costs[0][j],
                selection: Selection::Pessimistic,
                answer: kind[j],
                ensemble: Some(stats),
                guard_cost: if kind[j] == Answer::Search {
                    choices[owner[j]].guard_cost
                } else {
                    None
                },
            },
            None => Selected {
                selection: Selection::Pessimistic,
                ..Selected::argmin(&choices[i])
            },
        })
        .collect::<Vec<_>>();
    Ok((selected, n))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::RngStream;

    /// c_0 = a + b·(g_0 − centre)²: members differ in `b` (disagreement grows away from the
    /// centre); other outputs 0.
    struct Quad {
        a: f32,
        b: f32,
        centre: f32,
        calls: usize,
    }

    #[derive(Debug, thiserror::Error)]
    #[error("quad")]
    struct Never;

    impl BatchPredictor for Quad {
        type Error = Never;
        fn input_dim(&self) -> usize {
            NUM_GAINS + 1
        }
        fn predict(&mut self, x: &[f32], rows: usize) -> Result<Vec<[f32; NUM_MEASURES]>, Never> {
            self.calls += 1;
            Ok((0..rows)
                .map(|r| {
                    let g0 = x[r * (NUM_GAINS + 1)];
                    let mut c = [0.0; NUM_MEASURES];
                    c[0] = self.a + self.b * (g0 - self.centre).powi(2);
                    c
                })
                .collect())
        }
    }

    fn quad(b: f32) -> Quad {
        Quad {
            a: 0.1,
            b,
            centre: Gains::NOMINAL.to_array()[0] as f32,
            calls: 0,
        }
    }

    fn query(current: Option<[f64; NUM_GAINS]>) -> Query {
        let mut w = [0.0; NUM_MEASURES];
        w[0] = 1.0;
        Query {
            context: vec![0.0],
            weights: w,
            rng: RngStream::new(0, 0),
            current,
        }
    }

    fn choice_at(g0: f64, cost: f64) -> Choice {
        let mut gains = nominal_in(&taco_core::TRAINING_GAIN_BOUNDS);
        gains[0] = g0;
        Choice {
            gains,
            predicted: [0.0; NUM_MEASURES],
            cost,
            guard_cost: None,
            score: cost,
        }
    }

    #[test]
    fn disagreement_keeps_the_safe_candidate_and_agreement_keeps_the_search() {
        let bounds = taco_core::TRAINING_GAIN_BOUNDS;
        let nominal0 = Gains::NOMINAL.to_array()[0];
        // F̂ (b = −0.01) thinks moving g_0 away from nominal helps; the other members think it
        // hurts: the search's answer far from nominal loses to the nominal gains …
        let far = choice_at(nominal0 + 5.0, 0.1 - 0.01 * 25.0);
        let mut primary = quad(-0.01);
        let mut others = vec![quad(0.02), quad(0.05)];
        let q = [query(None)];
        let (s, rows) = pessimistic(
            &mut primary,
            &mut others,
            &bounds,
            &q,
            &[far],
            &PessimisticRule { kappa: 1.0 },
        )
        .unwrap();
        assert_eq!(s[0].answer, Answer::NominalGains);
        assert_eq!(s[0].selection, Selection::Pessimistic);
        assert_eq!(s[0].gains, nominal_in(&bounds));
        assert_eq!(rows, pessimistic_rows(false));
        // The reported prediction is F̂'s.
        assert!((s[0].cost - 0.1).abs() < 1e-6);
        let (mean, std) = s[0].ensemble.unwrap();
        assert!((mean - 0.1).abs() < 1e-6 && std < 1e-6);
        // … while members that agree with F̂ keep the search's answer.
        let mut others = vec![quad(-0.01), quad(-0.012)];
        let (s, _) = pessimistic(
            &mut primary,
            &mut others,
            &bounds,
            &q,
            &[far],
            &PessimisticRule { kappa: 1.0 },
        )
        .unwrap();
        assert_eq!(s[0].answer, Answer::Search);
        assert_eq!(s[0].gains, far.gains);
    }

    #[test]
    fn current_gains_are_a_candidate_and_kappa_trades_mean_for_agreement() {
        let bounds = taco_core::TRAINING_GAIN_BOUNDS;
        let nominal0 = Gains::NOMINAL.to_array()[0];
        let mut current = nominal_in(&bounds);
        current[0] = nominal0 + 1.0;
        let far = choice_at(nominal0 + 4.0, 0.0);
        // Members: J = 0.1 + b·d² − 0.05·√|d| with b ∈ {−0.005, 0, 0.005}: every member sees
        // the same bonus for moving away from nominal, and a spread ∝ d². Means: far (d = 4)
        // 0.0, current (d = 1) 0.05, nominal 0.1; spreads 0.065, 0.004, 0.
        struct Shifted(Quad, f32);
        impl BatchPredictor for Shifted {
            type Error = Never;
            fn input_dim(&self) -> usize {
                self.0.input_dim()
            }
            fn predict(
                &mut self,
                x: &[f32],
                rows: usize,
            ) -> Result<Vec<[f32; NUM_MEASURES]>, Never> {
                let mut c = self.0.predict(x, rows)?;
                for (r, c) in c.iter_mut().enumerate() {
                    let d = x[r * (NUM_GAINS + 1)] - self.0.centre;
                    // A bonus for moving away from nominal, the same for every member.
                    c[0] -= self.1 * d.abs().sqrt();
                }
                Ok(c)
            }
        }
        let mk = |b| Shifted(quad(b), 0.05);
        let mut primary = mk(-0.005);
        let mut others = vec![mk(0.0), mk(0.005)];
        let q = [query(Some(current))];
        let pick = |kappa, primary: &mut Shifted, others: &mut [Shifted]| {
            pessimistic(
                primary,
                others,
                &bounds,
                &q,
                &[far],
                &PessimisticRule { kappa },
            )
            .unwrap()
            .0[0]
        };
        // κ = 0: the means decide: the far answer.
        assert_eq!(pick(0.0, &mut primary, &mut others).answer, Answer::Search);
        // κ = 1: the far answer's spread costs more than its lower mean.
        let s = pick(1.0, &mut primary, &mut others);
        assert_eq!(s.answer, Answer::CurrentGains);
        assert_eq!(s.gains, current);
    }

    #[test]
    fn bad_settings_and_non_finite_costs() {
        let bounds = taco_core::TRAINING_GAIN_BOUNDS;
        let q = [query(None)];
        let c = [choice_at(Gains::NOMINAL.to_array()[0], 0.1)];
        let mut primary = quad(0.0);
        let e = pessimistic(
            &mut primary,
            &mut [],
            &bounds,
            &q,
            &c,
            &PessimisticRule { kappa: 1.0 },
        )
        .unwrap_err();
        assert!(matches!(e, SearchError::InvalidArgument(ref f) if f.field == "selection"));
        let e = pessimistic(
            &mut primary,
            &mut [quad(0.0)],
            &bounds,
            &q,
            &c,
            &PessimisticRule { kappa: f64::NAN },
        )
        .unwrap_err();
        assert!(matches!(e, SearchError::InvalidArgument(ref f) if f.field == "kappa"));
        // A member that predicts NaN everywhere: no candidate has a finite score, the search's
        // choice answers.
        let mut nan = quad(f32::NAN);
        nan.a = f32::NAN;
        let (s, _) = pessimistic(
            &mut primary,
            &mut [nan],
            &bounds,
            &q,
            &c,
            &PessimisticRule { kappa: 1.0 },
        )
        .unwrap();
        assert_eq!(s[0].answer, Answer::Search);
        assert_eq!(s[0].ensemble, None);
    }
}
