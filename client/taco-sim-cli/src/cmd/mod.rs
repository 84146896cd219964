//! One module per subcommand: its clap `Args` and its `run`.

use std::path::Path;

use anyhow::{Context, Result};

pub mod bench;
pub mod datagen;
pub mod eval;
pub mod fly;
pub mod loadtest;
pub mod minsnap;
pub mod rollout;

/// The multi-threaded tokio runtime of the client commands.
fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the tokio runtime")
}

/// `value` as pretty JSON (plus a newline) in `path`.
fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    std::fs::write(path, text + "\n").with_context(|| format!("writing {}", path.display()))
}
