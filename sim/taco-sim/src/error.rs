//! The simulator's error type. Validation (`VehicleParams::validate`,
//! `DatagenConfig::validate`) returns the shared [`FieldError`] naming the offending field;
//! operations (`Model::new`, `generate`, `run_datagen`, `run_bench`, ...) return [`SimError`].

use std::path::PathBuf;

pub use taco_core::FieldError;

use crate::traj::{CsvError, MinSnapError, PiecewiseError, SamplerError, TrajError, ZigZagError};

/// Everything an operation of this crate can fail with.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A parameter or configuration value is invalid; the error names its field
    /// (`mass_kg`, `inertia_body_kg_m2[1]`, `dt_s`, `vehicle.tau_m_s`, ...).
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// The rotor layout gives a singular thrust/moment allocation matrix.
    #[error("the rotor layout gives a singular allocation matrix")]
    SingularAllocation,
    /// A reference trajectory could not be built.
    #[error(transparent)]
    Trajectory(#[from] TrajError),
    /// Reading or writing a file or directory of a dataset failed.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The gain policy of the closed-loop flights failed (see `datagen::GainPolicy`).
    #[error("gain policy: {0}")]
    Policy(#[source] Box<dyn std::error::Error + Send + Sync>),
    /// Generating the samples with indices `start..end` failed.
    #[error("samples {start}..{end}: {source}")]
    Samples {
        start: u64,
        end: u64,
        #[source]
        source: Box<SimError>,
    },
}

impl SimError {
    /// The I/O error `source` on `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Self::Io {
            path: path.into(),
            source,
        }
    }

    /// The invalid field, where the error is about one.
    pub fn field_error(&self) -> Option<&FieldError> {
        match self {
            Self::Invalid(e) => Some(e),
            Self::Samples { source, .. } => source.field_error(),
            _ => None,
        }
    }
}

macro_rules! from_traj {
    ($($e:ty),*) => {$(
        impl From<$e> for SimError {
            fn from(e: $e) -> Self {
                Self::Trajectory(TrajError::from(e))
            }
        }
    )*};
}

from_traj!(
    MinSnapError,
    PiecewiseError,
    ZigZagError,
    SamplerError,
    CsvError
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wrappers_display_their_source_and_name_the_field() {
        let e = SimError::from(FieldError::new("dt_s", "must be > 0"));
        assert_eq!(e.to_string(), "dt_s: must be > 0");
        assert_eq!(e.field_error().map(|f| f.field.as_str()), Some("dt_s"));
        let boxed = SimError::Samples {
            start: 4,
            end: 8,
            source: Box::new(e),
        };
        assert_eq!(boxed.to_string(), "samples 4..8: dt_s: must be > 0");
        assert_eq!(boxed.field_error().unwrap().field, "dt_s");
        let t = SimError::from(MinSnapError::RankDeficient);
        assert!(matches!(
            t,
            SimError::Trajectory(TrajError::MinSnap(MinSnapError::RankDeficient))
        ));
        assert!(t.field_error().is_none());
        let io = SimError::io(
            "/x/gains.npy",
            std::io::Error::new(std::io::ErrorKind::NotFound, "gone"),
        );
        assert_eq!(io.to_string(), "/x/gains.npy: gone");
        assert!(std::error::Error::source(&io).is_some());
    }
}
