//! The model contract (taco-core's layout) agrees with what taco-sim writes into a dataset, and
//! the fixtures and shipped models with the shared vocabulary.

use taco_core::layout::{CONTROL_DT_S, HORIZON_STEPS, LOOKAHEAD_DT_S, OBS_NAMES, POS_ERR_NAMES};
use taco_core::measures::DEFAULT_COST_WEIGHTS;
use taco_core::{GAIN_NAMES, MEASURE_NAMES, ModelKind, TRAINING_GAIN_BOUNDS};

#[test]
fn datasets_use_the_contract_layout() {
    let cfg = taco_sim::datagen::DatagenConfig::default();
    assert_eq!(u64::from(HORIZON_STEPS), cfg.horizon_steps);
    assert_eq!(CONTROL_DT_S, cfg.dt_s);
    assert_eq!(LOOKAHEAD_DT_S, cfg.lookahead_dt_s);
    assert_eq!(TRAINING_GAIN_BOUNDS.0, cfg.gain_bounds);

    let layout = taco_sim::dataset::feature_layout();
    let names = |key: &str| -> Vec<String> {
        layout[key]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_str().unwrap().to_string())
            .collect()
    };
    assert_eq!(names("gains"), GAIN_NAMES);
    assert_eq!(names("obs"), OBS_NAMES);
    assert_eq!(names("pos_err"), POS_ERR_NAMES);
    assert_eq!(names("measures"), MEASURE_NAMES);
}

#[test]
fn models_use_the_shared_gain_box_and_weights() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"));
    // (metadata, kind, shipped)
    for (path, kind, shipped) in [
        (
            dir.join("tests/fixtures/tiny_full.json"),
            ModelKind::Full,
            false,
        ),
        (
            dir.join("tests/fixtures/tiny_notraj.json"),
            ModelKind::NoTraj,
            false,
        ),
        (dir.join("../full.json"), ModelKind::Full, true),
        (dir.join("../notraj.json"), ModelKind::NoTraj, true),
    ] {
        let meta = taco_model::ModelMetadata::from_file(&path).unwrap();
        assert_eq!(meta.validate().unwrap(), kind, "{}", path.display());
        assert_eq!(meta.gain_box(), TRAINING_GAIN_BOUNDS, "{}", path.display());
        if shipped {
            assert_eq!(
                meta.default_weights(),
                DEFAULT_COST_WEIGHTS,
                "{}",
                path.display()
            );
        }
    }
}
