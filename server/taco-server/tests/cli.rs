//! The binary's command line: flags, and a clear failure when the model cannot be loaded.
//! (Serving tests live in the end-to-end crate, /tests.)

use std::process::Command;

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_taco-server"));
    c.env_remove("TACO_MODEL").env_remove("TACO_LISTEN");
    c
}

#[test]
fn help_lists_the_flags() {
    let out = bin().arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for flag in [
        "--model",
        "--listen",
        "--max-vehicles",
        "--max-rows",
        "--threads",
        "--uniform-samples",
        "--perturbations",
        "--iterations",
        "--perturbation-std",
        "--mode",
        "--confirm",
        "--deadline-margin-ms",
        "TACO_SEARCH_MODE",
        "TACO_MODEL",
        "TACO_LISTEN",
        "models/full.json",
        "127.0.0.1:50051",
    ] {
        assert!(help.contains(flag), "--help lacks {flag}:\n{help}");
    }
}

#[test]
fn missing_model_fails_clearly() {
    let out = bin()
        .args([
            "--model",
            "/nonexistent/dir/full.json",
            "--listen",
            "127.0.0.1:0",
        ])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("cannot start with model /nonexistent/dir/full.json")
            && err.contains("No such file"),
        "{err}"
    );
    assert!(
        !String::from_utf8_lossy(&out.stdout).contains("listening on"),
        "must not report listening"
    );
}

#[test]
fn bad_deadline_margin_fails_clearly() {
    for bad in ["-1", "NaN", "1001", "inf"] {
        let out = bin()
            .args([
                "--listen",
                "127.0.0.1:0",
                &format!("--deadline-margin-ms={bad}"),
            ])
            .output()
            .unwrap();
        assert_eq!(out.status.code(), Some(2), "{bad}: {out:?}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("--deadline-margin-ms must be a finite number in [0, 1000]"),
            "{bad}: {err}"
        );
    }
}

#[test]
fn bad_default_budget_fails_clearly() {
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/taco-model/tests/fixtures/tiny_full.json"
    );
    let out = bin()
        .args(["--model", fixture, "--perturbation-std", "3"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    // Without ORT_DYLIB_PATH the runtime error comes first; either way the start fails.
    assert!(
        err.contains("config.default_budget.perturbation_std") || err.contains("ORT_DYLIB_PATH"),
        "{err}"
    );
}

#[test]
fn cascade_without_a_screening_model_fails_clearly() {
    let fixture = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../models/taco-model/tests/fixtures/tiny_full.json"
    );
    let out = bin()
        .args(["--model", fixture, "--mode", "cascade"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("config.default_budget.mode") || err.contains("ORT_DYLIB_PATH"),
        "{err}"
    );
    let out = bin().args(["--mode", "fastest"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("expected auto or one of full, cascade, proposal"),
        "{err}"
    );
}
