//! [`EvalError`]: why an experiment could not run. Configuration mistakes are
//! [`FieldError`]s naming the field; failures of the crates the experiments drive (simulator,
//! gain loop, MPC, server process) keep their source.

use std::path::PathBuf;

use taco_core::FieldError;
use taco_gain_loop::GainLoopError;
use taco_mpc::MpcError;
use taco_server_process::ProcessError;
use taco_sim::SimError;
use taco_sim::traj::TrajError;

/// A name that is not one of a table's (a test set, a method).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{name}` (expected one of {expected})")]
pub struct UnknownName {
    /// What was looked up: `test set`, `method`.
    pub what: &'static str,
    pub name: String,
    /// The known names, comma-separated.
    pub expected: String,
}

/// Why an experiment (or one of its parts) failed. Variants with context say what failed and
/// keep the cause as their `source()` (not repeated in the message).
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// A configuration value is invalid (the field is named).
    #[error(transparent)]
    Config(#[from] FieldError),
    #[error(transparent)]
    UnknownName(#[from] UnknownName),
    /// A trajectory of an experiment could not be built.
    #[error("{what}")]
    Trajectory {
        /// Which trajectory (`minsnap trajectory 3`).
        what: String,
        #[source]
        source: TrajError,
    },
    /// The waypoints drawn for a trajectory did not last its duration.
    #[error("{what}: 64 waypoints are not enough for the duration")]
    PathTooShort { what: String },
    /// No draw of a seeded trajectory met the experiment's limits.
    #[error("{what}: no feasible draw{limits}")]
    NoFeasibleDraw { what: String, limits: &'static str },
    /// The simulator refused a model or a flight.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The gain loop (its settings, the gRPC tuner, a loop) failed.
    #[error(transparent)]
    GainLoop(#[from] GainLoopError),
    /// An MPC flight failed.
    #[error("MPC, {set} trajectory {index}")]
    Mpc {
        set: &'static str,
        index: usize,
        #[source]
        source: MpcError,
    },
    /// A server-backed method was run without a server.
    #[error("no server for {0}")]
    NoServer(&'static str),
    /// A given server URL is refused (not loopback without `allow_remote`, or malformed).
    #[error(transparent)]
    Target(GainLoopError),
    /// A `taco-server` of the experiment could not be started.
    #[error("starting taco-server on {model}", model = .model.display())]
    Server {
        model: PathBuf,
        #[source]
        source: ProcessError,
    },
    #[error("starting the tokio runtime")]
    Runtime(#[source] std::io::Error),
    /// Writing results.
    #[error("{action} {path}", path = .path.display())]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("results JSON")]
    Json(#[from] serde_json::Error),
    /// Drawing a plot.
    #[error("plot: {0}")]
    Plot(String),
}

impl EvalError {
    pub(crate) fn trajectory(what: impl Into<String>, source: impl Into<TrajError>) -> Self {
        Self::Trajectory {
            what: what.into(),
            source: source.into(),
        }
    }

    /// A gain-loop failure, or a gain loop refusing its settings.
    pub(crate) fn gain_loop(source: impl Into<GainLoopError>) -> Self {
        Self::GainLoop(source.into())
    }

    pub(crate) fn io(
        action: &'static str,
        path: impl Into<PathBuf>,
        source: std::io::Error,
    ) -> Self {
        Self::Io {
            action,
            path: path.into(),
            source,
        }
    }
}

/// A config field that is not a multiple of 10 ms or below 10 ms (lockstep latencies land on
/// a control step).
pub(crate) fn check_latency_ms(field: &str, ms: u32) -> Result<(), FieldError> {
    if ms < 10 || !ms.is_multiple_of(10) {
        return Err(FieldError::new(
            field,
            format!("must be a multiple of 10, at least 10, got {ms}"),
        ));
    }
    Ok(())
}

/// Another crate's validation error as the error of a field of this crate's config: a
/// [`FieldError`] gets the field as its prefix, a plain message becomes the field's message.
pub(crate) trait UnderField {
    fn under_field(self, field: &str) -> FieldError;
}

impl UnderField for FieldError {
    fn under_field(self, field: &str) -> FieldError {
        self.under(field)
    }
}

impl UnderField for String {
    fn under_field(self, field: &str) -> FieldError {
        FieldError::new(field, self)
    }
}
