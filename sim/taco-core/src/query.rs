//! What a vehicle asks the tuner and how hard the tuner may search, in domain terms: the
//! clients build these, `taco-proto` converts them to and from the wire, the server's search
//! consumes them. A trajectory reference on the wire is sampled into the lookahead when it is
//! converted, so a query always carries τ̄.

use serde::{Deserialize, Serialize};

use crate::airframe::{self, Airframe};
use crate::error::FieldError;
use crate::gains::Gains;
use crate::layout::{Lookahead, ModelKind, Observation};
use crate::measures::NUM_MEASURES;

/// One vehicle's question to the tuner.
#[derive(Debug, Clone, PartialEq)]
pub struct VehicleQuery {
    pub vehicle_id: String,
    pub obs: Observation,
    /// τ̄ relative to the vehicle's position.
    pub lookahead: Lookahead,
    /// Cost weights w of J = wᵀc; `None` takes the model's defaults.
    pub weights: Option<[f64; NUM_MEASURES]>,
    /// The gains the vehicle flies now (the last applied answer), if it says: the cascade
    /// search starts from them and always re-evaluates them (warm start; see
    /// [`SearchMode::Cascade`]).
    pub current_gains: Option<Gains>,
    /// The vehicle's airframe, if it says (a preset's or its own parameters; issue #16);
    /// `None` is the Crazyflie 2.0 ([`airframe::DEFAULT`]).
    pub airframe: Option<Airframe>,
}

impl VehicleQuery {
    /// The airframe the query is for.
    pub fn airframe_or_default(&self) -> Airframe {
        self.airframe.unwrap_or(airframe::DEFAULT)
    }

    /// The model context after the gains.
    pub fn context(&self, kind: ModelKind) -> Vec<f32> {
        kind.context(&self.obs, &self.lookahead, &self.airframe_or_default())
    }
}

/// How a search scores its candidates.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SearchMode {
    /// Every candidate on the predictor F̂ (the paper's random search, §IV-B).
    #[default]
    Full,
    /// Every candidate on a small screening predictor F̂_s distilled from F̂; the
    /// [`SearchBudget::confirm`] best of them plus the anchors (the vehicle's current gains,
    /// when it sends them, and the nominal gains) re-evaluated on F̂, which makes the choice.
    /// Warm start: the first round's N_r perturbations are drawn around the current gains.
    Cascade,
    /// The K gain proposals of a learned proposal network π(o, τ̄, w) (trained through F̂,
    /// models/train/proposal.py), the current gains (when sent) and the nominal gains on F̂,
    /// then [`SearchBudget::iterations`] rounds of N_r Gaussian perturbations of the best so
    /// far plus N uniform samples (N may be 0), all on F̂: a local search from a learned start
    /// instead of a random search over the whole box.
    Proposal,
}

impl SearchMode {
    pub const ALL: [SearchMode; 3] = [SearchMode::Full, SearchMode::Cascade, SearchMode::Proposal];

    /// The name used by command lines, JSON and GetModelInfo.
    pub fn name(self) -> &'static str {
        match self {
            SearchMode::Full => "full",
            SearchMode::Cascade => "cascade",
            SearchMode::Proposal => "proposal",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == s)
    }

    /// The modes' names, comma-separated (for command-line errors).
    pub fn names() -> String {
        let names: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
        names.join(", ")
    }

    /// The budget a server uses for this mode when a request names the mode and nothing else.
    pub fn default_budget(self) -> SearchBudget {
        match self {
            SearchMode::Full => SearchBudget::default(),
            SearchMode::Cascade => SearchBudget::CASCADE,
            SearchMode::Proposal => SearchBudget::PROPOSAL,
        }
    }
}

impl std::fmt::Display for SearchMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// How the answer is picked from the search's result (issue 13, "safe selection").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Selection {
    /// The search's minimum of F̂'s predicted cost (the paper's rule).
    #[default]
    Argmin,
    /// The search's answer, the current gains (when sent) and the nominal gains are scored on
    /// every member of the model's ensemble; the lowest mean + κ·std of the members' costs
    /// answers, so a candidate the members disagree on loses to a safe one they agree on.
    Pessimistic,
}

impl Selection {
    pub const ALL: [Selection; 2] = [Selection::Argmin, Selection::Pessimistic];

    /// The name used by command lines, JSON and GetModelInfo.
    pub fn name(self) -> &'static str {
        match self {
            Selection::Argmin => "argmin",
            Selection::Pessimistic => "pessimistic",
        }
    }

    pub fn from_name(s: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == s)
    }

    /// The rules' names, comma-separated (for command-line errors).
    pub fn names() -> String {
        let names: Vec<&str> = Self::ALL.iter().map(|m| m.name()).collect();
        names.join(", ")
    }
}

impl std::fmt::Display for Selection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Which candidate a selection answered with.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Answer {
    /// The search's result.
    #[default]
    Search,
    /// The vehicle's current gains (a safe candidate).
    CurrentGains,
    /// The nominal gains (a safe candidate).
    NominalGains,
}

impl Answer {
    pub fn name(self) -> &'static str {
        match self {
            Answer::Search => "search",
            Answer::CurrentGains => "current_gains",
            Answer::NominalGains => "nominal_gains",
        }
    }
}

/// The random-search budget (paper §IV-B): N uniform candidates, then `iterations` rounds of
/// N_r Gaussian perturbations of the best so far plus N fresh uniform ones; in
/// [`SearchMode::Cascade`] these rounds run on the screening predictor.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SearchBudget {
    /// N: uniform samples in the first round and in every iteration.
    pub uniform_samples: usize,
    /// N_r: Gaussian perturbations of the best candidate per iteration.
    pub perturbations: usize,
    /// Refinement iterations after the first round.
    pub iterations: usize,
    /// Perturbation standard deviation as a fraction of each gain's bound width.
    pub perturbation_std: f64,
    /// How candidates are scored.
    #[serde(default)]
    pub mode: SearchMode,
    /// Cascade: screened candidates re-evaluated on F̂ (besides the anchors). 0 in Full mode.
    #[serde(default)]
    pub confirm: usize,
    /// How the answer is picked from the search's result (every mode).
    #[serde(default)]
    pub selection: Selection,
}

impl Default for SearchBudget {
    fn default() -> Self {
        Self {
            uniform_samples: 256,
            perturbations: 256,
            iterations: 2,
            perturbation_std: 0.05,
            mode: SearchMode::Full,
            confirm: 0,
            selection: Selection::Argmin,
        }
    }
}

impl SearchBudget {
    /// Upper bound on candidates per vehicle; budgets above it are refused.
    pub const MAX_CANDIDATES_PER_VEHICLE: usize = 1 << 16;
    /// Upper bound on [`SearchBudget::confirm`].
    pub const MAX_CONFIRM: usize = 1024;

    /// The cascade's default budget (issue 14; chosen on validation data, see
    /// server/taco-server/README.md "Search modes").
    pub const CASCADE: SearchBudget = SearchBudget {
        uniform_samples: 96,
        perturbations: 64,
        iterations: 1,
        perturbation_std: 0.05,
        mode: SearchMode::Cascade,
        confirm: 8,
        selection: Selection::Argmin,
    };

    /// The proposal search's default budget (issue 14; chosen on validation flights, see
    /// docs/results.md "a validation-seed protocol"): one round of 24 perturbations (σ = 10 %)
    /// of the best of the proposals and anchors; no uniform samples (30 rows on F̂).
    pub const PROPOSAL: SearchBudget = SearchBudget {
        uniform_samples: 0,
        perturbations: 24,
        iterations: 1,
        perturbation_std: 0.1,
        mode: SearchMode::Proposal,
        confirm: 0,
        selection: Selection::Argmin,
    };

    /// Candidates of the random search per vehicle (in Cascade mode: screened ones, without
    /// the anchors and the warm-start perturbations).
    pub fn candidates_per_vehicle(&self) -> usize {
        self.uniform_samples + self.iterations * (self.perturbations + self.uniform_samples)
    }

    /// Rows per vehicle on (F̂_s, F̂); `warm`: the vehicle sent its current gains (Cascade:
    /// anchors are the nominal gains and, when warm, the current gains, whose N_r
    /// perturbations are screened too); `proposals`: K, the proposal model's heads (Proposal
    /// mode; its one row on π per vehicle is not counted here).
    pub fn rows_per_vehicle(&self, warm: bool, proposals: usize) -> (usize, usize) {
        match self.mode {
            SearchMode::Full => (0, self.candidates_per_vehicle()),
            SearchMode::Proposal => (
                0,
                proposals + 1 + usize::from(warm) + self.candidates_per_vehicle(),
            ),
            SearchMode::Cascade => {
                let anchors = 1 + usize::from(warm);
                let perturbed = if warm { self.perturbations } else { 0 };
                (
                    self.candidates_per_vehicle() + anchors + perturbed,
                    self.confirm + anchors,
                )
            }
        }
    }

    /// N ≥ 1 (N ≥ 0 in Proposal mode), σ ∈ (0, 1], at most
    /// [`Self::MAX_CANDIDATES_PER_VEHICLE`] candidates.
    pub fn validate(&self) -> Result<(), FieldError> {
        if self.uniform_samples == 0 && self.mode != SearchMode::Proposal {
            return Err(FieldError::new("uniform_samples", "must be >= 1"));
        }
        if !(self.perturbation_std.is_finite()
            && self.perturbation_std > 0.0
            && self.perturbation_std <= 1.0)
        {
            return Err(FieldError::new(
                "perturbation_std",
                format!("must be in (0, 1], got {}", self.perturbation_std),
            ));
        }
        let n = self
            .uniform_samples
            .checked_add(self.perturbations)
            .and_then(|r| r.checked_mul(self.iterations))
            .and_then(|r| r.checked_add(self.uniform_samples));
        match self.mode {
            SearchMode::Full | SearchMode::Proposal if self.confirm != 0 => {
                return Err(FieldError::new(
                    "confirm",
                    format!(
                        "only the cascade mode confirms candidates; got {}",
                        self.confirm
                    ),
                ));
            }
            SearchMode::Cascade if !(1..=Self::MAX_CONFIRM).contains(&self.confirm) => {
                return Err(FieldError::new(
                    "confirm",
                    format!("must be in 1..={}, got {}", Self::MAX_CONFIRM, self.confirm),
                ));
            }
            _ => {}
        }
        match n {
            Some(n) if n <= Self::MAX_CANDIDATES_PER_VEHICLE => Ok(()),
            _ => Err(FieldError::new(
                "budget",
                format!(
                    "more than {} candidates per vehicle",
                    Self::MAX_CANDIDATES_PER_VEHICLE
                ),
            )),
        }
    }
}

/// A request's budget: `None` fields take the server's defaults.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BudgetRequest {
    pub uniform_samples: Option<usize>,
    pub perturbations: Option<usize>,
    pub iterations: Option<usize>,
    pub perturbation_std: Option<f64>,
    /// `None`: the server's default mode. A request naming another mode than the server's
    /// default takes that mode's defaults ([`SearchMode::default_budget`]) for the other
    /// fields.
    pub mode: Option<SearchMode>,
    pub confirm: Option<usize>,
    /// `None`: the server's default rule (whatever the mode).
    pub selection: Option<Selection>,
}

impl BudgetRequest {
    /// The whole budget, as a request that overrides every default.
    pub fn exactly(b: SearchBudget) -> Self {
        let SearchBudget {
            uniform_samples,
            perturbations,
            iterations,
            perturbation_std,
            mode,
            confirm,
            selection,
        } = b;
        Self {
            uniform_samples: Some(uniform_samples),
            perturbations: Some(perturbations),
            iterations: Some(iterations),
            perturbation_std: Some(perturbation_std),
            mode: Some(mode),
            // 0 (Full mode) is "unset" on the wire; it resolves to the Full mode's 0.
            confirm: (confirm != 0).then_some(confirm),
            selection: Some(selection),
        }
    }

    /// `Some(self)` unless every field takes the default (`None`: send no budget at all).
    pub fn overrides(self) -> Option<Self> {
        (self != Self::default()).then_some(self)
    }

    /// The budget this request asks for: its mode (or `defaults`' mode), the fields it sets,
    /// and for the others `defaults`' values when the mode is `defaults`' mode, else that
    /// mode's [`SearchMode::default_budget`]. The selection rule, when unset, is `defaults`'
    /// whatever the mode.
    pub fn resolve(&self, defaults: &SearchBudget) -> SearchBudget {
        self.resolve_with(defaults, SearchMode::default_budget)
    }

    /// [`Self::resolve`] with the other modes' budgets given by `mode_defaults` instead of
    /// [`SearchMode::default_budget`] (a model whose proposal names its own budget, issue 16).
    pub fn resolve_with(
        &self,
        defaults: &SearchBudget,
        mode_defaults: impl Fn(SearchMode) -> SearchBudget,
    ) -> SearchBudget {
        let mode = self.mode.unwrap_or(defaults.mode);
        let base = if mode == defaults.mode {
            *defaults
        } else {
            mode_defaults(mode)
        };
        SearchBudget {
            uniform_samples: self.uniform_samples.unwrap_or(base.uniform_samples),
            perturbations: self.perturbations.unwrap_or(base.perturbations),
            iterations: self.iterations.unwrap_or(base.iterations),
            perturbation_std: self.perturbation_std.unwrap_or(base.perturbation_std),
            mode,
            confirm: self.confirm.unwrap_or(base.confirm),
            selection: self.selection.unwrap_or(defaults.selection),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn budget_counts_and_limits() {
        let b = SearchBudget::default();
        assert_eq!(b.candidates_per_vehicle(), 256 + 2 * 512);
        assert!(b.validate().is_ok());
        let big = SearchBudget {
            iterations: usize::MAX,
            ..b
        };
        assert_eq!(big.validate().unwrap_err().field, "budget");
        let zero = SearchBudget {
            uniform_samples: 0,
            ..b
        };
        assert_eq!(zero.validate().unwrap_err().field, "uniform_samples");
    }

    #[test]
    fn requests_resolve_against_defaults() {
        let d = SearchBudget::default();
        let r = BudgetRequest {
            iterations: Some(5),
            ..Default::default()
        };
        assert_eq!(r.resolve(&d).iterations, 5);
        assert_eq!(r.resolve(&d).uniform_samples, d.uniform_samples);
        let exact = SearchBudget {
            uniform_samples: 7,
            perturbations: 3,
            iterations: 1,
            perturbation_std: 0.2,
            ..SearchBudget::default()
        };
        assert_eq!(BudgetRequest::exactly(exact).resolve(&d), exact);
        // Another mode than the default's: that mode's defaults for the unset fields.
        let cascade = BudgetRequest {
            mode: Some(SearchMode::Cascade),
            confirm: Some(3),
            ..Default::default()
        }
        .resolve(&d);
        assert_eq!(
            cascade,
            SearchBudget {
                confirm: 3,
                ..SearchBudget::CASCADE
            }
        );
        let back = BudgetRequest {
            mode: Some(SearchMode::Full),
            ..Default::default()
        }
        .resolve(&SearchBudget::CASCADE);
        assert_eq!(back, SearchBudget::default());
        // The server's selection rule carries over to a request naming another mode …
        let safe = SearchBudget {
            selection: Selection::Pessimistic,
            ..SearchBudget::default()
        };
        let other = BudgetRequest {
            mode: Some(SearchMode::Proposal),
            ..Default::default()
        }
        .resolve(&safe);
        assert_eq!(other.selection, Selection::Pessimistic);
        assert_eq!(other.perturbations, SearchBudget::PROPOSAL.perturbations);
        // A model's own proposal budget replaces the mode's for the unset fields only.
        let own_proposal = |m: SearchMode| match m {
            SearchMode::Proposal => SearchBudget {
                iterations: 2,
                ..SearchBudget::PROPOSAL
            },
            _ => m.default_budget(),
        };
        let r = BudgetRequest {
            mode: Some(SearchMode::Proposal),
            perturbations: Some(8),
            ..Default::default()
        };
        let b = r.resolve_with(&d, own_proposal);
        assert_eq!((b.iterations, b.perturbations), (2, 8));
        assert_eq!(
            r.resolve_with(&d, SearchMode::default_budget),
            r.resolve(&d)
        );
        // … and a request can name its own.
        let own = BudgetRequest {
            selection: Some(Selection::Argmin),
            ..Default::default()
        }
        .resolve(&safe);
        assert_eq!(own.selection, Selection::Argmin);
        for r in Selection::ALL {
            assert_eq!(Selection::from_name(r.name()), Some(r));
        }
        assert_eq!(Selection::from_name("best"), None);
    }

    #[test]
    fn modes_validate_their_confirm_count_and_count_rows() {
        let c = SearchBudget::CASCADE;
        assert!(c.validate().is_ok());
        for bad in [0, SearchBudget::MAX_CONFIRM + 1] {
            let e = SearchBudget { confirm: bad, ..c }.validate().unwrap_err();
            assert_eq!(e.field, "confirm");
        }
        let e = SearchBudget {
            confirm: 2,
            ..SearchBudget::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "confirm");
        // Cold (nominal only) and warm (current + nominal) vehicles.
        assert_eq!(c.rows_per_vehicle(false, 4), (256 + 1, 8 + 1));
        assert_eq!(c.rows_per_vehicle(true, 4), (256 + 2 + 64, 8 + 2));
        assert_eq!(SearchBudget::default().rows_per_vehicle(true, 4), (0, 1280));
        // Proposal: K heads + nominal (+ current), then N_r perturbations; N may be 0 there
        // (and only there), and it confirms nothing.
        let p = SearchBudget::PROPOSAL;
        assert!(p.validate().is_ok());
        assert_eq!(p.rows_per_vehicle(false, 4), (0, 4 + 1 + 24));
        assert_eq!(p.rows_per_vehicle(true, 4), (0, 4 + 2 + 24));
        let e = SearchBudget { confirm: 1, ..p }.validate().unwrap_err();
        assert_eq!(e.field, "confirm");
        let e = SearchBudget {
            uniform_samples: 0,
            ..SearchBudget::default()
        }
        .validate()
        .unwrap_err();
        assert_eq!(e.field, "uniform_samples");
        for m in SearchMode::ALL {
            assert_eq!(SearchMode::from_name(m.name()), Some(m));
            assert_eq!(m.default_budget().mode, m);
        }
    }
}
