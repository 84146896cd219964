//! The domain-level engine: owns the predictor and answers requests synchronously (the
//! service calls it from `tokio::task::spawn_blocking`). No wire types here.

use std::path::Path;
use std::time::{Duration, Instant};

use taco_core::{
    Airframe, BudgetRequest, FieldError, GAIN_NAMES, GainBounds, Gains, ModelKind, NUM_GAINS,
    NUM_MEASURES, SearchBudget, SearchMode, Selection, VehicleQuery,
};
use taco_model::{ModelError, Predictor, PredictorConfig, Proposer, Role};
use taco_sim::datagen::query_lookahead;
use taco_tuner::adapt::{AdaptError, AdaptProblem};
use taco_tuner::select::{PessimisticRule, Selected};
use taco_tuner::{BatchPredictor, GainProposer, Guard, Query, RngStream, SearchError};

pub use taco_tuner::api::{
    AdaptOutcome, AdaptRequest, AirframeInfo, GainChoice, GuardInfo, Limits, ModelInfo,
    OptimizeOutcome, OptimizeRequest, PredictOutcome, PredictionRow, SearchModeInfo, SelectionInfo,
    Work,
};

use crate::error::ServerError;
use crate::predictor::{GradModel, ModelPredictor, ModelProposer};

/// Engine settings.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EngineConfig {
    pub limits: Limits,
    /// The server's default budget: the fields set here on top of the default mode's
    /// [`SearchMode::default_budget`]; the default mode is `mode` when set, else Proposal for
    /// a model that ships a gain proposal and Full for one that does not (the proposal search
    /// matches the full search's closed-loop quality at 43× fewer FLOPs on 2 750 validation
    /// flights; docs/results.md, issue 14).
    pub default_budget: BudgetRequest,
    /// The horizon guard's weight λ (models whose metadata names a guard): `None` keeps the
    /// metadata's; 0 switches the guard off (it is then not evaluated).
    pub guard_weight: Option<f64>,
    /// The seed of the search's random streams for requests that send none (OptimizeGains,
    /// TuneStream, AdaptTrajectory's gain search): 0 unless set. Same seed and inputs → same
    /// gains; another seed draws other candidates, which measures how much a closed-loop table
    /// owes to the search's own randomness (docs/results.md).
    pub default_seed: u64,
}

/// A validated OptimizeGains request: its search queries and resolved budget.
#[derive(Debug, Clone, PartialEq)]
pub struct PreparedOptimize {
    ids: Vec<String>,
    queries: Vec<Query>,
    cfg: SearchBudget,
    /// Candidate rows per refinement round (vehicles × (N + N_r), plus the anchors and the
    /// warm-start perturbations in a cascade's first round).
    round_rows: usize,
    /// Rows of the whole search (and the selection) on every network.
    rows: Rows,
}

/// Rows evaluated on each network.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
struct Rows {
    /// The screening predictor F̂_s (Cascade).
    screen: usize,
    /// F̂.
    full: usize,
    /// The proposal network π (Proposal: one per vehicle).
    proposal: usize,
    /// The ensemble members other than F̂ (pessimistic selection).
    ensemble: usize,
    /// The horizon guard (Full and Proposal searches of a model with a guard).
    guard: usize,
}

impl PreparedOptimize {
    pub fn vehicles(&self) -> usize {
        self.ids.len()
    }

    pub fn round_rows(&self) -> usize {
        self.round_rows
    }

    /// Predictor rows of the whole search (all rounds, every network, the selection).
    pub fn total_rows(&self) -> usize {
        let Rows {
            screen,
            full,
            proposal,
            ensemble,
            guard,
        } = self.rows;
        screen + full + proposal + ensemble + guard
    }

    /// The resolved budget.
    pub fn budget(&self) -> &SearchBudget {
        &self.cfg
    }
}

/// The predictor plus everything needed to answer requests.
#[derive(Debug)]
pub struct Engine {
    predictor: ModelPredictor,
    /// The screening model of cascade searches (when the model's metadata names one).
    screen: Option<ModelPredictor>,
    /// The gain proposal of proposal searches (when the model's metadata names one).
    proposer: Option<ModelProposer>,
    /// FLOPs per row of every network; 0 where the metadata does not record the widths.
    flops: Flops,
    /// The ensemble members other than F̂ (pessimistic selection; empty without an ensemble).
    ensemble: Vec<ModelPredictor>,
    /// The pessimistic rule's settings (κ from the model metadata).
    rule: PessimisticRule,
    /// The horizon guard and its weight λ > 0 (when the metadata names one and the config does
    /// not switch it off).
    guard: Option<(ModelPredictor, f64)>,
    /// The gradient graph (Full models that ship one): needed by AdaptTrajectory.
    gradient: Option<GradModel>,
    kind: ModelKind,
    bounds: GainBounds,
    default_weights: [f64; NUM_MEASURES],
    default_budget: SearchBudget,
    /// The Proposal mode's budget for this model (its proposal's `search_budget`, else
    /// [`SearchBudget::PROPOSAL`]): what a request naming that mode gets for unset fields.
    proposal_budget: SearchBudget,
    config: EngineConfig,
    info: ModelInfo,
}

/// A mode's budget for a model whose Proposal-mode budget is `proposal` (its proposal's
/// `search_budget`, else [`SearchBudget::PROPOSAL`]); the other modes' are their constants.
fn mode_budget(proposal: SearchBudget, mode: SearchMode) -> SearchBudget {
    match mode {
        SearchMode::Proposal => proposal,
        _ => mode.default_budget(),
    }
}

/// The model version: the training dataset's checksum when the metadata has one.
fn model_version(meta: &taco_model::ModelMetadata) -> String {
    let s = |v: &serde_json::Value, k: &str| v.get(k).and_then(|v| v.as_str()).map(str::to_owned);
    s(&meta.dataset, "checksum")
        .map(|c| format!("dataset:{c}"))
        .or_else(|| s(&meta.training, "run"))
        .unwrap_or_else(|| "unversioned".into())
}

/// Every gain within the model's bounds, else INVALID_ARGUMENT `{field}.{gain}`.
fn check_gain_bounds(
    bounds: &GainBounds,
    g: &[f64; NUM_GAINS],
    field: &str,
) -> Result<(), ServerError> {
    for (k, v) in g.iter().enumerate() {
        let [lo, hi] = bounds.0[k];
        if !(lo..=hi).contains(v) {
            return Err(ServerError::invalid(
                format!("{field}.{}", GAIN_NAMES[k]),
                format!("{v} is outside the model's bounds [{lo}, {hi}]"),
            ));
        }
    }
    Ok(())
}

/// The vehicle's airframe (`None`: the default) inside the airframes the model serves, else
/// INVALID_ARGUMENT `{field}.{parameter}`.
fn check_airframe(
    info: &AirframeInfo,
    airframe: Option<&Airframe>,
    field: &str,
) -> Result<(), ServerError> {
    info.check(airframe).map_err(|e| {
        let e = e.under(field);
        ServerError::invalid(
            e.field,
            if info.presets.len() == 1 {
                format!("{} (the model serves the {} only)", e.msg, info.presets[0])
            } else {
                e.msg
            },
        )
    })
}

/// The FLOPs per row of each network.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Flops {
    /// (F̂_s, F̂).
    per_row: (f64, f64),
    /// π.
    proposal: f64,
    /// One row on an ensemble member other than F̂ (their mean; 0 without an ensemble).
    ensemble: f64,
    /// One row on the horizon guard (0 without one).
    guard: f64,
}

/// Rows on each network for one vehicle (`warm`: it sends its current gains) at budget `b`
/// with `heads` proposals, `members` ensemble members (F̂ included) and, when `guarded`, a
/// horizon guard (it scores the rows of Full and Proposal searches on F̂).
fn rows_of(b: &SearchBudget, warm: bool, heads: usize, members: usize, guarded: bool) -> Rows {
    let (screen, mut full) = b.rows_per_vehicle(warm, heads);
    let guard = if guarded && guards(b.mode) { full } else { 0 };
    let mut ensemble = 0;
    if b.selection == Selection::Pessimistic {
        let n = taco_tuner::select::pessimistic_rows(warm);
        full += n;
        ensemble = n * members.saturating_sub(1);
    }
    Rows {
        screen,
        full,
        proposal: usize::from(b.mode == SearchMode::Proposal),
        ensemble,
        guard,
    }
}

/// Whether a horizon guard scores the searches of `mode` (the rounds on F̂ of Full and
/// Proposal; a cascade's rounds run on its screen).
fn guards(mode: SearchMode) -> bool {
    matches!(mode, SearchMode::Full | SearchMode::Proposal)
}

impl Flops {
    fn mflops(&self, r: &Rows) -> f64 {
        (r.screen as f64 * self.per_row.0
            + r.full as f64 * self.per_row.1
            + r.proposal as f64 * self.proposal
            + r.ensemble as f64 * self.ensemble
            + r.guard as f64 * self.guard)
            / 1e6
    }
}

/// A screening model must take the same inputs, give the same outputs and share the bounds.
fn check_screen(full: &Predictor, screen: &Predictor) -> Result<(), ServerError> {
    check_like(full, screen, "screening model")
}

/// `other` (a screening model or an ensemble member, `what`) takes the same inputs, gives the
/// same outputs and shares the bounds of `full`.
fn check_like(full: &Predictor, other: &Predictor, what: &str) -> Result<(), ServerError> {
    let (f, s) = (full.metadata(), other.metadata());
    let bad = |field: &str| {
        Err(ServerError::Internal(format!(
            "{what} {}: its {field} differs from the model's",
            other.json_path().display()
        )))
    };
    if s.input_layout != f.input_layout {
        return bad("input_layout");
    }
    if s.output_names != f.output_names {
        return bad("output_names");
    }
    if s.gain_bounds != f.gain_bounds {
        return bad("gain_bounds");
    }
    Ok(())
}

/// A vehicle's answer in the service's terms.
fn gain_choice(id: &str, c: Selected) -> GainChoice {
    let Selected {
        gains,
        predicted,
        cost,
        selection,
        answer,
        ensemble,
        guard_cost,
    } = c;
    GainChoice {
        vehicle_id: id.to_owned(),
        gains: Gains::from_array(gains),
        predicted,
        cost,
        selection,
        answer,
        ensemble,
        guard_cost,
    }
}

fn search_error(e: SearchError<ModelError>) -> ServerError {
    match e {
        SearchError::InvalidArgument(FieldError { field, msg }) => match field.as_str() {
            "budget" => ServerError::invalid(field, msg),
            "uniform_samples" | "perturbations" | "iterations" | "perturbation_std" | "mode"
            | "selection" => ServerError::invalid(format!("budget.{field}"), msg),
            "confirm" => ServerError::invalid("budget.confirm_candidates", msg),
            f if f.starts_with("vehicles[") => ServerError::invalid(field, msg),
            _ => ServerError::Internal(format!("search: `{field}`: {msg}")),
        },
        SearchError::Predictor(e) => ServerError::Model(e),
    }
}

impl Engine {
    /// Loads the model at `path` with `threads` ONNX intra-op threads.
    pub fn load(
        path: impl AsRef<Path>,
        threads: usize,
        config: EngineConfig,
    ) -> Result<Self, ServerError> {
        let predictor = Predictor::load_with(
            path,
            PredictorConfig {
                intra_threads: threads,
                ..PredictorConfig::default()
            },
        )?;
        Self::new(predictor, config)
    }

    pub fn new(predictor: Predictor, config: EngineConfig) -> Result<Self, ServerError> {
        config.limits.validate()?;
        let gradient = if predictor.has_gradient() && predictor.kind() == ModelKind::Full {
            Some(GradModel::new(predictor.cost_gradient()?))
        } else {
            None
        };
        let screen = match predictor
            .metadata()
            .screen_model_path(predictor.json_path())
        {
            Some(path) => {
                let s = Predictor::load_with(&path, predictor.config().clone())?;
                check_screen(&predictor, &s)?;
                Some(s)
            }
            None => None,
        };
        let proposer = match predictor
            .metadata()
            .proposal_model_path(predictor.json_path())
        {
            Some(path) => Some(Proposer::load_for(&path, &predictor, predictor.config())?),
            None => None,
        };
        let mut ensemble = Vec::new();
        for path in predictor.metadata().ensemble_paths(predictor.json_path()) {
            let m = Predictor::load_with(&path, predictor.config().clone())?;
            check_like(&predictor, &m, "ensemble member")?;
            ensemble.push(m);
        }
        let meta = predictor.metadata();
        let guard = match meta
            .guard
            .as_ref()
            .zip(meta.guard_path(predictor.json_path()))
        {
            Some((spec, path)) => {
                let weight = config.guard_weight.unwrap_or(spec.weight);
                if !(weight.is_finite() && weight >= 0.0) {
                    return Err(ServerError::invalid(
                        "config.guard_weight",
                        format!("must be finite and >= 0, got {weight}"),
                    ));
                }
                if weight > 0.0 {
                    let g = Predictor::load_as(&path, predictor.config().clone(), Role::Guard)?;
                    check_like(&predictor, &g, "guard")?;
                    Some((g, weight, spec.description.clone()))
                } else {
                    None
                }
            }
            None => None,
        };
        let guard_flops = guard
            .as_ref()
            .map_or(0.0, |(g, _, _)| g.metadata().flops_per_row().unwrap_or(0.0));
        let guard_info = guard.as_ref().map(|(g, weight, description)| GuardInfo {
            model: g
                .json_path()
                .file_name()
                .map_or_else(String::new, |f| f.to_string_lossy().into_owned()),
            weight: *weight,
            horizon_steps: g.metadata().horizon_steps,
            description: description.clone(),
        });
        let guard = guard.map(|(g, w, _)| (ModelPredictor::new(g), w));
        let (kappa, ensemble_desc) = match &predictor.metadata().ensemble {
            Some(e) => (
                e.kappa,
                format!(
                    "{} + {}{}",
                    predictor
                        .json_path()
                        .file_name()
                        .map_or_else(String::new, |f| f.to_string_lossy().into_owned()),
                    e.members.join(" + "),
                    if e.description.is_empty() {
                        String::new()
                    } else {
                        format!(" ({})", e.description)
                    }
                ),
            ),
            None => (0.0, String::new()),
        };
        let ensemble_flops = if ensemble.is_empty() {
            0.0
        } else {
            ensemble
                .iter()
                .map(|m| m.metadata().flops_per_row().unwrap_or(0.0))
                .sum::<f64>()
                / ensemble.len() as f64
        };
        let ensemble: Vec<ModelPredictor> = ensemble.into_iter().map(ModelPredictor::new).collect();
        let heads = proposer.as_ref().map_or(0, Proposer::heads);
        let proposal_flops = proposer
            .as_ref()
            .map_or(0.0, |p| p.metadata().flops_per_row);
        let proposal_name = proposer.as_ref().map(|p| {
            format!(
                "{} ({} heads, trained through {})",
                p.json_path()
                    .file_name()
                    .map_or_else(String::new, |f| f.to_string_lossy().into_owned()),
                p.heads(),
                p.metadata().predictor.onnx
            )
        });
        // The Proposal mode's budget for this model: its proposal's own `search_budget` (chosen
        // with that proposal on validation flights, issue 16), else the mode's.
        let proposal_budget = proposer
            .as_ref()
            .map_or(SearchBudget::PROPOSAL, |p| p.metadata().budget());
        let proposer = proposer.map(ModelProposer::new);
        let flops = |p: &Predictor| p.metadata().flops_per_row().unwrap_or(0.0);
        let flops_per_row = (screen.as_ref().map_or(0.0, flops), flops(&predictor));
        let screen_name = screen.as_ref().map(|s| {
            format!(
                "{} ({})",
                s.json_path()
                    .file_name()
                    .map_or_else(String::new, |f| f.to_string_lossy().into_owned()),
                model_version(s.metadata())
            )
        });
        let screen = screen.map(ModelPredictor::new);
        let predictor = ModelPredictor::new(predictor);
        let kind = predictor.context_kind();
        if predictor.input_dim() != NUM_GAINS + kind.len() {
            return Err(ServerError::Internal(format!(
                "model input width {} is not {NUM_GAINS} gains + {} context values",
                predictor.input_dim(),
                kind.len()
            )));
        }
        let mode = config.default_budget.mode.unwrap_or(if proposer.is_some() {
            SearchMode::Proposal
        } else {
            SearchMode::Full
        });
        let mode_default = move |m| mode_budget(proposal_budget, m);
        let default_budget = config
            .default_budget
            .resolve_with(&mode_default(mode), mode_default);
        let config_error = |FieldError { field, msg }| {
            if field == "budget" {
                ServerError::invalid("config.default_budget", msg)
            } else {
                ServerError::invalid(format!("config.default_budget.{field}"), msg)
            }
        };
        default_budget.validate().map_err(config_error)?;
        if mode == SearchMode::Cascade && screen.is_none() {
            return Err(config_error(FieldError::new(
                "mode",
                "cascade needs a screening model (screen_model in the model metadata)",
            )));
        }
        if mode == SearchMode::Proposal && proposer.is_none() {
            return Err(config_error(FieldError::new(
                "mode",
                "proposal needs a proposal model (proposal_model in the model metadata)",
            )));
        }
        if default_budget.selection == Selection::Pessimistic && ensemble.is_empty() {
            return Err(config_error(FieldError::new(
                "selection",
                "pessimistic needs an ensemble (ensemble in the model metadata)",
            )));
        }
        let bounds = predictor.gain_bounds();
        let default_weights = predictor.default_weights();
        let meta = predictor.metadata();
        let flops = Flops {
            per_row: flops_per_row,
            proposal: proposal_flops,
            ensemble: ensemble_flops,
            guard: guard_flops,
        };
        let members = 1 + ensemble.len();
        let guarded = guard.is_some();
        let mflops = |b: &SearchBudget| flops.mflops(&rows_of(b, true, heads, members, guarded));
        let budget_of = |m: SearchMode| {
            if m == mode {
                default_budget
            } else {
                SearchBudget {
                    selection: default_budget.selection,
                    ..mode_default(m)
                }
            }
        };
        let mut search_modes = vec![SearchModeInfo {
            mode: SearchMode::Full,
            description: "every candidate on the predictor F̂ (the paper's random search, §IV-B)"
                .into(),
            default_budget: budget_of(SearchMode::Full),
            mflops_per_vehicle: mflops(&budget_of(SearchMode::Full)),
            screen_model: String::new(),
            proposal_model: String::new(),
        }];
        if let Some(name) = screen_name {
            search_modes.push(SearchModeInfo {
                mode: SearchMode::Cascade,
                description: "candidates ranked on a screening model distilled from F̂; the \
                              confirm_candidates best, the current gains and the nominal gains \
                              re-evaluated on F̂, which picks; warm start around current_gains"
                    .into(),
                default_budget: budget_of(SearchMode::Cascade),
                mflops_per_vehicle: mflops(&budget_of(SearchMode::Cascade)),
                screen_model: name,
                proposal_model: String::new(),
            });
        }
        if let Some(name) = proposal_name {
            search_modes.push(SearchModeInfo {
                mode: SearchMode::Proposal,
                description: "a learned proposal π(o, τ̄, w) trained through F̂ gives K \
                              candidates; they, the current gains and the nominal gains are \
                              evaluated on F̂, then perturbations of the best (a local search \
                              on F̂)"
                    .into(),
                default_budget: budget_of(SearchMode::Proposal),
                mflops_per_vehicle: mflops(&budget_of(SearchMode::Proposal)),
                screen_model: String::new(),
                proposal_model: name,
            });
        }
        let mut selection_rules = vec![SelectionInfo {
            rule: Selection::Argmin,
            description: "the search's minimum of F̂'s predicted cost (the paper's rule)".into(),
            ensemble_members: 1,
            kappa: 0.0,
            ensemble: String::new(),
        }];
        if !ensemble.is_empty() {
            selection_rules.push(SelectionInfo {
                rule: Selection::Pessimistic,
                description: "the search's answer, the current gains (when sent) and the \
                              nominal gains scored on every ensemble member; the lowest mean + \
                              κ·std of the members' J answers (a safe candidate wins where the \
                              members disagree on the search's answer)"
                    .into(),
                ensemble_members: 1 + ensemble.len(),
                kappa,
                ensemble: ensemble_desc,
            });
        }
        let info = ModelInfo {
            name: meta.name.clone(),
            version: model_version(meta),
            input_layout: meta.input_layout.clone(),
            output_names: meta.output_names.clone(),
            output_units: meta.output_units.clone(),
            gain_bounds: bounds,
            default_weights,
            horizon_steps: meta.horizon_steps,
            dt_s: meta.dt_s,
            lookahead_points: meta.lookahead_points,
            lookahead_dt_s: meta.lookahead_dt_s,
            default_budget,
            limits: config.limits,
            supports_adaptation: gradient.is_some(),
            search_modes,
            selection_rules,
            airframes: AirframeInfo::new(meta.airframe_box()),
            guard: guard_info,
        };
        Ok(Self {
            predictor,
            screen,
            proposer,
            flops,
            ensemble,
            rule: PessimisticRule { kappa },
            guard,
            gradient,
            kind,
            bounds,
            default_weights,
            default_budget,
            proposal_budget,
            config,
            info,
        })
    }

    pub fn info(&self) -> &ModelInfo {
        &self.info
    }

    /// FLOPs per row of (the screening model, the model); 0 where unrecorded.
    pub fn flops_per_row(&self) -> (f64, f64) {
        self.flops.per_row
    }

    /// Rows per vehicle that sends its current gains on (F̂_s, F̂) at budget `b`.
    pub fn rows_per_vehicle(&self, b: &SearchBudget) -> (usize, usize) {
        b.rows_per_vehicle(true, self.heads())
    }

    /// MFLOPs per vehicle that sends its current gains at budget `b` (every network).
    pub fn mflops_per_vehicle(&self, b: &SearchBudget) -> f64 {
        self.flops.mflops(&rows_of(
            b,
            true,
            self.heads(),
            1 + self.ensemble.len(),
            self.guard.is_some(),
        ))
    }

    pub fn limits(&self) -> &Limits {
        &self.config.limits
    }

    pub fn context_kind(&self) -> ModelKind {
        self.kind
    }

    fn context(&self, q: &VehicleQuery) -> Vec<f32> {
        q.context(self.kind)
    }

    /// Validates an OptimizeGains request and builds its search queries (vehicle `i` draws
    /// from the RNG stream (seed, i); without a seed, [`EngineConfig::default_seed`]), without
    /// touching the predictor.
    pub fn prepare_optimize(&self, req: OptimizeRequest) -> Result<PreparedOptimize, ServerError> {
        let OptimizeRequest {
            vehicles,
            budget,
            seed,
        } = req;
        let limits = self.config.limits;
        limits.check_vehicles(vehicles.len())?;
        let cfg = budget.resolve_with(&self.default_budget, |m| {
            mode_budget(self.proposal_budget, m)
        });
        cfg.validate()
            .map_err(|e| search_error(SearchError::InvalidArgument(e)))?;
        if cfg.mode == SearchMode::Cascade && self.screen.is_none() {
            return Err(ServerError::invalid(
                "budget.mode",
                format!(
                    "the model `{}` has no screening model for the cascade mode (screen_model \
                     in its metadata); use SEARCH_MODE_FULL",
                    self.info.name
                ),
            ));
        }
        if cfg.mode == SearchMode::Proposal && self.proposer.is_none() {
            return Err(ServerError::invalid(
                "budget.mode",
                format!(
                    "the model `{}` has no proposal model for the proposal mode \
                     (proposal_model in its metadata); use SEARCH_MODE_FULL",
                    self.info.name
                ),
            ));
        }
        if cfg.selection == Selection::Pessimistic && self.ensemble.is_empty() {
            return Err(ServerError::invalid(
                "budget.selection",
                format!(
                    "the model `{}` has no ensemble for the pessimistic rule (ensemble in its \
                     metadata); use SELECTION_RULE_ARGMIN",
                    self.info.name
                ),
            ));
        }
        let heads = self.heads();
        // The largest round: the first one of a cascade (anchors + warm start + N) or of a
        // proposal search (anchors + K + N), or a refinement round (N + N_r).
        let per_round = match (cfg.mode, cfg.iterations) {
            (SearchMode::Cascade, _) => 2 + cfg.perturbations + cfg.uniform_samples,
            (SearchMode::Proposal, 0) => 2 + heads + cfg.uniform_samples,
            (SearchMode::Proposal, _) => (2 + heads).max(cfg.perturbations) + cfg.uniform_samples,
            (SearchMode::Full, 0) => cfg.uniform_samples,
            (SearchMode::Full, _) => cfg.uniform_samples + cfg.perturbations,
        };
        match vehicles.len().checked_mul(per_round) {
            Some(r) if r <= limits.max_round_rows => {}
            _ => {
                return Err(ServerError::invalid(
                    "budget",
                    format!(
                        "{} vehicles × {per_round} candidates per round exceed the server's \
                         limit of {} rows per round",
                        vehicles.len(),
                        limits.max_round_rows
                    ),
                ));
            }
        }
        let seed = seed.unwrap_or(self.config.default_seed);
        let round_rows = vehicles.len() * per_round;
        let members = 1 + self.ensemble.len();
        let guarded = self.guard.is_some();
        let mut rows = Rows::default();
        let queries = vehicles
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let current = v.current_gains.map(|g| g.to_array());
                if let Some(g) = &current {
                    check_gain_bounds(&self.bounds, g, &format!("vehicles[{i}].current_gains"))?;
                }
                check_airframe(
                    &self.info.airframes,
                    v.airframe.as_ref(),
                    &format!("vehicles[{i}].airframe"),
                )?;
                let r = rows_of(&cfg, current.is_some(), heads, members, guarded);
                rows = Rows {
                    screen: rows.screen + r.screen,
                    full: rows.full + r.full,
                    proposal: rows.proposal + r.proposal,
                    ensemble: rows.ensemble + r.ensemble,
                    guard: rows.guard + r.guard,
                };
                Ok(Query {
                    context: self.context(v),
                    weights: v.weights.unwrap_or(self.default_weights),
                    rng: RngStream::new(seed, i as u64),
                    current,
                })
            })
            .collect::<Result<Vec<_>, ServerError>>()?;
        Ok(PreparedOptimize {
            ids: vehicles.into_iter().map(|v| v.vehicle_id).collect(),
            queries,
            cfg,
            round_rows,
            rows,
        })
    }

    /// K, the proposal model's heads (0 without one).
    fn heads(&self) -> usize {
        self.proposer.as_ref().map_or(0, GainProposer::heads)
    }

    /// The search of `cfg`'s mode over `queries`, then `cfg`'s selection rule. The stats count
    /// the selection's rows too (`rows_evaluated` on F̂; the other members' rows are returned
    /// apart).
    fn run_search(
        &mut self,
        queries: &[Query],
        cfg: &SearchBudget,
    ) -> Result<(Vec<Selected>, taco_tuner::SearchStats, usize), SearchError<ModelError>> {
        let (choices, mut stats) = self.search_only(queries, cfg)?;
        match cfg.selection {
            Selection::Argmin => Ok((choices.iter().map(Selected::argmin).collect(), stats, 0)),
            Selection::Pessimistic => {
                let (selected, rows) = taco_tuner::select::pessimistic(
                    &mut self.predictor,
                    &mut self.ensemble,
                    &self.bounds,
                    queries,
                    &choices,
                    &self.rule,
                )?;
                stats.rows_evaluated += rows;
                stats.forward_passes += 1 + self.ensemble.len();
                Ok((selected, stats, rows * self.ensemble.len()))
            }
        }
    }

    /// The search of `cfg`'s mode over `queries`.
    fn search_only(
        &mut self,
        queries: &[Query],
        cfg: &SearchBudget,
    ) -> Result<(Vec<taco_tuner::Choice>, taco_tuner::SearchStats), SearchError<ModelError>> {
        let missing = |what: &str| {
            Err(SearchError::InvalidArgument(FieldError::new(
                "mode",
                format!("the model has no {what} model"),
            )))
        };
        let guard = self.guard.as_mut().map(|(predictor, weight)| Guard {
            predictor,
            weight: *weight,
        });
        match cfg.mode {
            SearchMode::Full => {
                taco_tuner::search_guarded(&mut self.predictor, guard, &self.bounds, queries, cfg)
            }
            SearchMode::Cascade => match self.screen.as_mut() {
                Some(screen) => taco_tuner::cascade_search(
                    screen,
                    &mut self.predictor,
                    &self.bounds,
                    queries,
                    cfg,
                ),
                None => missing("screening"),
            },
            SearchMode::Proposal => match self.proposer.as_mut() {
                Some(pi) => taco_tuner::proposal_search_guarded(
                    pi,
                    &mut self.predictor,
                    guard,
                    &self.bounds,
                    queries,
                    cfg,
                ),
                None => missing("proposal"),
            },
        }
    }

    /// The work counters of `rows`.
    fn work(&self, compute: Duration, passes: usize, rows: Rows, shared: usize) -> Work {
        Work {
            compute,
            forward_passes: passes,
            rows_evaluated: rows.full,
            screen_rows_evaluated: rows.screen,
            proposal_rows_evaluated: rows.proposal,
            ensemble_rows_evaluated: rows.ensemble,
            guard_rows_evaluated: rows.guard,
            predictor_mflops: self.flops.mflops(&rows),
            coalesced_requests: shared,
        }
    }

    /// Chooses gains for every vehicle by batched random search.
    pub fn optimize(&mut self, req: OptimizeRequest) -> Result<OptimizeOutcome, ServerError> {
        let prepared = self.prepare_optimize(req)?;
        self.optimize_batch(vec![prepared])
            .pop()
            .unwrap_or_else(|| Err(ServerError::Internal("no outcome".into())))
    }

    /// Runs prepared requests, coalescing those with the same budget into shared forward
    /// passes (at most `max_round_rows` candidate rows per round and group). Results are in
    /// input order and identical to running each request alone (per-vehicle RNG streams).
    pub fn optimize_batch(
        &mut self,
        reqs: Vec<PreparedOptimize>,
    ) -> Vec<Result<OptimizeOutcome, ServerError>> {
        let mut out: Vec<Option<Result<OptimizeOutcome, ServerError>>> =
            (0..reqs.len()).map(|_| None).collect();
        // Groups of request indices with equal budgets, each within the round-row limit.
        let mut groups: Vec<(SearchBudget, usize, Vec<usize>)> = Vec::new();
        for (i, r) in reqs.iter().enumerate() {
            let max = self.config.limits.max_round_rows;
            match groups
                .iter_mut()
                .find(|(cfg, rows, _)| *cfg == r.cfg && rows + r.round_rows <= max)
            {
                Some((_, rows, members)) => {
                    *rows += r.round_rows;
                    members.push(i);
                }
                None => groups.push((r.cfg, r.round_rows, vec![i])),
            }
        }
        for (cfg, _, members) in groups {
            let start = Instant::now();
            let queries: Vec<Query> = members
                .iter()
                .flat_map(|&i| reqs[i].queries.iter().cloned())
                .collect();
            match self.run_search(&queries, &cfg) {
                Ok((choices, stats, _)) if choices.len() == queries.len() => {
                    let compute = start.elapsed();
                    let mut choices = choices.into_iter();
                    for &i in &members {
                        let r = &reqs[i];
                        let mine: Vec<GainChoice> = r
                            .ids
                            .iter()
                            .zip(choices.by_ref())
                            .map(|(id, c)| gain_choice(id, c))
                            .collect();
                        out[i] = Some(Ok(OptimizeOutcome {
                            work: self.work(compute, stats.forward_passes, r.rows, members.len()),
                            choices: mine,
                        }));
                    }
                }
                Ok((choices, _, _)) => {
                    let msg = format!(
                        "search returned {} choices for {} vehicles",
                        choices.len(),
                        queries.len()
                    );
                    for &i in &members {
                        out[i] = Some(Err(ServerError::Internal(msg.clone())));
                    }
                }
                Err(e) if members.len() == 1 => out[members[0]] = Some(Err(search_error(e))),
                // A shared search failed: rerun the members alone so that each error names
                // its own request's fields.
                Err(_) => {
                    for &i in &members {
                        out[i] = Some(self.search_alone(&reqs[i]));
                    }
                }
            }
        }
        out.into_iter()
            .map(|o| o.unwrap_or_else(|| Err(ServerError::Internal("request not run".into()))))
            .collect()
    }

    fn search_alone(&mut self, r: &PreparedOptimize) -> Result<OptimizeOutcome, ServerError> {
        let start = Instant::now();
        let (choices, stats, ensemble_rows) =
            self.run_search(&r.queries, &r.cfg).map_err(search_error)?;
        if choices.len() != r.ids.len() {
            return Err(ServerError::Internal(format!(
                "search returned {} choices for {} vehicles",
                choices.len(),
                r.ids.len()
            )));
        }
        Ok(OptimizeOutcome {
            choices: r
                .ids
                .iter()
                .zip(choices)
                .map(|(id, c)| gain_choice(id, c))
                .collect(),
            work: self.work(
                start.elapsed(),
                stats.forward_passes,
                Rows {
                    screen: stats.screen_rows_evaluated,
                    full: stats.rows_evaluated,
                    proposal: stats.proposal_rows_evaluated,
                    ensemble: ensemble_rows,
                    guard: stats.guard_rows_evaluated,
                },
                1,
            ),
        })
    }

    /// Reshapes a trajectory by projected gradient steps on the predicted cost
    /// ([`taco_tuner::adapt`]); optionally re-picks the gains on the result.
    pub fn adapt(&mut self, req: AdaptRequest) -> Result<AdaptOutcome, ServerError> {
        let start = Instant::now();
        let AdaptRequest {
            trajectory,
            obs,
            start_time_s,
            gains,
            weights,
            config,
            optimize_gains,
            budget,
            seed,
        } = req;
        let Some(gradient) = self.gradient.as_mut() else {
            return Err(ServerError::FailedPrecondition(format!(
                "AdaptTrajectory needs a Full model with a gradient graph (grad_onnx); the \
                 loaded model `{}` has none",
                self.info.name
            )));
        };
        let pieces = trajectory.num_segments();
        if pieces > self.config.limits.max_trajectory_pieces {
            return Err(ServerError::invalid(
                "trajectory.pieces",
                format!(
                    "{pieces} pieces exceed the server's limit of {}",
                    self.config.limits.max_trajectory_pieces
                ),
            ));
        }
        let g = gains.to_array();
        check_gain_bounds(&self.bounds, &g, "gains")?;
        let weights = weights.unwrap_or(self.default_weights);
        let problem = AdaptProblem {
            trajectory,
            obs,
            start_time_s,
            gains: g,
            weights,
        };
        let adapted =
            taco_tuner::adapt::adapt(gradient, &problem, &config).map_err(|e| match e {
                AdaptError::InvalidArgument(e) => ServerError::InvalidArgument(e),
                AdaptError::Gradient(e) => ServerError::Model(e),
                AdaptError::Internal(msg) => ServerError::Internal(format!("adaptation: {msg}")),
            })?;
        let steps = adapted.cost_per_step.len() + 1;
        // adapt() has checked that the state has a position.
        let pos = obs.pos_world_m.ok_or_else(|| {
            ServerError::invalid("state.position_world_m", "required for adaptation")
        })?;
        let query = VehicleQuery {
            vehicle_id: String::new(),
            obs,
            lookahead: query_lookahead(&adapted.trajectory, start_time_s, pos),
            weights: Some(weights),
            current_gains: Some(gains),
            airframe: None,
        };
        let (choice, mut work) = if optimize_gains {
            let out = self.optimize(OptimizeRequest {
                vehicles: vec![query],
                budget,
                seed,
            })?;
            let choice = out.choices.into_iter().next().ok_or_else(|| {
                ServerError::Internal("the gain search returned no choice".into())
            })?;
            (choice, out.work)
        } else {
            let out = self.predict(vec![PredictionRow { gains, query }])?;
            let predicted = out.measures[0];
            (
                GainChoice::given(
                    String::new(),
                    gains,
                    predicted,
                    taco_core::cost(&weights, &predicted),
                ),
                out.work,
            )
        };
        work.forward_passes += steps;
        work.rows_evaluated += steps * adapted.evaluation_points;
        // The gradient graph costs about three forward passes per row (forward + backward).
        work.predictor_mflops +=
            3.0 * (steps * adapted.evaluation_points) as f64 * self.flops.per_row.1 / 1e6;
        work.compute = start.elapsed();
        work.coalesced_requests = 1;
        Ok(AdaptOutcome {
            adapted,
            gains: choice,
            work,
        })
    }

    /// Time of one forward pass of `rows` rows (best of `reps`), for throughput benchmarks.
    pub fn time_forward(&mut self, rows: usize, reps: usize) -> Result<Duration, ServerError> {
        let d = self.predictor.input_dim();
        let mut x = vec![0.1f32; rows * d];
        // Gains inside their bounds so the rows are ones the search would send.
        for r in 0..rows {
            for k in 0..NUM_GAINS {
                let [lo, hi] = self.bounds.0[k];
                x[r * d + k] = (0.5 * (lo + hi)) as f32;
            }
        }
        let mut best = Duration::MAX;
        for _ in 0..reps.max(1) {
            let t = Instant::now();
            self.predictor.predict(&x, rows)?;
            best = best.min(t.elapsed());
        }
        Ok(best)
    }

    /// Evaluates the predictor on the given rows; gains must lie within the model's bounds.
    pub fn predict(&mut self, rows: Vec<PredictionRow>) -> Result<PredictOutcome, ServerError> {
        let start = Instant::now();
        self.config.limits.check_rows(rows.len())?;
        let d = self.predictor.input_dim();
        let mut x = Vec::with_capacity(rows.len() * d);
        for (i, row) in rows.iter().enumerate() {
            let g = row.gains.to_array();
            check_gain_bounds(&self.bounds, &g, &format!("rows[{i}].gains"))?;
            check_airframe(
                &self.info.airframes,
                row.query.airframe.as_ref(),
                &format!("rows[{i}].airframe"),
            )?;
            x.extend(g.map(|v| v as f32));
            x.extend(self.context(&row.query));
        }
        let measures = self.predictor.predict(&x, rows.len())?;
        if measures.len() != rows.len() {
            return Err(ServerError::Internal(format!(
                "predictor returned {} rows for {}",
                measures.len(),
                rows.len()
            )));
        }
        Ok(PredictOutcome {
            measures,
            work: self.work(
                start.elapsed(),
                self.predictor.passes_for(rows.len()),
                Rows {
                    full: rows.len(),
                    ..Rows::default()
                },
                1,
            ),
        })
    }
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use taco_core::{BudgetRequest, LOOKAHEAD_POINTS, Observation, cost};
    use taco_tuner::adapt::AdaptConfig;
    use taco_tuner::select::nominal_in;

    use super::*;

    fn fixture(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../models/taco-model/tests/fixtures")
            .join(name)
    }

    fn engine(name: &str, config: EngineConfig) -> Engine {
        Engine::load(fixture(name), 1, config).unwrap_or_else(|e| {
            panic!(
                "loading the fixture model {name} failed: {e} (run the tests with \
                 scripts/test, which sets ORT_DYLIB_PATH)"
            )
        })
    }

    /// An engine of the fixture `name` whose server default budget is `default_budget`.
    fn engine_with(name: &str, default_budget: BudgetRequest) -> Engine {
        engine(
            name,
            EngineConfig {
                default_budget,
                ..EngineConfig::default()
            },
        )
    }

    fn small() -> EngineConfig {
        EngineConfig {
            default_budget: BudgetRequest::exactly(SearchBudget {
                uniform_samples: 32,
                perturbations: 16,
                iterations: 2,
                perturbation_std: 0.05,
                ..SearchBudget::default()
            }),
            ..EngineConfig::default()
        }
    }

    fn query(id: &str, offset: f64) -> VehicleQuery {
        VehicleQuery {
            vehicle_id: id.into(),
            obs: Observation {
                vel_world_m_s: [0.1, 0.0, 0.0],
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                omega_body_rad_s: [0.0; 3],
                pos_world_m: None,
            },
            lookahead: std::array::from_fn(|k| [offset + 0.05 * k as f64, 0.0, 0.0]),
            weights: None,
            current_gains: None,
            airframe: None,
        }
    }

    fn request(vehicles: Vec<VehicleQuery>, seed: Option<u64>) -> OptimizeRequest {
        OptimizeRequest {
            vehicles,
            budget: BudgetRequest::default(),
            seed,
        }
    }

    #[test]
    fn optimize_is_bounded_deterministic_and_consistent() {
        let mut e = engine("tiny_full.json", small());
        assert_eq!(e.context_kind(), ModelKind::Full);
        let mut w = [0.0; NUM_MEASURES];
        w[0] = 2.0;
        w[7] = 1.0;
        let mut q2 = query("b", 0.5);
        q2.weights = Some(w);
        let req = request(vec![query("a", 0.0), q2], Some(7));
        let out = e.optimize(req.clone()).unwrap();
        assert_eq!(out.work.forward_passes, 3);
        assert_eq!(out.work.rows_evaluated, 2 * (32 + 2 * 48));
        let ids: Vec<_> = out.choices.iter().map(|c| c.vehicle_id.as_str()).collect();
        assert_eq!(ids, ["a", "b"]);
        for (c, weights) in out.choices.iter().zip([e.info().default_weights, w]) {
            for (k, v) in c.gains.to_array().iter().enumerate() {
                let [lo, hi] = e.info().gain_bounds.0[k];
                assert!((lo..=hi).contains(v), "gain {k} = {v}");
            }
            assert!((c.cost - cost(&weights, &c.predicted)).abs() <= 1e-9 * c.cost.abs().max(1.0));
        }
        let again = e.optimize(req.clone()).unwrap();
        assert_eq!(again.choices, out.choices);
        let other = e
            .optimize(OptimizeRequest {
                seed: Some(8),
                ..req.clone()
            })
            .unwrap();
        assert_ne!(other.choices[0].gains, out.choices[0].gains);
        // Predicting the chosen gains reproduces the predicted measures.
        let p = e
            .predict(vec![PredictionRow {
                gains: out.choices[0].gains,
                query: query("", 0.0),
            }])
            .unwrap();
        for (a, b) in p.measures[0].iter().zip(&out.choices[0].predicted) {
            assert!((a - b).abs() <= 1e-4 * b.abs().max(1.0), "{a} vs {b}");
        }
    }

    #[test]
    fn a_model_with_a_screen_serves_both_modes() {
        // No `mode`: the model ships a proposal, so its default is the proposal search.
        let e = engine("tiny_cascade.json", EngineConfig::default());
        assert_eq!(e.info().default_budget, SearchBudget::PROPOSAL);
        let mut e = engine_with(
            "tiny_cascade.json",
            BudgetRequest {
                mode: Some(SearchMode::Cascade),
                ..BudgetRequest::default()
            },
        );
        let info = e.info().clone();
        assert_eq!(info.default_budget, SearchBudget::CASCADE);
        let modes: Vec<_> = info.search_modes.iter().map(|m| m.mode).collect();
        assert_eq!(
            modes,
            [SearchMode::Full, SearchMode::Cascade, SearchMode::Proposal]
        );
        assert!(
            info.search_modes[1]
                .screen_model
                .starts_with("tiny_full.json")
        );
        let mut warm = query("warm", 0.2);
        warm.current_gains = Some(Gains::from_array([
            9.0, 9.0, 12.0, 5.0, 5.0, 8.0, 450.0, 40.0,
        ]));
        let out = e
            .optimize(request(vec![query("cold", 0.0), warm.clone()], Some(3)))
            .unwrap();
        let (s0, f0) = SearchBudget::CASCADE.rows_per_vehicle(false, 0);
        let (s1, f1) = SearchBudget::CASCADE.rows_per_vehicle(true, 0);
        assert_eq!(out.work.screen_rows_evaluated, s0 + s1);
        assert_eq!(out.work.rows_evaluated, f0 + f1);
        // Never predicted worse than the current or the nominal gains (both re-evaluated).
        assert_not_worse_than_anchors(&mut e, &warm, out.choices[1].cost);
        // The same request in Full mode: the paper's search, its own default budget.
        let full = e
            .optimize(OptimizeRequest {
                budget: BudgetRequest {
                    mode: Some(SearchMode::Full),
                    ..BudgetRequest::default()
                },
                ..request(vec![query("cold", 0.0), warm.clone()], Some(3))
            })
            .unwrap();
        assert_eq!(full.work.screen_rows_evaluated, 0);
        assert_eq!(full.work.rows_evaluated, 2 * 1280);
        let tiny_flops = e.flops_per_row().1;
        assert!(
            (full.work.predictor_mflops - 2560.0 * tiny_flops / 1e6).abs() < 1e-9,
            "{}",
            full.work.predictor_mflops
        );
        // Current gains outside the bounds name the field.
        let mut bad = query("bad", 0.0);
        bad.current_gains = Some(Gains::from_array([
            9.0, 9.0, 12.0, 5.0, 5.0, 8.0, 1e4, 40.0,
        ]));
        assert_eq!(
            invalid_field(e.optimize(request(vec![query("ok", 0.0), bad], None))),
            "vehicles[1].current_gains.k_r"
        );
    }

    #[test]
    fn cascade_needs_a_screening_model() {
        let mut e = engine("tiny_full.json", EngineConfig::default());
        assert_eq!(e.info().default_budget, SearchBudget::default());
        assert_eq!(e.info().search_modes.len(), 1);
        let r = OptimizeRequest {
            budget: BudgetRequest {
                mode: Some(SearchMode::Cascade),
                ..BudgetRequest::default()
            },
            ..request(vec![query("a", 0.0)], None)
        };
        assert_eq!(invalid_field(e.optimize(r)), "budget.mode");
        let p = Predictor::load(fixture("tiny_full.json")).unwrap();
        let err = Engine::new(
            p,
            EngineConfig {
                default_budget: BudgetRequest {
                    mode: Some(SearchMode::Cascade),
                    ..BudgetRequest::default()
                },
                ..EngineConfig::default()
            },
        )
        .unwrap_err();
        assert_eq!(
            invalid_field(Err::<(), _>(err)),
            "config.default_budget.mode"
        );
    }

    /// `cost` is at most F̂'s cost of `q`'s current gains and of the nominal gains.
    fn assert_not_worse_than_anchors(e: &mut Engine, q: &VehicleQuery, cost_chosen: f64) {
        let weights = e.info().default_weights;
        for anchor in [q.current_gains.unwrap(), Gains::NOMINAL] {
            let p = e
                .predict(vec![PredictionRow {
                    gains: anchor,
                    query: q.clone(),
                }])
                .unwrap();
            let j = cost(&weights, &p.measures[0]);
            assert!(
                cost_chosen <= j + 1e-6 * j.abs().max(1.0),
                "{cost_chosen} > {j}"
            );
        }
    }

    #[test]
    fn a_model_with_a_proposal_serves_the_proposal_mode() {
        let mut e = engine_with(
            "tiny_cascade.json",
            BudgetRequest {
                mode: Some(SearchMode::Proposal),
                ..BudgetRequest::default()
            },
        );
        let info = e.info().clone();
        assert_eq!(info.default_budget, SearchBudget::PROPOSAL);
        let p = &info.search_modes[2];
        assert_eq!(p.mode, SearchMode::Proposal);
        assert!(p.proposal_model.starts_with("tiny_proposal.json"), "{p:?}");
        // 2 heads + current + nominal, then the refinement rounds; plus π's row.
        let (_, rows) = SearchBudget::PROPOSAL.rows_per_vehicle(true, 2);
        let (flops_screen, flops_full) = e.flops_per_row();
        assert_eq!(flops_screen, flops_full, "tiny_cascade screens on itself");
        let pi_flops = 2.0 * (81.0 * 16.0 + 16.0 * 16.0);
        assert!(
            (p.mflops_per_vehicle - (rows as f64 * flops_full + pi_flops) / 1e6).abs() < 1e-9,
            "{}",
            p.mflops_per_vehicle
        );
        let mut warm = query("warm", 0.2);
        warm.current_gains = Some(Gains::from_array([
            9.0, 9.0, 12.0, 5.0, 5.0, 8.0, 450.0, 40.0,
        ]));
        let out = e
            .optimize(request(vec![query("cold", 0.0), warm.clone()], Some(3)))
            .unwrap();
        assert_eq!(out.work.rows_evaluated, rows - 1 + rows);
        assert_eq!(out.work.proposal_rows_evaluated, 2);
        assert_eq!(out.work.screen_rows_evaluated, 0);
        // Never predicted worse than the current or the nominal gains.
        assert_not_worse_than_anchors(&mut e, &warm, out.choices[1].cost);
        // Coalesced with other requests: the same answers (per-vehicle RNG streams).
        let a = e
            .prepare_optimize(request(vec![query("cold", 0.0), warm.clone()], Some(3)))
            .unwrap();
        let b = e
            .prepare_optimize(request(vec![query("other", 0.4)], Some(8)))
            .unwrap();
        let both = e.optimize_batch(vec![b, a]);
        assert_eq!(both[1].as_ref().unwrap().choices, out.choices);
        // Engines without a proposal model refuse the mode, naming the field.
        let mut plain = engine("tiny_full.json", EngineConfig::default());
        let r = OptimizeRequest {
            budget: BudgetRequest {
                mode: Some(SearchMode::Proposal),
                ..BudgetRequest::default()
            },
            ..request(vec![query("a", 0.0)], None)
        };
        assert_eq!(invalid_field(plain.optimize(r)), "budget.mode");
    }

    #[test]
    fn a_model_with_a_guard_scores_every_search_row_on_it() {
        let mut e = engine("tiny_guarded.json", EngineConfig::default());
        let info = e.info().clone();
        let g = info.guard.clone().expect("tiny_guarded names a guard");
        assert_eq!(
            (g.model.as_str(), g.weight, g.horizon_steps),
            ("tiny_full_guard.json", 1.0, 200)
        );
        let mut warm = query("warm", 0.2);
        warm.current_gains = Some(Gains::from_array([
            9.0, 9.0, 12.0, 5.0, 5.0, 8.0, 450.0, 40.0,
        ]));
        let vehicles = vec![query("cold", 0.0), warm];
        let mut off = engine(
            "tiny_guarded.json",
            EngineConfig {
                guard_weight: Some(0.0),
                ..EngineConfig::default()
            },
        );
        assert_eq!(off.info().guard, None);
        let unguarded = engine("tiny_cascade.json", EngineConfig::default());
        assert_eq!(off.info().search_modes, unguarded.info().search_modes);
        for mode in [SearchMode::Proposal, SearchMode::Full, SearchMode::Cascade] {
            let r = OptimizeRequest {
                budget: BudgetRequest {
                    mode: Some(mode),
                    ..BudgetRequest::default()
                },
                ..request(vehicles.clone(), Some(5))
            };
            let on = e.optimize(r.clone()).unwrap();
            let plain = off.optimize(r).unwrap();
            assert_eq!(plain.work.guard_rows_evaluated, 0);
            assert!(plain.choices.iter().all(|c| c.guard_cost.is_none()));
            if mode == SearchMode::Cascade {
                // A cascade's rounds run on its screen: the guard does not take part.
                assert_eq!(on.work.guard_rows_evaluated, 0);
                assert_eq!(on.choices, plain.choices);
                continue;
            }
            assert_eq!(
                on.work.guard_rows_evaluated, on.work.rows_evaluated,
                "{mode}"
            );
            assert_eq!(on.work.rows_evaluated, plain.work.rows_evaluated);
            assert!(on.work.predictor_mflops > plain.work.predictor_mflops);
            for c in &on.choices {
                let j_g = c
                    .guard_cost
                    .expect("a guarded answer carries the guard's J");
                assert!(j_g.is_finite() && c.cost.is_finite(), "{c:?}");
            }
        }
        // The rows FLOPs of GetModelInfo count the guard too.
        let m = |e: &Engine, mode: SearchMode| {
            e.info()
                .search_modes
                .iter()
                .find(|i| i.mode == mode)
                .map(|i| i.mflops_per_vehicle)
                .unwrap()
        };
        assert!(m(&e, SearchMode::Proposal) > m(&off, SearchMode::Proposal));
        assert_eq!(m(&e, SearchMode::Cascade), m(&off, SearchMode::Cascade));
        let bad = Engine::load(
            fixture("tiny_guarded.json"),
            1,
            EngineConfig {
                guard_weight: Some(-1.0),
                ..EngineConfig::default()
            },
        );
        assert_eq!(invalid_field(bad), "config.guard_weight");
    }

    #[test]
    fn a_model_with_an_ensemble_serves_the_pessimistic_rule() {
        let pessimistic = BudgetRequest {
            mode: Some(SearchMode::Full),
            selection: Some(Selection::Pessimistic),
            ..BudgetRequest::default()
        };
        let mut e = engine_with("tiny_cascade.json", pessimistic);
        let info = e.info().clone();
        assert_eq!(info.default_budget.selection, Selection::Pessimistic);
        // Every mode's default budget carries the server's rule.
        assert!(
            info.search_modes
                .iter()
                .all(|m| m.default_budget.selection == Selection::Pessimistic)
        );
        let rules: Vec<_> = info.selection_rules.iter().map(|r| r.rule).collect();
        assert_eq!(rules, [Selection::Argmin, Selection::Pessimistic]);
        let p = &info.selection_rules[1];
        assert_eq!((p.ensemble_members, p.kappa), (2, 1.0));
        assert!(p.ensemble.contains("tiny_full_m1.json"), "{p:?}");
        let mut warm = query("warm", 0.2);
        warm.current_gains = Some(Gains::from_array([
            9.0, 9.0, 12.0, 5.0, 5.0, 8.0, 450.0, 40.0,
        ]));
        let vehicles = vec![query("cold", 0.0), warm.clone(), query("far", 1.5)];
        let out = e.optimize(request(vehicles.clone(), Some(3))).unwrap();
        // The search's rows, then 2 (cold) or 3 (warm) finalists on F̂ and on the member.
        let search = SearchBudget::default().candidates_per_vehicle();
        assert_eq!(out.work.rows_evaluated, 3 * search + 2 + 3 + 2);
        assert_eq!(out.work.ensemble_rows_evaluated, 2 + 3 + 2);
        let plain = e
            .optimize(OptimizeRequest {
                budget: BudgetRequest {
                    selection: Some(Selection::Argmin),
                    ..BudgetRequest::default()
                },
                ..request(vehicles.clone(), Some(3))
            })
            .unwrap();
        assert_eq!(plain.work.ensemble_rows_evaluated, 0);
        let mut members = engine("tiny_full_m1.json", EngineConfig::default());
        for ((c, a), v) in out.choices.iter().zip(&plain.choices).zip(&vehicles) {
            assert_eq!(c.selection, Selection::Pessimistic);
            assert_eq!(a.selection, Selection::Argmin);
            assert_eq!(a.answer, taco_core::Answer::Search);
            assert_eq!(a.ensemble, None);
            let expected = match c.answer {
                taco_core::Answer::Search => a.gains,
                taco_core::Answer::CurrentGains => v.current_gains.unwrap(),
                taco_core::Answer::NominalGains => Gains::from_array(nominal_in(&e.bounds)),
            };
            assert_eq!(c.gains, expected);
            // The reported prediction is F̂'s; the ensemble's mean is that of F̂ and the member.
            let on = |e: &mut Engine| {
                e.predict(vec![PredictionRow {
                    gains: c.gains,
                    query: v.clone(),
                }])
                .unwrap()
                .measures[0]
            };
            let (f, m) = (on(&mut e), on(&mut members));
            assert_eq!(c.predicted, f);
            let w = e.default_weights;
            let (jf, jm) = (cost(&w, &f), cost(&w, &m));
            let (mean, std) = c.ensemble.unwrap();
            assert!(
                (mean - 0.5 * (jf + jm)).abs() < 1e-9,
                "{mean} vs {jf}, {jm}"
            );
            assert!((std - 0.5 * (jf - jm).abs()).abs() < 1e-9);
        }
        // Deterministic, and coalescing does not change the answers.
        let again = e.optimize(request(vehicles.clone(), Some(3))).unwrap();
        assert_eq!(again.choices, out.choices);
        let a = e.prepare_optimize(request(vehicles, Some(3))).unwrap();
        let b = e
            .prepare_optimize(request(vec![query("other", 0.4)], Some(8)))
            .unwrap();
        let both = e.optimize_batch(vec![b, a]);
        assert_eq!(both[1].as_ref().unwrap().choices, out.choices);
        // Without an ensemble: the request is refused, and so is the server default.
        let mut plain = engine("tiny_full.json", EngineConfig::default());
        assert_eq!(plain.info().selection_rules.len(), 1);
        let r = OptimizeRequest {
            budget: pessimistic,
            ..request(vec![query("a", 0.0)], None)
        };
        assert_eq!(invalid_field(plain.optimize(r)), "budget.selection");
        let e = Engine::load(
            fixture("tiny_full.json"),
            1,
            EngineConfig {
                default_budget: pessimistic,
                ..EngineConfig::default()
            },
        )
        .unwrap_err();
        assert!(
            matches!(&e, ServerError::InvalidArgument(f) if f.field == "config.default_budget.selection"),
            "{e:?}"
        );
    }

    /// A proposal's own `search_budget` (issue 16: the multi-airframe π's 24 × 2) is its
    /// model's Proposal-mode default: the server's default when no mode is configured (the
    /// command line's fields still override it), the budget GetModelInfo lists for the mode,
    /// and what a request naming the proposal mode gets for its unset fields.
    #[test]
    fn a_proposal_names_its_own_search_budget() {
        let dir = std::env::temp_dir().join(format!(
            "taco-engine-proposal-budget-{}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        for f in std::fs::read_dir(fixture("")).unwrap() {
            let f = f.unwrap().path();
            if f.is_file() {
                std::fs::copy(&f, dir.join(f.file_name().unwrap())).unwrap();
            }
        }
        let path = dir.join("tiny_proposal.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        v["search_budget"] =
            serde_json::json!({"perturbations": 8, "iterations": 2, "perturbation_std": 0.2});
        std::fs::write(&path, v.to_string()).unwrap();
        let own = SearchBudget {
            perturbations: 8,
            iterations: 2,
            perturbation_std: 0.2,
            ..SearchBudget::PROPOSAL
        };
        let load = |default_budget| {
            Engine::load(
                dir.join("tiny_cascade.json"),
                1,
                EngineConfig {
                    default_budget,
                    ..EngineConfig::default()
                },
            )
            .unwrap()
        };
        assert_eq!(load(BudgetRequest::default()).info().default_budget, own);
        let one = BudgetRequest {
            iterations: Some(1),
            ..BudgetRequest::default()
        };
        assert_eq!(
            load(one).info().default_budget,
            SearchBudget {
                iterations: 1,
                ..own
            }
        );
        let full = load(BudgetRequest {
            mode: Some(SearchMode::Full),
            ..BudgetRequest::default()
        });
        assert_eq!(full.info().default_budget, SearchBudget::default());
        let listed = full
            .info()
            .search_modes
            .iter()
            .find(|m| m.mode == SearchMode::Proposal);
        assert_eq!(listed.map(|m| m.default_budget), Some(own));
        // A request naming the proposal mode, on this model and on the fixture without a
        // `search_budget` (the mode's constant).
        let proposal_budget_of = |e: &Engine| {
            e.prepare_optimize(OptimizeRequest {
                vehicles: vec![query("a", 0.0)],
                budget: BudgetRequest {
                    mode: Some(SearchMode::Proposal),
                    ..BudgetRequest::default()
                },
                seed: None,
            })
            .unwrap()
            .cfg
        };
        assert_eq!(proposal_budget_of(&full), own);
        let plain = engine_with(
            "tiny_cascade.json",
            BudgetRequest {
                mode: Some(SearchMode::Full),
                ..BudgetRequest::default()
            },
        );
        assert_eq!(proposal_budget_of(&plain), SearchBudget::PROPOSAL);
        // An invalid one is refused when the model loads, naming the field.
        v["search_budget"]["perturbation_std"] = serde_json::json!(0.0);
        std::fs::write(&path, v.to_string()).unwrap();
        let e = Engine::load(dir.join("tiny_cascade.json"), 1, EngineConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("search_budget.perturbation_std"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn budget_overrides_and_seed_default() {
        let mut e = engine("tiny_full.json", small());
        let out = e
            .optimize(OptimizeRequest {
                vehicles: vec![query("a", 0.0)],
                budget: BudgetRequest {
                    uniform_samples: Some(8),
                    perturbations: Some(4),
                    iterations: Some(1),
                    perturbation_std: None,
                    ..BudgetRequest::default()
                },
                seed: None,
            })
            .unwrap();
        assert_eq!(out.work.rows_evaluated, 8 + 12);
        assert_eq!(out.work.forward_passes, 2);
        let a = e.optimize(request(vec![query("a", 0.0)], None)).unwrap();
        let b = e.optimize(request(vec![query("a", 0.0)], Some(0))).unwrap();
        assert_eq!(a.choices, b.choices);
        // A server whose default seed is 7 answers a seedless request as seed 7, not 0.
        let mut seven = engine(
            "tiny_full.json",
            EngineConfig {
                default_seed: 7,
                ..small()
            },
        );
        let c = seven
            .optimize(request(vec![query("a", 0.0)], None))
            .unwrap();
        let d = e.optimize(request(vec![query("a", 0.0)], Some(7))).unwrap();
        assert_eq!(c.choices, d.choices);
        assert_ne!(c.choices[0].gains, a.choices[0].gains);
    }

    #[test]
    fn notraj_model() {
        let mut e = engine("tiny_notraj.json", small());
        assert_eq!(e.context_kind(), ModelKind::NoTraj);
        assert_eq!(e.info().name, "notraj");
        assert_eq!(e.info().input_layout.len(), 21);
        let out = e.optimize(request(vec![query("a", 0.2)], None)).unwrap();
        assert_eq!(out.choices.len(), 1);
    }

    /// A single-airframe model serves the Crazyflie 2.0 only; a multi-airframe model the
    /// airframes of its ranges, and its rows carry the vehicle's airframe (issue 16).
    #[test]
    fn models_serve_the_airframes_of_their_ranges() {
        use taco_core::airframe::{CRAZYFLIE, CRAZYFLIE_ROTORPY3, HUMMINGBIRD};
        let on = |a: Option<taco_core::Airframe>| VehicleQuery {
            airframe: a,
            ..query("a", 0.2)
        };
        let mut single = engine("tiny_full.json", small());
        assert_eq!(single.info().airframes.presets, ["crazyflie"]);
        single.optimize(request(vec![on(None)], None)).unwrap();
        single
            .optimize(request(vec![on(Some(CRAZYFLIE))], None))
            .unwrap();
        assert_eq!(
            invalid_field(single.optimize(request(vec![on(None), on(Some(HUMMINGBIRD))], None))),
            "vehicles[1].airframe.mass_kg"
        );
        let row = |a| PredictionRow {
            gains: Gains::NOMINAL,
            query: on(a),
        };
        assert_eq!(
            invalid_field(single.predict(vec![row(Some(CRAZYFLIE_ROTORPY3))])),
            "rows[0].airframe.tau_m_s"
        );

        let mut multi = engine("tiny_full_airframe.json", small());
        assert_eq!(multi.context_kind(), ModelKind::FullAirframe);
        assert_eq!(multi.info().airframes.presets, ["crazyflie", "hummingbird"]);
        let out = multi
            .predict(vec![
                row(None),
                row(Some(CRAZYFLIE)),
                row(Some(HUMMINGBIRD)),
            ])
            .unwrap();
        // No airframe is the Crazyflie; the Hummingbird's rows differ.
        assert_eq!(out.measures[0], out.measures[1]);
        assert_ne!(out.measures[0], out.measures[2]);
        let a = multi
            .optimize(request(vec![on(None), on(Some(HUMMINGBIRD))], Some(4)))
            .unwrap();
        assert_eq!(a.choices.len(), 2);
        let mut heavy = HUMMINGBIRD;
        heavy.mass_kg = 0.8;
        assert_eq!(
            invalid_field(multi.optimize(request(vec![on(Some(heavy))], None))),
            "vehicles[0].airframe.mass_kg"
        );
    }

    fn invalid_field(r: Result<impl std::fmt::Debug, ServerError>) -> String {
        match r {
            Err(ServerError::InvalidArgument(FieldError { field, .. })) => field,
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    /// Coalesced requests get exactly the answers they would get alone.
    #[test]
    fn coalescing_is_invisible() {
        let mut e = engine("tiny_full.json", small());
        let reqs = [
            request(vec![query("a", 0.0), query("b", 0.3)], Some(1)),
            request(vec![query("c", 0.1)], Some(2)),
            request(vec![query("a", 0.0)], Some(1)),
            OptimizeRequest {
                budget: BudgetRequest {
                    uniform_samples: Some(8),
                    ..BudgetRequest::default()
                },
                ..request(vec![query("d", 0.2)], None)
            },
        ];
        let alone: Vec<OptimizeOutcome> = reqs
            .iter()
            .map(|r| e.optimize(r.clone()).unwrap())
            .collect();
        let prepared = reqs
            .iter()
            .map(|r| e.prepare_optimize(r.clone()).unwrap())
            .collect();
        let together = e.optimize_batch(prepared);
        assert_eq!(together.len(), 4);
        for (a, t) in alone.iter().zip(&together) {
            let t = t.as_ref().unwrap();
            assert_eq!(a.choices, t.choices);
            assert_eq!(a.work.rows_evaluated, t.work.rows_evaluated);
        }
        // Same budget → one group of 3; the smaller budget runs apart.
        let coalesced: Vec<usize> = together
            .iter()
            .map(|t| t.as_ref().unwrap().work.coalesced_requests)
            .collect();
        assert_eq!(coalesced, [3, 3, 3, 1]);
        // The first vehicle of requests 0 and 2 (same seed, same query) agree.
        assert_eq!(alone[0].choices[0], alone[2].choices[0]);
    }

    fn adapt_request(optimize_gains: bool) -> AdaptRequest {
        let wps = [[0.0, 0.0, 1.0], [1.0, 0.5, 1.2], [2.0, -0.5, 1.0]];
        let ms = taco_sim::traj::MinSnap::with_avg_speed(&wps, 1.5).unwrap();
        AdaptRequest {
            trajectory: ms.into_polynomial(),
            obs: Observation {
                vel_world_m_s: [0.0; 3],
                quat_xyzw: [0.0, 0.0, 0.0, 1.0],
                omega_body_rad_s: [0.0; 3],
                pos_world_m: Some([0.0, 0.0, 1.0]),
            },
            start_time_s: 0.0,
            gains: Gains::NOMINAL,
            weights: None,
            config: AdaptConfig {
                steps: 5,
                ..AdaptConfig::default()
            },
            optimize_gains,
            budget: BudgetRequest::default(),
            seed: Some(3),
        }
    }

    #[test]
    fn adapt_keeps_constraints_and_needs_a_gradient() {
        let mut e = engine("tiny_full.json", small());
        assert!(e.info().supports_adaptation);
        let out = e.adapt(adapt_request(false)).unwrap();
        assert!(out.adapted.max_constraint_residual < 1e-9);
        assert!(out.adapted.final_cost <= out.adapted.initial_cost);
        assert_eq!(out.adapted.cost_per_step.len(), 5);
        assert_eq!(out.gains.gains, Gains::NOMINAL);
        let tuned = e.adapt(adapt_request(true)).unwrap();
        assert_eq!(tuned.adapted, out.adapted, "adaptation is deterministic");
        assert!(tuned.gains.cost <= out.gains.cost + 1e-9 || tuned.gains.gains != out.gains.gains);
        let mut bad = adapt_request(false);
        bad.gains.k_r = 1e6;
        assert_eq!(invalid_field(e.adapt(bad)), "gains.k_r");
        let mut nt = engine("tiny_notraj.json", small());
        assert!(!nt.info().supports_adaptation);
        assert!(matches!(
            nt.adapt(adapt_request(false)),
            Err(ServerError::FailedPrecondition(_))
        ));
    }

    #[test]
    fn refusals_name_the_field() {
        let mut e = engine(
            "tiny_full.json",
            EngineConfig {
                limits: Limits {
                    max_vehicles: 2,
                    max_rows: 3,
                    max_round_rows: 1000,
                    ..Limits::default()
                },
                ..small()
            },
        );
        assert_eq!(invalid_field(e.optimize(request(vec![], None))), "vehicles");
        assert_eq!(
            invalid_field(e.optimize(request(vec![query("a", 0.0); 3], None))),
            "vehicles"
        );
        let big = |b: BudgetRequest| OptimizeRequest {
            vehicles: vec![query("a", 0.0)],
            budget: b,
            seed: None,
        };
        assert_eq!(
            invalid_field(e.optimize(big(BudgetRequest {
                iterations: Some(1 << 20),
                ..Default::default()
            }))),
            "budget"
        );
        assert_eq!(
            invalid_field(e.optimize(big(BudgetRequest {
                uniform_samples: Some(2000),
                iterations: Some(0),
                ..Default::default()
            }))),
            "budget"
        );
        assert_eq!(
            invalid_field(e.optimize(big(BudgetRequest {
                perturbation_std: Some(1.5),
                ..Default::default()
            }))),
            "budget.perturbation_std"
        );
        let row = |g: Gains| PredictionRow {
            gains: g,
            query: query("", 0.0),
        };
        let ok = Gains::from_array([5.0, 5.0, 5.0, 3.0, 3.0, 3.0, 300.0, 40.0]);
        let mut bad = ok.to_array();
        bad[6] = 700.0;
        assert_eq!(invalid_field(e.predict(vec![])), "rows");
        assert_eq!(invalid_field(e.predict(vec![row(ok); 4])), "rows");
        assert_eq!(
            invalid_field(e.predict(vec![row(ok), row(ok), row(Gains::from_array(bad))])),
            "rows[2].gains.k_r"
        );
        assert_eq!(e.predict(vec![row(ok); 3]).unwrap().measures.len(), 3);
        assert_eq!(LOOKAHEAD_POINTS, 21);
    }

    #[test]
    fn bad_config_is_refused() {
        let p = Predictor::load(fixture("tiny_full.json")).unwrap();
        let err = Engine::new(
            p,
            EngineConfig {
                default_budget: BudgetRequest {
                    uniform_samples: Some(0),
                    ..BudgetRequest::default()
                },
                ..EngineConfig::default()
            },
        )
        .unwrap_err();
        assert_eq!(
            invalid_field(Err::<(), _>(err)),
            "config.default_budget.uniform_samples"
        );
        let err = Engine::load("/nonexistent/model.json", 1, EngineConfig::default()).unwrap_err();
        assert!(matches!(err, ServerError::Model(_)), "{err:?}");
        assert!(err.to_string().contains("/nonexistent/model.json"), "{err}");
    }

    #[test]
    fn large_batches_are_chunked() {
        let mut e = engine("tiny_full.json", small());
        let max = e.predictor.max_batch();
        let d = e.predictor.input_dim();
        let mut row = vec![0.0f32; d];
        row[..8].copy_from_slice(&[5.0, 5.0, 5.0, 3.0, 3.0, 3.0, 300.0, 40.0]);
        row[14] = 1.0;
        let rows = max + 3;
        let x: Vec<f32> = row.iter().copied().cycle().take(rows * d).collect();
        let c = e.predictor.predict(&x, rows).unwrap();
        assert_eq!(c.len(), rows);
        assert!((c[0][0] - c[rows - 1][0]).abs() <= 1e-5 * c[0][0].abs().max(1.0));
        assert_eq!(e.predictor.passes_for(rows), 2);
    }
}
