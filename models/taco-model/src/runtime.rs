//! Loading the ONNX Runtime shared library (ort's `load-dynamic`) without panicking.
//!
//! ort loads the library on first use and **panics** if it cannot. This module loads it
//! explicitly, so that a missing or incompatible library becomes a [`ModelError::Runtime`].

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;

use crate::error::{ModelError, Result};

/// Environment variable naming the ONNX Runtime shared library (read by ort as well).
pub const ORT_DYLIB_PATH_VAR: &str = "ORT_DYLIB_PATH";

static ENVIRONMENT: Mutex<Option<Environment>> = Mutex::new(None);

/// The library that [`environment`] loads: `explicit`, else `$ORT_DYLIB_PATH`, else
/// `libonnxruntime.so` (next to the executable, then the loader's search path).
pub fn resolve_dylib_path(explicit: Option<&Path>) -> PathBuf {
    if let Some(p) = explicit {
        return p.to_path_buf();
    }
    match std::env::var_os(ORT_DYLIB_PATH_VAR) {
        Some(p) if !p.is_empty() => PathBuf::from(p),
        _ => PathBuf::from(format!(
            "{}onnxruntime{}",
            std::env::consts::DLL_PREFIX,
            std::env::consts::DLL_SUFFIX
        )),
    }
}

/// The process-wide ONNX Runtime environment, created on first call.
///
/// The library is loaded once per process: `dylib` (see [`resolve_dylib_path`]) only matters
/// for the first successful call. A failed load can be retried with another path.
pub fn environment(dylib: Option<&Path>) -> Result<Environment> {
    let mut guard = ENVIRONMENT.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(env) = guard.as_ref() {
        return Ok(env.clone());
    }
    let path = resolve_dylib_path(dylib);
    let builder = ort::init_from(&path).map_err(|e| ModelError::Runtime {
        path: path.clone(),
        message: e.to_string(),
    })?;
    let env = builder
        .with_name("taco-model")
        .with_telemetry(false)
        .build()
        .map_err(|e| ModelError::ort("creating the environment", e))?;
    *guard = Some(env.clone());
    Ok(env)
}
