//! Parity of the shipped models (models/{full,notraj,full_screen,full_m1..3,full_airframe}.json +
//! models/fixtures/*_parity.json) with their PyTorch outputs; full_screen is the Full model's
//! screening model (kind "full", named by full.json's `screen_model`), full_m1..3 the other
//! members of its ensemble (named by full.json's `ensemble`), full_airframe the multi-airframe
//! model (issue 16), full_guard the Full model's horizon guard (named by full.json's `guard`,
//! loaded as [`Role::Guard`]: a 2 s horizon), full_airframe_guard the multi-airframe model's
//! (named by full_airframe.json's `guard`).
//!
//! Until the trained models land, a missing model is reported and the test passes. A model
//! that exists (json or onnx) must load and match its fixture, or the test fails.
//! Set `REQUIRE_SHIPPED` to `true` once both models are committed.

use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use taco_model::{Predictor, Role};

mod common;

const REQUIRE_SHIPPED: bool = true;

/// The multi-airframe guard's parity tolerance: its 96 inputs (the airframe's log-scaled
/// parameters among them) through a 2 s-horizon output range put ort and PyTorch float32 up to
/// 1.2e-5 apart (scaled), so it was exported with `--parity-atol 2e-5` (models/README.md).
const AIRFRAME_GUARD_PARITY_TOL: f64 = 2e-5;

/// Checks every shipped model present in `dir`; returns how many were checked.
fn check_shipped(dir: &Path, require: bool) -> usize {
    let mut checked = 0;
    for (name, kind, role) in [
        ("full", "full", Role::Predictor),
        ("notraj", "notraj", Role::Predictor),
        ("full_screen", "full", Role::Predictor),
        ("full_m1", "full", Role::Predictor),
        ("full_m2", "full", Role::Predictor),
        ("full_m3", "full", Role::Predictor),
        ("full_airframe", "full_airframe", Role::Predictor),
        ("full_guard", "full", Role::Guard),
        ("full_airframe_guard", "full_airframe", Role::Guard),
    ] {
        let tol = if name == "full_airframe_guard" {
            AIRFRAME_GUARD_PARITY_TOL
        } else {
            common::PARITY_TOL
        };
        let json = dir.join(format!("{name}.json"));
        let onnx = dir.join(format!("{name}.onnx"));
        let fixture = dir.join(format!("fixtures/{name}_parity.json"));
        if !json.exists() && !onnx.exists() {
            assert!(!require, "shipped model {} is missing", json.display());
            eprintln!(
                "NOTICE: shipped model {} not present yet: parity check skipped",
                json.display()
            );
            continue;
        }
        assert!(
            json.is_file(),
            "{} exists but its metadata {} does not",
            onnx.display(),
            json.display()
        );
        assert!(
            fixture.is_file(),
            "shipped model {} exists but its parity fixture {} is missing",
            json.display(),
            fixture.display()
        );
        let mut p = Predictor::load_as(&json, common::config(), role)
            .unwrap_or_else(|e| panic!("loading {}: {e}", json.display()));
        assert_eq!(p.kind().name(), kind, "{}: metadata name", json.display());
        let parity = common::read_parity(&fixture);
        let worst = common::check_parity_within(&mut p, &parity, &format!("shipped {name}"), tol);
        eprintln!(
            "shipped {name}: {} rows, worst scaled error {worst:.2e}",
            parity.inputs.len()
        );
        checked += 1;
    }
    checked
}

#[test]
fn shipped_models_match_pytorch() {
    let n = check_shipped(&common::manifest_dir().join(".."), REQUIRE_SHIPPED);
    eprintln!("shipped models checked: {n}/9");
    let full = common::load(&common::manifest_dir().join("../full.json"));
    assert_eq!(
        full.metadata().screen_model.as_deref(),
        Some("full_screen.json"),
        "full.json names its screening model"
    );
    let members = &full
        .metadata()
        .ensemble
        .as_ref()
        .expect("full.json names its ensemble")
        .members;
    assert_eq!(members, &["full_m1.json", "full_m2.json", "full_m3.json"]);
    assert_eq!(
        full.metadata().guard.as_ref().map(|g| g.model.as_str()),
        Some("full_guard.json"),
        "full.json names its horizon guard"
    );
    let airframe = common::load(&common::manifest_dir().join("../full_airframe.json"));
    assert_eq!(
        airframe.metadata().guard.as_ref().map(|g| g.model.as_str()),
        Some("full_airframe_guard.json"),
        "full_airframe.json names its horizon guard"
    );
}

/// A models/ look-alike built from the tiny fixtures, in a temp dir.
fn fake_models_dir(tag: &str, with_fixture: bool, perturb: f64) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("taco-model-shipped-{tag}"));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("fixtures")).unwrap();
    // The screening model's and the guard's stand-in is tiny_full (the guard with
    // tiny_full_guard's metadata: a 2 s horizon); the multi-airframe guard's is
    // tiny_full_airframe with a 2 s horizon.
    for (name, src, meta_src) in [
        ("full", "full", "full"),
        ("notraj", "notraj", "notraj"),
        ("full_screen", "full", "full"),
        ("full_m1", "full", "full"),
        ("full_m2", "full", "full"),
        ("full_m3", "full", "full"),
        ("full_airframe", "full_airframe", "full_airframe"),
        ("full_guard", "full", "full_guard"),
        ("full_airframe_guard", "full_airframe", "full_airframe"),
    ] {
        std::fs::copy(
            common::fixture(&format!("tiny_{src}.onnx")),
            dir.join(format!("{name}.onnx")),
        )
        .unwrap();
        let read = |f: &str| -> Value {
            serde_json::from_str(&std::fs::read_to_string(common::fixture(f)).unwrap()).unwrap()
        };
        let mut meta = read(&format!("tiny_{meta_src}.json"));
        meta["onnx"] = json!(format!("{name}.onnx"));
        if name == "full_airframe_guard" {
            meta["horizon_steps"] = json!(200); // a guard's horizon (no tiny fixture of its own)
        }
        std::fs::write(dir.join(format!("{name}.json")), meta.to_string()).unwrap();
        if with_fixture {
            let mut parity = read(&format!("tiny_{src}_parity.json"));
            parity["model"] = json!(format!("{name}.onnx"));
            let v = parity["outputs"][5][2].as_f64().unwrap();
            parity["outputs"][5][2] = json!(v + perturb);
            std::fs::write(
                dir.join(format!("fixtures/{name}_parity.json")),
                parity.to_string(),
            )
            .unwrap();
        }
    }
    dir
}

#[test]
fn shipped_check_passes_on_a_complete_dir() {
    assert_eq!(check_shipped(&fake_models_dir("ok", true, 0.0), true), 9);
}

#[test]
#[should_panic(expected = "parity fixture")]
fn shipped_check_fails_without_fixture() {
    check_shipped(&fake_models_dir("nofixture", false, 0.0), false);
}

#[test]
#[should_panic(expected = "scaled error")]
fn shipped_check_fails_on_mismatch() {
    check_shipped(&fake_models_dir("mismatch", true, 1e-3), false);
}

#[test]
#[should_panic(expected = "is missing")]
fn shipped_check_can_be_made_mandatory() {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("taco-model-shipped-empty");
    std::fs::create_dir_all(&dir).unwrap();
    check_shipped(&dir, true);
}
