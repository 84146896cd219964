//! The crate's contract constants agree with taco-sim's dataset definitions.

use taco_model::contract::{
    DT_S, GAIN_NAMES, HORIZON_STEPS, LOOKAHEAD_DT_S, LOOKAHEAD_POINTS, NOTRAJ_INPUT_LAYOUT,
    OBS_DIM, OBS_NAMES, OUTPUT_NAMES,
};

#[test]
fn contract_matches_taco_sim() {
    assert_eq!(OUTPUT_NAMES, taco_sim::measures::MEASURE_NAMES);
    assert_eq!(LOOKAHEAD_POINTS, taco_sim::datagen::LOOKAHEAD_POINTS);
    assert_eq!(OBS_DIM, taco_sim::datagen::OBS_DIM);
    let cfg = taco_sim::datagen::DatagenConfig::default();
    assert_eq!(u64::from(HORIZON_STEPS), cfg.horizon_steps);
    assert_eq!(DT_S, cfg.dt_s);
    assert_eq!(LOOKAHEAD_DT_S, cfg.lookahead_dt_s);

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
    assert_eq!(names("pos_err"), NOTRAJ_INPUT_LAYOUT[18..]);
    assert_eq!(names("measures"), OUTPUT_NAMES);

    // The tiny fixtures use the simulator's gain bounds.
    let meta = taco_model::ModelMetadata::from_file(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_full.json"),
    )
    .unwrap();
    assert_eq!(meta.gain_bounds_array(), taco_sim::bench::GAIN_BOUNDS);
}
