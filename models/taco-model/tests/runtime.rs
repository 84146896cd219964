//! A missing ONNX Runtime library is an error, not a panic (own test binary: the library is
//! loaded once per process).

use std::path::Path;

use taco_model::{ModelError, Predictor, PredictorConfig};

mod common;

#[test]
fn missing_library_is_an_error_then_a_good_path_works() {
    let cfg = PredictorConfig {
        dylib_path: Some("/nonexistent/libonnxruntime.so.1.32.0".into()),
        ..PredictorConfig::default()
    };
    match Predictor::load_with(common::fixture("tiny_full.json"), cfg) {
        Err(e @ ModelError::Runtime { .. }) => {
            let msg = e.to_string();
            assert!(
                msg.contains("/nonexistent/") && msg.contains("ORT_DYLIB_PATH"),
                "{msg}"
            );
        }
        Err(e) => panic!("expected a runtime error, got {e}"),
        Ok(_) => panic!("loaded with a nonexistent ONNX Runtime library"),
    }
    // Retrying with the real library succeeds.
    let mut p = common::load(&common::fixture("tiny_full.json"));
    let parity = common::read_parity(&common::fixture("tiny_full_parity.json"));
    common::check_parity(&mut p, &parity, "tiny_full after a failed load");
    assert!(Path::new(&parity.model).ends_with("tiny_full.onnx"));
}
