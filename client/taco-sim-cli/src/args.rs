//! Argument groups shared by several subcommands (flattened into their `Args`) and the value
//! parsers of the command line.

use anyhow::Result;
use taco_core::{BudgetRequest, Gains, SearchMode, Selection};
use taco_gain_loop::scheduler::SchedulerConfig;
use taco_sim::dynamics::{Integrator, Model};

/// Rigid-body integrator (the rotor lag is always integrated exactly).
#[derive(clap::Args, Clone, Copy)]
pub struct IntegratorArgs {
    #[arg(long, value_enum, default_value_t = IntegratorArg::Rk3)]
    pub integrator: IntegratorArg,
    /// Integrator substeps per 10 ms control period.
    #[arg(long, default_value_t = Model::DEFAULT_SUBSTEPS, value_parser = clap::value_parser!(u32).range(1..=64))]
    pub substeps: u32,
}

#[derive(clap::ValueEnum, Clone, Copy)]
pub enum IntegratorArg {
    Rk4,
    Rk3,
    Midpoint,
}

impl From<IntegratorArg> for Integrator {
    fn from(a: IntegratorArg) -> Self {
        match a {
            IntegratorArg::Rk4 => Integrator::Rk4,
            IntegratorArg::Rk3 => Integrator::Rk3,
            IntegratorArg::Midpoint => Integrator::Midpoint,
        }
    }
}

/// TLS and the bearer token, for a server started with --tls-cert/--tls-key and
/// --auth-token-file (see docs/deploy.md).
#[derive(clap::Args, Clone)]
pub struct SecurityArgs {
    /// PEM root certificate(s) the server's TLS certificate chains to; the --server URLs must
    /// then be https://.
    #[arg(long, env = "TACO_TLS_CA")]
    pub tls_ca: Option<std::path::PathBuf>,
    /// File whose first line is the server's bearer token (its --auth-token-file).
    #[arg(long, env = "TACO_TOKEN_FILE")]
    pub token_file: Option<std::path::PathBuf>,
}

impl SecurityArgs {
    pub fn security(&self) -> Result<taco_gain_loop::grpc::ClientSecurity> {
        Ok(taco_gain_loop::grpc::ClientSecurity::from_files(
            self.tls_ca.as_deref(),
            self.token_file.as_deref(),
        )?)
    }
}

/// The gain-scheduling loop's settings.
#[derive(clap::Args, Clone, Copy)]
pub struct LoopArgs {
    /// Seconds between gain requests.
    #[arg(long, default_value_t = 0.5)]
    pub replan_period_s: f64,
    /// Deadline of a request, ms (default: the replanning period).
    #[arg(long)]
    pub deadline_ms: Option<f64>,
    /// Consecutive misses after which a vehicle flies the nominal gains.
    #[arg(long, default_value_t = 2)]
    pub max_misses: u32,
    /// Longest backoff after an unreachable or overloaded server, s.
    #[arg(long, default_value_t = 4.0)]
    pub backoff_max_s: f64,
}

impl LoopArgs {
    /// The scheduler's settings (validated).
    pub fn config(&self) -> Result<SchedulerConfig> {
        let d = SchedulerConfig::default();
        let c = SchedulerConfig {
            replan_period_s: self.replan_period_s,
            deadline_s: self.deadline_ms.map_or(self.replan_period_s, |ms| ms / 1e3),
            max_misses: self.max_misses,
            backoff_initial_s: d.backoff_initial_s.min(self.backoff_max_s),
            backoff_max_s: self.backoff_max_s,
            nominal: Gains::NOMINAL,
        };
        c.validate()?;
        Ok(c)
    }
}

/// Search budget sent with each request (unset: the server's defaults).
#[derive(clap::Args, Clone, Copy)]
pub struct BudgetArgs {
    /// N: uniform samples per round.
    #[arg(long)]
    pub uniform_samples: Option<usize>,
    /// N_r: perturbations of the best per iteration.
    #[arg(long)]
    pub perturbations: Option<usize>,
    #[arg(long)]
    pub iterations: Option<usize>,
    /// Search mode: `full` (every candidate on the model), `cascade` (screened, the best
    /// re-evaluated on the model; needs a server whose model ships a screening model) or
    /// `proposal` (a learned proposal refined on the model; needs a proposal model).
    #[arg(long, value_parser = parse_search_mode)]
    pub search_mode: Option<SearchMode>,
    /// Cascade: screened candidates re-evaluated on the model.
    #[arg(long)]
    pub confirm: Option<usize>,
    /// Selection rule: `argmin` (the search's minimum) or `pessimistic` (the search's answer,
    /// the current and the nominal gains on the model's ensemble; needs a model with one).
    #[arg(long, value_parser = parse_selection)]
    pub selection: Option<Selection>,
}

fn parse_selection(s: &str) -> Result<Selection, String> {
    Selection::from_name(s).ok_or_else(|| format!("`{s}`: expected one of {}", Selection::names()))
}

fn parse_search_mode(s: &str) -> Result<SearchMode, String> {
    SearchMode::from_name(s)
        .ok_or_else(|| format!("`{s}`: expected one of {}", SearchMode::names()))
}

impl BudgetArgs {
    /// The budget overrides (`None`: all unset).
    pub fn budget(&self) -> Option<BudgetRequest> {
        BudgetRequest {
            uniform_samples: self.uniform_samples,
            perturbations: self.perturbations,
            iterations: self.iterations,
            perturbation_std: None,
            mode: self.search_mode,
            confirm: self.confirm,
            selection: self.selection,
        }
        .overrides()
    }
}

/// `lo:hi` with finite lo <= hi.
pub fn parse_bounds(s: &str) -> Result<[f64; 2], String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("`{s}`: expected lo:hi"))?;
    let lo: f64 = a.trim().parse().map_err(|e| format!("`{a}`: {e}"))?;
    let hi: f64 = b.trim().parse().map_err(|e| format!("`{b}`: {e}"))?;
    if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
        return Err(format!("`{s}`: need finite lo <= hi"));
    }
    Ok([lo, hi])
}

/// `x,y,z`, finite.
pub fn parse_point(s: &str) -> Result<[f64; 3], String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|c| c.trim().parse::<f64>().map_err(|e| format!("`{c}`: {e}")))
        .collect::<Result<_, _>>()?;
    match <[f64; 3]>::try_from(v) {
        Ok(p) if p.iter().all(|c| c.is_finite()) => Ok(p),
        Ok(_) => Err(format!("`{s}`: coordinates must be finite")),
        Err(v) => Err(format!("`{s}`: expected x,y,z, got {} numbers", v.len())),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounds_and_points_parse_or_name_the_bad_value() {
        assert_eq!(parse_bounds(" 1 : 2.5").unwrap(), [1.0, 2.5]);
        assert!(parse_bounds("2:1").unwrap_err().contains("lo <= hi"));
        assert!(parse_bounds("2").unwrap_err().contains("expected lo:hi"));
        assert_eq!(parse_point("0, -1,2").unwrap(), [0.0, -1.0, 2.0]);
        assert!(parse_point("0,0").unwrap_err().contains("expected x,y,z"));
        assert!(parse_point("0,0,inf").unwrap_err().contains("finite"));
    }
}
