//! Loading and running the tiny fixtures with ONNX Runtime (needs ORT; see common::ort_dylib).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use serde_json::{Value, json};
use taco_core::ModelKind;
use taco_model::{
    Context, InputBatch, InputError, ModelError, Predictor, PredictorConfig, full_row, notraj_row,
};

mod common;

fn tiny(name: &str) -> Predictor {
    common::load(&common::fixture(&format!("tiny_{name}.json")))
}

#[test]
fn tiny_full_parity_with_pytorch() {
    let mut p = tiny("full");
    assert_eq!(p.kind(), ModelKind::Full);
    assert_eq!(p.input_dim(), 81);
    let parity = common::read_parity(&common::fixture("tiny_full_parity.json"));
    assert_eq!(parity.inputs.len(), 32);
    let worst = common::check_parity(&mut p, &parity, "tiny_full");
    eprintln!("tiny_full: worst scaled error {worst:.2e}");
}

#[test]
fn tiny_notraj_parity_with_pytorch() {
    let mut p = tiny("notraj");
    assert_eq!(p.kind(), ModelKind::NoTraj);
    assert_eq!(p.input_dim(), 21);
    let parity = common::read_parity(&common::fixture("tiny_notraj_parity.json"));
    let worst = common::check_parity(&mut p, &parity, "tiny_notraj");
    eprintln!("tiny_notraj: worst scaled error {worst:.2e}");
}

#[test]
fn tiny_full_airframe_parity_with_pytorch() {
    let mut p = tiny("full_airframe");
    assert_eq!(p.kind(), ModelKind::FullAirframe);
    assert_eq!(p.input_dim(), 96);
    let b = p.metadata().airframe_box().unwrap();
    b.check(&taco_core::airframe::HUMMINGBIRD).unwrap();
    let parity = common::read_parity(&common::fixture("tiny_full_airframe_parity.json"));
    let worst = common::check_parity(&mut p, &parity, "tiny_full_airframe");
    eprintln!("tiny_full_airframe: worst scaled error {worst:.2e}");
    // The airframe is an input: the same gains and state on another airframe predict otherwise.
    let row: Vec<f32> = parity.inputs[0].iter().map(|v| *v as f32).collect();
    let mut other = row.clone();
    other[81..].copy_from_slice(
        &taco_core::airframe::HUMMINGBIRD
            .to_array()
            .map(|v| v as f32),
    );
    assert_ne!(p.predict_one(&row).unwrap(), p.predict_one(&other).unwrap());
}

/// Row-by-row and batched predictions agree, and the builders feed the same rows.
#[test]
fn batching_and_builders_agree() {
    let mut p = tiny("full");
    let parity = common::read_parity(&common::fixture("tiny_full_parity.json"));
    let row: Vec<f32> = parity.inputs[3].iter().map(|v| *v as f32).collect();
    let one = p.predict_one(&row).unwrap();
    let gains: [f64; 8] = std::array::from_fn(|i| f64::from(row[i]));
    let obs: [f64; 10] = std::array::from_fn(|i| f64::from(row[8 + i]));
    let lookahead: [[f64; 3]; 21] =
        std::array::from_fn(|k| std::array::from_fn(|a| f64::from(row[18 + 3 * k + a])));
    assert_eq!(full_row(&gains, &obs, &lookahead).to_vec(), row);
    let ctx = Context::Full { obs, lookahead };
    let many = p.predict_gains(&ctx, &[gains; 5]).unwrap();
    assert_eq!(many.len(), 5);
    for c in &many {
        for k in 0..8 {
            assert!((c[k] - one[k]).abs() <= 1e-6 * one[k].abs().max(1.0));
        }
    }
    assert!(p.predict(&[], 0).unwrap().is_empty());
    // The ndarray entry point, with a transposed (non-contiguous) view.
    let x = taco_model::ndarray::Array2::from_shape_fn((81, 2), |(j, _)| row[j]);
    let c = p.predict_view(x.t()).unwrap();
    assert_eq!(c.dim(), (2, 8));
    assert_eq!(c.row(1).to_vec(), one.to_vec());
    assert!(p.predict_view(x.view()).is_err());
    // A No-Traj context or batch is refused by the Full model.
    let nt = Context::NoTraj {
        obs,
        pos_err: [0.0; 3],
    };
    assert!(matches!(
        p.predict_gains(&nt, &[gains]),
        Err(ModelError::Input(InputError::WrongKind {
            expected: ModelKind::Full,
            found: ModelKind::NoTraj
        }))
    ));
    let mut b = InputBatch::new(ModelKind::NoTraj);
    b.push_row(&notraj_row(&gains, &obs, &[0.0; 3])).unwrap();
    assert!(matches!(
        p.predict_batch(&b),
        Err(ModelError::Input(InputError::WrongKind { .. }))
    ));
    let cost = taco_core::cost(&p.default_weights(), &one);
    assert!(cost.is_finite());
}

#[test]
fn input_validation() {
    let mut p = Predictor::load_with(
        common::fixture("tiny_full.json"),
        PredictorConfig {
            max_batch: 4,
            ..common::config()
        },
    )
    .unwrap();
    let ok = vec![0.5f32; 81 * 2];
    assert_eq!(p.predict(&ok, 2).unwrap().len(), 2);

    // Wrong length.
    let e = p.predict(&ok[..161], 2).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::Input(InputError::Length {
                rows: 2,
                input_dim: 81,
                expected: 162,
                found: 161
            })
        ),
        "{e}"
    );
    assert!(p.predict(&ok, 1).is_err());
    assert!(p.predict(&ok, 3).is_err());

    // NaN / infinity, named by row, column and feature.
    let mut bad = ok.clone();
    bad[81 + 14] = f32::NAN;
    let e = p.predict(&bad, 2).unwrap_err();
    assert!(
        matches!(
            &e,
            ModelError::Input(InputError::NonFinite {
                row: 1,
                column: 14,
                feature,
                ..
            }) if feature == "qw"
        ),
        "{e}"
    );
    assert!(e.to_string().contains("qw"), "{e}");
    bad[81 + 14] = 0.0;
    bad[80] = f32::NEG_INFINITY;
    assert!(matches!(
        p.predict(&bad, 2).unwrap_err(),
        ModelError::Input(InputError::NonFinite {
            row: 0,
            column: 80,
            ref feature,
            ..
        }) if feature == "tau20_z"
    ));

    // More rows than max_batch.
    let big = vec![0.5f32; 81 * 5];
    let e = p.predict(&big, 5).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::Input(InputError::TooManyRows {
                rows: 5,
                max_batch: 4
            })
        ),
        "{e}"
    );
    assert_eq!(p.predict(&big[..81 * 4], 4).unwrap().len(), 4);
}

#[test]
fn bad_configs_are_refused() {
    for cfg in [
        PredictorConfig {
            intra_threads: 0,
            ..common::config()
        },
        PredictorConfig {
            max_batch: 0,
            ..common::config()
        },
    ] {
        assert!(matches!(
            Predictor::load_with(common::fixture("tiny_full.json"), cfg),
            Err(ModelError::Config(_))
        ));
    }
    // Two intra-op threads (spinning on) give the same numbers.
    let mut p = Predictor::load_with(
        common::fixture("tiny_full.json"),
        PredictorConfig {
            intra_threads: 2,
            intra_op_spinning: true,
            ..common::config()
        },
    )
    .unwrap();
    let parity = common::read_parity(&common::fixture("tiny_full_parity.json"));
    common::check_parity(&mut p, &parity, "tiny_full, 2 threads");
}

/// Metadata copied to a temp dir, pointing at another ONNX file.
fn metadata_for(kind: &str, onnx: &Path, name: &str) -> PathBuf {
    let text = std::fs::read_to_string(common::fixture(&format!("tiny_{kind}.json"))).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    v["onnx"] = json!(onnx.to_str().unwrap());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("taco-model-session");
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

#[test]
fn session_must_match_metadata() {
    let cases = [
        (
            "full",
            "bad_names.onnx",
            "input name",
            "\"x\"",
            "\"features\"",
        ),
        ("full", "bad_outdim.onnx", "output width", "8", "7"),
        (
            "full",
            "bad_static.onnx",
            "input batch dimension",
            "dynamic",
            "4",
        ),
        ("full", "tiny_notraj.onnx", "input width", "81", "21"),
        ("notraj", "tiny_full.onnx", "input width", "21", "81"),
    ];
    for (kind, onnx, what_want, expected_want, found_want) in cases {
        let json = metadata_for(kind, &common::fixture(onnx), &format!("{kind}_{onnx}.json"));
        match Predictor::load_with(&json, common::config()) {
            Err(ModelError::OnnxMismatch {
                path,
                what,
                expected,
                found,
            }) => {
                assert!(path.ends_with(onnx), "{path:?}");
                assert_eq!(
                    (what, expected.as_str(), found.as_str()),
                    (what_want, expected_want, found_want),
                    "{kind} metadata with {onnx}"
                );
            }
            Err(e) => panic!("{kind} metadata with {onnx}: unexpected error {e}"),
            Ok(_) => panic!("{kind} metadata with {onnx} was accepted"),
        }
    }
    // The onnx path is relative to the json, so an absolute one works as well.
    let json = metadata_for("full", &common::fixture("tiny_full.onnx"), "abs.json");
    let p = common::load(&json);
    assert_eq!(p.onnx_path(), common::fixture("tiny_full.onnx"));
}

#[test]
fn predictor_is_send_and_sync_and_works_behind_a_mutex() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<Predictor>();
    let p = Mutex::new(tiny("notraj"));
    let parity = common::read_parity(&common::fixture("tiny_notraj_parity.json"));
    std::thread::scope(|s| {
        for t in 0..2 {
            let (p, parity) = (&p, &parity);
            s.spawn(move || {
                for i in (t..parity.inputs.len()).step_by(2) {
                    let row: Vec<f32> = parity.inputs[i].iter().map(|v| *v as f32).collect();
                    let c = p.lock().unwrap().predict_one(&row).unwrap();
                    for (g, w) in c.iter().zip(&parity.outputs[i]) {
                        assert!((f64::from(*g) - w).abs() <= 1e-5 * w.abs().max(1.0));
                    }
                }
            });
        }
    });
}
