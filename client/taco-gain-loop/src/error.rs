//! The crate's error: what setting up the loop or one of its calls can fail with. Validation
//! fails with the shared [`FieldError`] (the field's path and why); the rest are the gRPC
//! adapter's (a target that is not a URL or not allowed, a failed call, a malformed reply).

use taco_core::FieldError;

use crate::grpc::CallError;

#[derive(Debug, thiserror::Error)]
pub enum GainLoopError {
    /// A setting outside its limits.
    #[error(transparent)]
    Invalid(#[from] FieldError),
    /// A server address that is not a usable URL.
    #[error("`{url}`: {reason}")]
    BadUrl { url: String, reason: String },
    /// A file the client needs (TLS roots, token) could not be read.
    #[error("reading {}: {source}", path.display())]
    Read {
        path: std::path::PathBuf,
        source: std::io::Error,
    },
    /// A server that could not be connected to.
    #[error("cannot connect to `{url}`: {reason}")]
    Unreachable { url: String, reason: String },
    /// A server on another machine without `--allow-remote`.
    #[error("`{url}` is not a loopback address; pass --allow-remote to target another machine")]
    NotLoopback { url: String },
    /// The call failed: no reply in time, or an error status.
    #[error(transparent)]
    Call(#[from] CallError),
    /// The server answered, but the reply is malformed (the field names the wire field).
    #[error("reply: {0}")]
    BadReply(#[source] FieldError),
}
