//! The gain proposal contract (taco-proposal/1, models/train/proposal.py): parity of the tiny
//! fixture and of the shipped models/full_proposal and models/full_airframe_proposal with their
//! PyTorch outputs, and refusal of proposals that do not fit their predictor.

use std::path::{Path, PathBuf};

use serde_json::Value;
use taco_model::{ModelError, Predictor, Proposer};

mod common;

/// |g − g_torch| ≤ TOL · max(1, |g_torch|) (gains are O(1)–O(500); f32 MLP).
const TOL: f64 = 1e-4;

struct Parity {
    inputs: Vec<Vec<f32>>,
    outputs: Vec<Vec<Vec<f32>>>,
    heads: usize,
}

fn read_parity(path: &Path) -> Parity {
    let v: Value = serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let f32s = |r: &Value| -> Vec<f32> {
        r.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    Parity {
        inputs: v["inputs"].as_array().unwrap().iter().map(f32s).collect(),
        outputs: v["outputs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_array().unwrap().iter().map(f32s).collect())
            .collect(),
        heads: v["heads"].as_u64().unwrap() as usize,
    }
}

fn check(p: &mut Proposer, parity: &Parity, bounds: &[[f64; 2]], what: &str) -> f64 {
    assert_eq!(p.heads(), parity.heads, "{what}: heads");
    let x: Vec<f32> = parity.inputs.concat();
    let g = p.propose(&x, parity.inputs.len()).unwrap();
    assert_eq!(g.len(), parity.inputs.len() * p.heads());
    let mut worst = 0.0f64;
    for (r, heads) in parity.outputs.iter().enumerate() {
        for (k, want) in heads.iter().enumerate() {
            let got = g[r * p.heads() + k];
            for (j, (a, b)) in got.iter().zip(want).enumerate() {
                let err = f64::from((a - b).abs()) / f64::from(b.abs()).max(1.0);
                assert!(
                    err <= TOL,
                    "{what}: row {r} head {k} gain {j}: {a} vs torch {b}"
                );
                worst = worst.max(err);
                let [lo, hi] = bounds[j];
                assert!(
                    (lo as f32..=hi as f32).contains(a),
                    "{what}: gain {j} = {a} outside [{lo}, {hi}]"
                );
            }
        }
    }
    worst
}

fn load_pair(model: &Path) -> (Predictor, Proposer) {
    let predictor = common::load(model);
    let path = predictor
        .metadata()
        .proposal_model_path(predictor.json_path())
        .expect("the model names a proposal");
    let proposer = Proposer::load_for(&path, &predictor, &common::config()).unwrap();
    (predictor, proposer)
}

#[test]
fn tiny_proposal_matches_pytorch() {
    let (predictor, mut p) = load_pair(&common::fixture("tiny_cascade.json"));
    let parity = read_parity(&common::fixture("tiny_proposal_parity.json"));
    let worst = check(&mut p, &parity, &predictor.metadata().gain_bounds, "tiny");
    eprintln!("tiny_proposal: worst relative error {worst:.2e}");
    // One row alone gives the same as in the batch.
    let one = p.propose(&parity.inputs[3], 1).unwrap();
    let all = p
        .propose(&parity.inputs.concat(), parity.inputs.len())
        .unwrap();
    assert_eq!(one[..], all[3 * p.heads()..4 * p.heads()]);
}

/// More rows than `max_batch`: `propose` refuses them, `propose_chunked` runs them in chunks
/// with the same proposals as one big batch.
#[test]
fn chunked_proposals_match_one_batch() {
    let (predictor, mut whole) = load_pair(&common::fixture("tiny_cascade.json"));
    let parity = read_parity(&common::fixture("tiny_proposal_parity.json"));
    let path = predictor
        .metadata()
        .proposal_model_path(predictor.json_path())
        .unwrap();
    let small = taco_model::PredictorConfig {
        max_batch: 3,
        ..common::config()
    };
    let mut p = Proposer::load_for(&path, &predictor, &small).unwrap();
    let n = parity.inputs.len();
    assert!(n > 3, "the parity set has {n} rows");
    let x = parity.inputs.concat();
    assert!(p.propose(&x, n).is_err(), "more than max_batch rows");
    assert_eq!(
        p.propose_chunked(&x, n).unwrap(),
        whole.propose(&x, n).unwrap()
    );
}

/// The shipped proposals: the Full model's and the multi-airframe model's (issue 16), each named
/// by its predictor's metadata and matching its PyTorch outputs inside the predictor's bounds.
#[test]
fn shipped_proposals_match_pytorch() {
    let dir = common::manifest_dir().join("..");
    for (model, proposal) in [
        ("full", "full_proposal"),
        ("full_airframe", "full_airframe_proposal"),
    ] {
        let (predictor, mut p) = load_pair(&dir.join(format!("{model}.json")));
        assert_eq!(
            predictor.metadata().proposal_model.as_deref(),
            Some(format!("{proposal}.json").as_str()),
            "{model}.json names its proposal"
        );
        let parity = read_parity(&dir.join(format!("fixtures/{proposal}_parity.json")));
        let worst = check(
            &mut p,
            &parity,
            &predictor.metadata().gain_bounds,
            &format!("shipped {proposal}"),
        );
        eprintln!(
            "{proposal}: {} rows × {} heads, worst relative error {worst:.2e}",
            parity.inputs.len(),
            p.heads()
        );
    }
}

#[test]
fn bad_inputs_are_refused_with_the_feature_named() {
    let (_, mut p) = load_pair(&common::fixture("tiny_cascade.json"));
    let d = p.input_dim();
    let mut x = vec![0.5f32; 2 * d];
    x[d + 74] = f32::NAN;
    let e = p.propose(&x, 2).unwrap_err().to_string();
    assert!(e.contains("w_mean_abs_pos_err_y_m"), "{e}");
    let e = p.propose(&x[..d - 1], 1).unwrap_err().to_string();
    assert!(e.contains("input length"), "{e}");
    assert!(p.propose(&[], 0).unwrap().is_empty());
}

/// A copy of the tiny proposal (and its ONNX file) with `edit` applied to its metadata.
fn edited(tag: &str, edit: impl FnOnce(&mut Value)) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("taco-proposal-{tag}"));
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::copy(
        common::fixture("tiny_proposal.onnx"),
        dir.join("tiny_proposal.onnx"),
    )
    .unwrap();
    let mut v: Value = serde_json::from_str(
        &std::fs::read_to_string(common::fixture("tiny_proposal.json")).unwrap(),
    )
    .unwrap();
    edit(&mut v);
    let path = dir.join("tiny_proposal.json");
    std::fs::write(&path, serde_json::to_string_pretty(&v).unwrap()).unwrap();
    path
}

#[test]
fn proposals_that_do_not_fit_their_predictor_are_refused() {
    let predictor = common::load(&common::fixture("tiny_cascade.json"));
    let refused = |path: PathBuf| match Proposer::load_for(&path, &predictor, &common::config()) {
        Err(ModelError::Metadata { source, .. }) => source.field(),
        Err(other) => panic!("expected a metadata error, got {other}"),
        Ok(_) => panic!("{} was accepted", path.display()),
    };
    // Trained through another F̂ (the sha256 of the predictor's ONNX file differs).
    let other = edited("sha", |v| {
        v["predictor"]["onnx_sha256"] = "00".repeat(32).into()
    });
    assert_eq!(refused(other), "predictor.onnx_sha256");
    let bounds = edited("bounds", |v| v["gain_bounds"][6][1] = 700.0.into());
    assert_eq!(refused(bounds), "gain_bounds");
    let layout = edited("layout", |v| v["input_layout"][80] = "w_extra".into());
    assert_eq!(refused(layout), "input_layout");
    let heads = edited("heads", |v| v["heads"] = 0.into());
    assert_eq!(refused(heads), "heads");
    let format = edited("format", |v| v["format"] = "taco-model/1".into());
    assert_eq!(refused(format), "format");
    // A head count that the graph does not have: the ONNX signature check.
    let more = edited("more-heads", |v| v["heads"] = 3.into());
    let e = Proposer::load_for(&more, &predictor, &common::config()).unwrap_err();
    assert!(matches!(e, ModelError::OnnxMismatch { .. }), "{e}");
}
