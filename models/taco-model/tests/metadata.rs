//! Metadata validation: every refusal case (no ONNX Runtime needed).

use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use taco_core::ModelKind;
use taco_model::{MetadataError, ModelError, ModelMetadata, Predictor, PredictorConfig, Role};

mod common;

fn base(name: &str) -> Value {
    let text = std::fs::read_to_string(common::fixture(&format!("tiny_{name}.json"))).unwrap();
    serde_json::from_str(&text).unwrap()
}

fn parse(v: &Value) -> Result<ModelMetadata, ModelError> {
    ModelMetadata::from_json_str(&v.to_string(), Path::new("mutated.json"))
}

/// The validation error of a mutated tiny_full.json.
fn refusal(mutate: impl FnOnce(&mut Value)) -> MetadataError {
    let mut v = base("full");
    mutate(&mut v);
    let meta = parse(&v).expect("mutation keeps the JSON parseable");
    meta.validate()
        .expect_err("mutated metadata must be refused")
}

fn assert_field(e: &MetadataError, field: &str) {
    assert_eq!(e.field(), field, "{e}");
    assert!(
        e.to_string().contains(field),
        "message names the field: {e}"
    );
}

#[test]
fn fixtures_validate() {
    for (name, kind) in [("full", ModelKind::Full), ("notraj", ModelKind::NoTraj)] {
        let m = ModelMetadata::from_file(common::fixture(&format!("tiny_{name}.json"))).unwrap();
        assert_eq!(m.validate(), Ok(kind));
        assert_eq!(m.input_dim, kind.input_dim());
        assert_eq!(m.default_weights().len(), 8);
        assert_eq!(m.gain_box().0[6], [200.0, 600.0]);
    }
}

#[test]
fn extra_keys_are_allowed() {
    let mut v = base("full");
    v["something_new"] = json!({"a": 1});
    let m = parse(&v).unwrap();
    assert_eq!(m.validate(), Ok(ModelKind::Full));
    assert_eq!(m.extra["something_new"], json!({"a": 1}));
}

#[test]
fn wrong_format_tag() {
    let e = refusal(|v| v["format"] = json!("taco-model/2"));
    assert_field(&e, "format");
    assert!(matches!(e, MetadataError::Format { found, .. } if found == "taco-model/2"));
}

#[test]
fn unknown_name() {
    let e = refusal(|v| v["name"] = json!("fancy"));
    assert_field(&e, "name");
    assert!(matches!(e, MetadataError::UnknownName { found } if found == "fancy"));
}

#[test]
fn input_layout_mismatch() {
    // Two entries swapped.
    let e = refusal(|v| v["input_layout"].as_array_mut().unwrap().swap(18, 19));
    assert_field(&e, "input_layout");
    assert!(e.to_string().contains("entry 18"), "{e}");
    // One entry missing (input_dim kept at 81).
    let e = refusal(|v| {
        v["input_layout"].as_array_mut().unwrap().pop();
    });
    assert!(
        matches!(&e, MetadataError::InputLayout { kind: ModelKind::Full, detail } if detail.contains("found 80")),
        "{e}"
    );
    // A No-Traj layout under the name "full".
    let notraj = base("notraj");
    let e = refusal(|v| {
        v["input_layout"] = notraj["input_layout"].clone();
        v["input_dim"] = json!(81);
    });
    assert_field(&e, "input_layout");
    // A Full layout under the name "notraj".
    let full = base("full");
    let mut v = base("notraj");
    v["input_layout"] = full["input_layout"].clone();
    let e = parse(&v).unwrap().validate().unwrap_err();
    assert!(
        matches!(&e, MetadataError::InputLayout { kind: ModelKind::NoTraj, detail } if detail.contains("found 81")),
        "{e}"
    );
    v["input_dim"] = json!(81);
    let e = parse(&v).unwrap().validate().unwrap_err();
    assert_field(&e, "input_dim");
}

#[test]
fn input_dim_mismatch() {
    let e = refusal(|v| v["input_dim"] = json!(80));
    assert_field(&e, "input_dim");
    assert_eq!(
        e,
        MetadataError::Mismatch {
            field: "input_dim",
            expected: "81".into(),
            found: "80".into()
        }
    );
}

#[test]
fn output_names_mismatch() {
    let e = refusal(|v| v["output_names"][5] = json!("mean_thrust"));
    assert_field(&e, "output_names");
    assert!(e.to_string().contains("entry 5"), "{e}");
    let e = refusal(|v| {
        v["output_names"].as_array_mut().unwrap().pop();
    });
    assert_field(&e, "output_names");
    let e = refusal(|v| {
        v["output_units"].as_array_mut().unwrap().pop();
    });
    assert_field(&e, "output_units");
}

#[test]
fn tensor_names_must_be_the_contract_names() {
    let e = refusal(|v| v["input_name"] = json!("input"));
    assert_field(&e, "input_name");
    let e = refusal(|v| v["output_name"] = json!("y"));
    assert_field(&e, "output_name");
}

#[test]
fn horizon_and_lookahead_mismatch() {
    for (field, value) in [
        ("lookahead_points", json!(20)),
        ("lookahead_dt_s", json!(0.1)),
        ("horizon_steps", json!(50)),
        ("dt_s", json!(0.005)),
        ("quaternion_order", json!("wxyz")),
    ] {
        let e = refusal(|v| v[field] = value.clone());
        assert_field(&e, field);
        assert!(matches!(e, MetadataError::Mismatch { .. }), "{e}");
    }
    // Float fields compare with a tolerance, not bit-exactly.
    let mut v = base("full");
    v["dt_s"] = json!(0.01 + 1e-15);
    assert!(parse(&v).unwrap().validate().is_ok());
}

#[test]
fn bad_gain_bounds() {
    let e = refusal(|v| v["gain_bounds"][2] = json!([30.0, 0.5]));
    assert_field(&e, "gain_bounds");
    assert!(
        e.to_string().contains("kp_z") && e.to_string().contains("lo > hi"),
        "{e}"
    );
    let e = refusal(|v| {
        v["gain_bounds"].as_array_mut().unwrap().pop();
    });
    assert_field(&e, "gain_bounds");
    // Non-finite values cannot be written in JSON: built in Rust they are refused...
    let mut m = parse(&base("full")).unwrap();
    m.gain_bounds[7][1] = f64::INFINITY;
    let e = m.validate().unwrap_err();
    assert_field(&e, "gain_bounds");
    assert!(
        e.to_string().contains("k_omega") && e.to_string().contains("not finite"),
        "{e}"
    );
    m.gain_bounds[7] = [f64::NAN, 60.0];
    assert_field(&m.validate().unwrap_err(), "gain_bounds");
    // ...and in a file (Python's json.dump writes NaN / Infinity) the parse error names the field.
    let text = base("full")
        .to_string()
        .replacen("[200.0,600.0]", "[NaN,600.0]", 1);
    assert!(text.contains("NaN"));
    let e = ModelMetadata::from_json_str(&text, Path::new("nan.json")).unwrap_err();
    match &e {
        ModelError::Json { error, .. } => assert!(error.field.starts_with("gain_bounds"), "{e}"),
        e => panic!("expected a JSON error, got {e}"),
    }
}

#[test]
fn bad_default_weights() {
    let e = refusal(|v| {
        v["default_cost_weights"]
            .as_array_mut()
            .unwrap()
            .push(json!(1.0));
    });
    assert_field(&e, "default_cost_weights");
    let mut m = parse(&base("full")).unwrap();
    m.default_cost_weights[3] = f64::NAN;
    let e = m.validate().unwrap_err();
    assert_field(&e, "default_cost_weights");
    assert!(e.to_string().contains("mean_vel_err_m_s"), "{e}");
    let mut v = base("full");
    v["default_cost_weights"][0] = json!("one");
    match parse(&v).unwrap_err() {
        ModelError::Json { error, .. } => assert_eq!(error.field, "default_cost_weights[0]"),
        e => panic!("expected a JSON error, got {e}"),
    }
}

#[test]
fn missing_field_is_named() {
    let mut v = base("full");
    v.as_object_mut().unwrap().remove("horizon_steps");
    let e = parse(&v).unwrap_err();
    assert!(
        matches!(&e, ModelError::Json { error, .. } if error.msg.contains("horizon_steps")),
        "{e}"
    );
    let e = refusal(|v| v["onnx"] = json!(""));
    assert_field(&e, "onnx");
}

#[test]
fn optional_grad_onnx() {
    // tiny_full names its gradient graph; the path resolves next to the metadata file.
    let m = ModelMetadata::from_file(common::fixture("tiny_full.json")).unwrap();
    assert_eq!(m.grad_onnx.as_deref(), Some("tiny_full_grad.onnx"));
    assert!(!m.extra.contains_key("grad_onnx"));
    assert_eq!(
        m.grad_onnx_path(&common::fixture("tiny_full.json")),
        Some(common::fixture("tiny_full_grad.onnx"))
    );
    // Absent: fine (None), and it stays absent when serialised again.
    let m = ModelMetadata::from_file(common::fixture("tiny_notraj.json")).unwrap();
    assert_eq!(m.grad_onnx, None);
    assert_eq!(m.grad_onnx_path(Path::new("x/tiny_notraj.json")), None);
    assert!(serde_json::to_value(&m).unwrap().get("grad_onnx").is_none());
    // Empty or of the wrong type: refused, naming the field.
    let e = refusal(|v| v["grad_onnx"] = json!(" "));
    assert_field(&e, "grad_onnx");
    let mut v = base("full");
    v["grad_onnx"] = json!(3);
    let e = parse(&v).unwrap_err();
    assert!(
        matches!(&e, ModelError::Json { error, .. } if error.field == "grad_onnx"),
        "{e}"
    );
}

#[test]
fn optional_ensemble() {
    let ok = |v: &Value| parse(v).unwrap().validate().unwrap();
    let mut v = base("full");
    v["ensemble"] = json!({"members": ["a.json", "sub/b.json"], "kappa": 1.5});
    ok(&v);
    let m = parse(&v).unwrap();
    assert_eq!(
        m.ensemble_paths(Path::new("models/full.json")),
        vec![
            PathBuf::from("models/a.json"),
            PathBuf::from("models/sub/b.json")
        ]
    );
    assert!(base("full").get("ensemble").is_none());
    assert!(
        parse(&base("full"))
            .unwrap()
            .ensemble_paths(Path::new("m.json"))
            .is_empty()
    );
    for bad in [
        json!({"members": [], "kappa": 1.0}),
        json!({"members": [" "], "kappa": 1.0}),
        json!({"members": ["a.json"], "kappa": -1.0}),
    ] {
        let e = refusal(|v| v["ensemble"] = bad.clone());
        assert_field(&e, "ensemble");
    }
    // An unknown key or a missing κ is a JSON error naming the field.
    for bad in [
        json!({"members": ["a.json"], "kappa": 1.0, "kapa": 2.0}),
        json!({"members": ["a.json"]}),
    ] {
        let mut v = base("full");
        v["ensemble"] = bad;
        let e = parse(&v).unwrap_err();
        assert!(
            matches!(&e, ModelError::Json { error, .. } if error.field.starts_with("ensemble")),
            "{e}"
        );
    }
}

#[test]
fn optional_guard_and_the_guard_role() {
    let mut v = base("full");
    v["guard"] = json!({"model": "sub/g.json", "weight": 0.3, "description": "2 s"});
    let m = parse(&v).unwrap();
    m.validate().unwrap();
    assert_eq!(
        m.guard_path(Path::new("models/full.json")),
        Some(PathBuf::from("models/sub/g.json"))
    );
    assert_eq!(
        parse(&base("full"))
            .unwrap()
            .guard_path(Path::new("m.json")),
        None
    );
    for bad in [
        json!({"model": " ", "weight": 1.0}),
        json!({"model": "g.json", "weight": -0.1}),
    ] {
        let e = refusal(|v| v["guard"] = bad.clone());
        assert_field(&e, "guard");
    }
    // A guard's horizon is longer than the predictor's; a predictor's is exactly 100 steps.
    let as_guard = |v: &Value| parse(v).unwrap().validate_as(Role::Guard);
    let mut g = base("full");
    assert_field(&as_guard(&g).unwrap_err(), "horizon_steps");
    g["horizon_steps"] = json!(200);
    as_guard(&g).unwrap();
    assert_field(&parse(&g).unwrap().validate().unwrap_err(), "horizon_steps");
    g["horizon_steps"] = json!(10_001);
    assert_field(&as_guard(&g).unwrap_err(), "horizon_steps");
    // A guard names no guard of its own.
    g["horizon_steps"] = json!(200);
    g["guard"] = json!({"model": "g.json", "weight": 1.0});
    assert_field(&as_guard(&g).unwrap_err(), "guard");
    // The fixture guard loads as a guard and is refused as a predictor.
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_full_guard.json");
    Predictor::load_as(&fx, PredictorConfig::default(), Role::Guard).unwrap();
    assert!(Predictor::load(&fx).is_err());
}

fn tmp_json(name: &str, v: &Value) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("taco-model-metadata");
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

/// `Predictor::load` refuses bad metadata before touching ONNX Runtime.
#[test]
fn load_refuses_bad_metadata_files() {
    let mut v = base("full");
    v["lookahead_points"] = json!(11);
    let p = tmp_json("bad_lookahead.json", &v);
    match Predictor::load(&p).unwrap_err() {
        ModelError::Metadata { path, source } => {
            assert_eq!(path, p);
            assert_field(&source, "lookahead_points");
        }
        e => panic!("expected a metadata error, got {e}"),
    }
    // A missing ONNX file is an I/O error naming it.
    let v = base("full");
    let p = tmp_json("tiny_full.json", &v); // "onnx": "tiny_full.onnx" is not in the tmp dir
    match Predictor::load(&p).unwrap_err() {
        ModelError::Io { path, .. } => assert!(path.ends_with("tiny_full.onnx"), "{path:?}"),
        e => panic!("expected an I/O error, got {e}"),
    }
    match Predictor::load(Path::new("/nonexistent/model.json")).unwrap_err() {
        ModelError::Io { path, .. } => assert_eq!(path, Path::new("/nonexistent/model.json")),
        e => panic!("expected an I/O error, got {e}"),
    }
}

/// tiny_full.json turned into a multi-airframe model's metadata (layout + airframe ranges).
fn airframe_meta() -> Value {
    let mut v = base("full");
    let layout = ModelKind::FullAirframe.input_layout();
    v["name"] = json!("full_airframe");
    v["input_dim"] = json!(layout.len());
    v["input_layout"] = json!(layout);
    v["airframe_names"] = json!(taco_core::AIRFRAME_NAMES);
    let cf = taco_core::airframe::CRAZYFLIE.to_array();
    let hb = taco_core::airframe::HUMMINGBIRD.to_array();
    let bounds: Vec<[f64; 2]> = cf
        .iter()
        .zip(hb)
        .map(|(a, b)| [a.min(b), a.max(b)])
        .collect();
    v["airframe_bounds"] = json!(bounds);
    v
}

#[test]
fn multi_airframe_metadata_validates_and_states_its_airframes() {
    let m = parse(&airframe_meta()).unwrap();
    assert_eq!(m.validate(), Ok(ModelKind::FullAirframe));
    let b = m.airframe_box().unwrap();
    b.check(&taco_core::airframe::HUMMINGBIRD).unwrap();
    b.check(&taco_core::airframe::CRAZYFLIE).unwrap();
    let e = b
        .check(&taco_core::airframe::CRAZYFLIE_ROTORPY3)
        .unwrap_err();
    assert_eq!(e.field, "tau_m_s");
    // A single-airframe model states no airframes.
    assert!(parse(&base("full")).unwrap().airframe_box().is_none());
}

#[test]
fn multi_airframe_metadata_refusals_name_the_field() {
    type Edit = fn(&mut Value);
    let cases: [(&str, Edit); 5] = [
        ("airframe_bounds", |v| {
            v.as_object_mut().unwrap().remove("airframe_bounds");
        }),
        ("airframe_names", |v| {
            v["airframe_names"].as_array_mut().unwrap().swap(0, 1);
        }),
        ("airframe_bounds", |v| {
            v["airframe_bounds"].as_array_mut().unwrap().pop();
        }),
        ("airframe_bounds", |v| {
            v["airframe_bounds"][3] = json!([1.0, 0.5])
        }),
        ("input_layout", |v| {
            v["input_layout"].as_array_mut().unwrap().swap(81, 82);
        }),
    ];
    for (field, edit) in cases {
        let mut v = airframe_meta();
        edit(&mut v);
        let e = parse(&v).unwrap().validate().unwrap_err();
        assert_field(&e, field);
    }
    // Airframe ranges on a single-airframe model are a contradiction.
    let e = refusal(|v| v["airframe_bounds"] = airframe_meta()["airframe_bounds"].clone());
    assert_field(&e, "airframe_bounds");
}
