//! Shared test helpers: locating ONNX Runtime, fixtures and parity checks.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

use taco_model::{Predictor, PredictorConfig};

/// Version of the ONNX Runtime wheel `.ci/run` installs.
pub const ORT_VERSION: &str = "1.32.0";

pub fn manifest_dir() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

pub fn fixture(name: &str) -> PathBuf {
    manifest_dir().join("tests/fixtures").join(name)
}

/// The ONNX Runtime library for tests. `$ORT_DYLIB_PATH`; outside CI also the copy `.ci/run`
/// caches in `target/ort/`. Panics (fails the test) when neither is there: tests never pass
/// silently without the runtime.
pub fn ort_dylib() -> PathBuf {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        let p = PathBuf::from(p);
        assert!(
            p.is_file(),
            "ORT_DYLIB_PATH={} does not name a file",
            p.display()
        );
        return p;
    }
    let in_ci = std::env::var_os("CI").is_some_and(|v| !v.is_empty() && v != "false");
    let cached = manifest_dir().join(format!(
        "../../target/ort/onnxruntime-{ORT_VERSION}/onnxruntime/capi/libonnxruntime.so.{ORT_VERSION}"
    ));
    if !in_ci && cached.is_file() {
        eprintln!(
            "note: ORT_DYLIB_PATH is unset; using the cached {}",
            cached.display()
        );
        return cached;
    }
    panic!(
        "this test needs ONNX Runtime {ORT_VERSION}: set ORT_DYLIB_PATH to libonnxruntime.so.{ORT_VERSION} \
         (PyPI wheel onnxruntime=={ORT_VERSION}; `bash .ci/run` downloads it into target/ort/){}",
        if in_ci {
            " — CI is set, so it must be provided"
        } else {
            ""
        }
    );
}

pub fn config() -> PredictorConfig {
    PredictorConfig {
        dylib_path: Some(ort_dylib()),
        ..PredictorConfig::default()
    }
}

pub fn load(json: &Path) -> Predictor {
    Predictor::load_with(json, config())
        .unwrap_or_else(|e| panic!("loading {}: {e}", json.display()))
}

#[derive(Debug, serde::Deserialize)]
pub struct Parity {
    pub model: String,
    pub input_dim: usize,
    pub inputs: Vec<Vec<f64>>,
    pub outputs: Vec<Vec<f64>>,
    /// Per output, the standardisation σ_y that multiplies the float32 rounding
    /// (models/train/export.py `output_scale`), and which outputs are log-transformed; absent in
    /// older fixtures (then the error is scaled by max(1, |c|)).
    #[serde(default)]
    pub output_scale: Option<Vec<f64>>,
    #[serde(default)]
    pub log_outputs: Option<Vec<bool>>,
}

impl Parity {
    /// The parity error's denominator for output `k` with PyTorch value `c` (export.py
    /// `parity_scale`): max(1, |c|, σ) for a linear output, max(1, |c|)·max(1, σ) for a log one.
    pub fn scale(&self, k: usize, c: f64) -> f64 {
        let a = c.abs().max(1.0);
        match (&self.output_scale, &self.log_outputs) {
            (Some(s), Some(log)) if log[k] => a * s[k].max(1.0),
            (Some(s), _) => a.max(s[k]),
            (None, _) => a,
        }
    }
}

pub fn read_parity(path: &Path) -> Parity {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("reading parity fixture {}: {e}", path.display()));
    serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("parsing parity fixture {}: {e}", path.display()))
}

/// Tolerance of the parity checks: |ort − torch| ≤ 1e-5 · [`Parity::scale`].
pub const PARITY_TOL: f64 = 1e-5;

/// Runs the fixture's inputs through `p` and compares with its (PyTorch) outputs; returns the
/// largest scaled error.
pub fn check_parity(p: &mut Predictor, parity: &Parity, what: &str) -> f64 {
    check_parity_within(p, parity, what, PARITY_TOL)
}

/// [`check_parity`] with the tolerance `tol` instead of [`PARITY_TOL`] (a model exported with
/// a looser `--parity-atol`, which its test names).
pub fn check_parity_within(p: &mut Predictor, parity: &Parity, what: &str, tol: f64) -> f64 {
    let d = p.input_dim();
    assert_eq!(parity.input_dim, d, "{what}: fixture input_dim");
    assert_eq!(
        Path::new(&parity.model).file_name(),
        p.onnx_path().file_name(),
        "{what}: the fixture was made for another ONNX file"
    );
    assert!(!parity.inputs.is_empty(), "{what}: fixture has no rows");
    assert_eq!(
        parity.inputs.len(),
        parity.outputs.len(),
        "{what}: fixture inputs/outputs rows"
    );
    let mut x = Vec::with_capacity(parity.inputs.len() * d);
    for (i, row) in parity.inputs.iter().enumerate() {
        assert_eq!(row.len(), d, "{what}: fixture input row {i} length");
        x.extend(row.iter().map(|v| *v as f32));
    }
    let c = p
        .predict(&x, parity.inputs.len())
        .unwrap_or_else(|e| panic!("{what}: predict: {e}"));
    let mut worst = 0.0f64;
    for (i, (got, want)) in c.iter().zip(&parity.outputs).enumerate() {
        assert_eq!(want.len(), 8, "{what}: fixture output row {i} length");
        for (k, (g, w)) in got.iter().zip(want).enumerate() {
            let err = (f64::from(*g) - w).abs() / parity.scale(k, *w);
            assert!(
                err <= tol,
                "{what}: row {i}, output {k} ({}): ort {g} vs torch {w} (scaled error {err:.2e} > {tol:.0e})",
                taco_core::MEASURE_NAMES[k]
            );
            worst = worst.max(err);
        }
    }
    worst
}

/// `<name>_grad_parity.json`: input rows, cost weights and the PyTorch module's c, cost and
/// autograd ∂cost/∂x (see models/train/grad.py).
#[derive(Debug, serde::Deserialize)]
pub struct GradParity {
    pub model: String,
    pub input_dim: usize,
    pub inputs: Vec<Vec<f64>>,
    pub w: Vec<Vec<f64>>,
    pub c: Vec<Vec<f64>>,
    pub cost: Vec<f64>,
    pub dcost_dx: Vec<Vec<f64>>,
}

impl GradParity {
    pub fn x_f32(&self) -> Vec<f32> {
        self.inputs.iter().flatten().map(|v| *v as f32).collect()
    }

    pub fn w_f32(&self) -> Vec<f32> {
        self.w.iter().flatten().map(|v| *v as f32).collect()
    }
}

pub fn read_grad_parity(path: &Path) -> GradParity {
    let text = std::fs::read_to_string(path)
        .unwrap_or_else(|e| panic!("reading gradient fixture {}: {e}", path.display()));
    serde_json::from_str(&text)
        .unwrap_or_else(|e| panic!("parsing gradient fixture {}: {e}", path.display()))
}
