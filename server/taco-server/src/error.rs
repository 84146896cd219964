//! The server's error type and its one mapping to gRPC status codes.

use taco_core::FieldError;
use tonic::{Code, Status};

/// Everything a request can fail with. [`ServerError::code`] is the only place that decides
/// the gRPC status code.
#[derive(Debug, thiserror::Error)]
pub enum ServerError {
    /// The request is malformed or outside the server's limits; `field` is the path of the
    /// offending field in the request (e.g. `vehicles[3].state.attitude`).
    #[error("{0}")]
    InvalidArgument(#[from] FieldError),
    /// Too much pending work; retry later.
    #[error("server overloaded: {0}")]
    Overloaded(String),
    /// The server is shutting down.
    #[error("unavailable: {0}")]
    Unavailable(String),
    /// The request's deadline passed before the engine got to it.
    #[error("deadline exceeded: {0}")]
    DeadlineExceeded(String),
    /// The loaded model cannot serve this request (e.g. adaptation without a gradient graph).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// The predictor failed (ONNX Runtime error, non-finite output).
    #[error("{0}")]
    Model(#[from] taco_model::ModelError),
    /// A broken invariant inside the server.
    #[error("internal error: {0}")]
    Internal(String),
}

impl ServerError {
    pub fn invalid(field: impl Into<String>, msg: impl Into<String>) -> Self {
        Self::InvalidArgument(FieldError::new(field, msg))
    }

    /// The gRPC status code of this error.
    pub fn code(&self) -> Code {
        match self {
            Self::InvalidArgument(_) => Code::InvalidArgument,
            Self::Overloaded(_) => Code::ResourceExhausted,
            Self::Unavailable(_) => Code::Unavailable,
            Self::DeadlineExceeded(_) => Code::DeadlineExceeded,
            Self::FailedPrecondition(_) => Code::FailedPrecondition,
            Self::Model(_) | Self::Internal(_) => Code::Internal,
        }
    }

    /// The offending field of an INVALID_ARGUMENT error.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::InvalidArgument(e) => Some(&e.field),
            _ => None,
        }
    }
}

pub use taco_proto::code_name;

impl From<ServerError> for Status {
    fn from(e: ServerError) -> Self {
        let code = e.code();
        match code {
            Code::Internal => tracing::error!(error = %e, "request failed"),
            _ => tracing::debug!(error = %e, ?code, "request refused"),
        }
        Status::new(code, e.to_string())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_and_messages() {
        let e = ServerError::from(
            taco_proto::vehicle_query_from_pb(taco_proto::pb::VehicleQuery::default())
                .unwrap_err()
                .under("vehicles[3]"),
        );
        assert_eq!(e.code(), Code::InvalidArgument);
        let s = Status::from(e);
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(s.message(), "vehicles[3].state: required");
        let cases = [
            (
                ServerError::invalid("budget", "too big"),
                Code::InvalidArgument,
            ),
            (
                ServerError::Overloaded("queue".into()),
                Code::ResourceExhausted,
            ),
            (
                ServerError::Unavailable("stopping".into()),
                Code::Unavailable,
            ),
            (ServerError::Internal("bug".into()), Code::Internal),
            (
                ServerError::DeadlineExceeded("late".into()),
                Code::DeadlineExceeded,
            ),
            (
                ServerError::FailedPrecondition("no gradient".into()),
                Code::FailedPrecondition,
            ),
            (
                ServerError::Model(taco_model::ModelError::Output("NaN".into())),
                Code::Internal,
            ),
        ];
        for (e, code) in cases {
            assert_eq!(Status::from(e).code(), code);
        }
    }
}
