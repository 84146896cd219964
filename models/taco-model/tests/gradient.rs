//! The gradient graph (`grad_onnx`, [`CostGradient`]) of tiny_full and the shipped Full model:
//! parity with PyTorch autograd, agreement with finite differences of the forward model, c
//! equal to the forward model's, and the refusals (no gradient graph, bad inputs).

use std::path::{Path, PathBuf};

use serde_json::{Value, json};
use taco_core::NUM_MEASURES;
use taco_model::{CostGrad, CostGradient, InputError, ModelError, Predictor, PredictorConfig};

mod common;

/// |c − c_torch| ≤ C_TOL · max(1, |c_torch|), as the forward parity tests (also for cost).
const C_TOL: f64 = common::PARITY_TOL;
/// |∂J/∂x − autograd| ≤ GRAD_TOL · (1 + max_j |autograd_j|) per row: float32 GEMMs accumulate
/// in different orders in ort and torch (measured ≤ 1.2e-5 over 8,752 rows of the shipped
/// model at export, ≤ 1e-7 for tiny_full).
const GRAD_TOL: f64 = 5e-5;

fn tiny_json() -> PathBuf {
    common::fixture("tiny_full.json")
}

fn shipped_json() -> PathBuf {
    common::manifest_dir().join("../full.json")
}

fn tiny_fixture() -> common::GradParity {
    common::read_grad_parity(&common::fixture("tiny_full_grad_parity.json"))
}

fn shipped_fixture() -> common::GradParity {
    common::read_grad_parity(&common::manifest_dir().join("../fixtures/full_grad_parity.json"))
}

/// The forward predictor and its gradient graph.
fn load_both(json: &Path) -> (Predictor, CostGradient) {
    let p = common::load(json);
    assert!(p.has_gradient(), "{}: no grad_onnx", json.display());
    let g = p
        .cost_gradient()
        .unwrap_or_else(|e| panic!("loading the gradient graph of {}: {e}", json.display()));
    (p, g)
}

fn scaled(got: f32, want: f64) -> f64 {
    (f64::from(got) - want).abs() / want.abs().max(1.0)
}

/// Checks `g` against a fixture; returns the worst scaled errors of (c, cost, dcost_dx).
fn check_grad_parity(g: &mut CostGradient, fix: &common::GradParity, what: &str) -> [f64; 3] {
    let d = g.input_dim();
    let rows = fix.inputs.len();
    assert_eq!(fix.input_dim, d, "{what}: fixture input_dim");
    assert_eq!(
        Path::new(&fix.model).file_name(),
        g.grad_onnx_path().file_name(),
        "{what}: the fixture was made for another ONNX file"
    );
    assert!(rows >= 8, "{what}: fixture has {rows} rows");
    for (name, n) in [
        ("w", fix.w.len()),
        ("c", fix.c.len()),
        ("cost", fix.cost.len()),
        ("dcost_dx", fix.dcost_dx.len()),
    ] {
        assert_eq!(n, rows, "{what}: fixture {name} rows");
    }
    let out = g
        .cost_grad(&fix.x_f32(), &fix.w_f32(), rows)
        .unwrap_or_else(|e| panic!("{what}: cost_grad: {e}"));
    assert_eq!(out.rows(), rows);
    assert_eq!(out.dcost_dx.len(), rows * d);
    let mut worst = [0.0f64; 3];
    for i in 0..rows {
        for k in 0..NUM_MEASURES {
            let e = scaled(out.c[i][k], fix.c[i][k]);
            assert!(
                e <= C_TOL,
                "{what}: row {i}, c[{k}]: ort {} vs torch {} ({e:.2e})",
                out.c[i][k],
                fix.c[i][k]
            );
            worst[0] = worst[0].max(e);
        }
        let e = scaled(out.cost[i], fix.cost[i]);
        assert!(
            e <= C_TOL,
            "{what}: row {i}, cost: ort {} vs torch {} ({e:.2e})",
            out.cost[i],
            fix.cost[i]
        );
        worst[1] = worst[1].max(e);
        let want = &fix.dcost_dx[i];
        assert_eq!(want.len(), d, "{what}: fixture dcost_dx row {i}");
        let scale = 1.0 + want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (j, (got, want)) in out.grad_row(i).iter().zip(want).enumerate() {
            let e = (f64::from(*got) - want).abs() / scale;
            assert!(
                e <= GRAD_TOL,
                "{what}: row {i}, dcost_dx[{j}] ({}): ort {got} vs autograd {want} \
                 (error / (1 + max|g|) = {e:.2e} > {GRAD_TOL:.0e})",
                taco_core::ModelKind::Full.input_layout()[j]
            );
            worst[2] = worst[2].max(e);
        }
    }
    worst
}

#[test]
fn tiny_full_grad_parity_with_autograd() {
    let (_, mut g) = load_both(&tiny_json());
    let [c, cost, dx] = check_grad_parity(&mut g, &tiny_fixture(), "tiny_full_grad");
    eprintln!("tiny_full_grad: worst scaled error c {c:.2e}, cost {cost:.2e}, dcost_dx {dx:.2e}");
}

#[test]
fn shipped_full_grad_parity_with_autograd() {
    let (_, mut g) = load_both(&shipped_json());
    let [c, cost, dx] = check_grad_parity(&mut g, &shipped_fixture(), "full_grad");
    eprintln!("full_grad: worst scaled error c {c:.2e}, cost {cost:.2e}, dcost_dx {dx:.2e}");
}

/// Central differences of J = Σₖ wₖ cₖ through the *forward* model (`predict`, f32), for
/// every row and every column in `cols`: `fd[row][n]` ≈ ∂J/∂x[row, cols[n]]. The step is
/// h = H · max(1, |x|), the exact f32 difference of the perturbed inputs is used.
fn finite_differences(p: &mut Predictor, x: &[f32], w: &[f32], cols: &[usize]) -> Vec<Vec<f64>> {
    const H: f64 = 3e-4;
    let d = p.input_dim();
    let rows = x.len() / d;
    let mut batch = Vec::with_capacity(2 * rows * cols.len() * d);
    let mut steps = Vec::with_capacity(rows * cols.len());
    for i in 0..rows {
        let row = &x[i * d..(i + 1) * d];
        for &j in cols {
            let h = H * f64::from(row[j].abs()).max(1.0);
            let (mut plus, mut minus) = (row.to_vec(), row.to_vec());
            plus[j] = (f64::from(row[j]) + h) as f32;
            minus[j] = (f64::from(row[j]) - h) as f32;
            steps.push(f64::from(plus[j]) - f64::from(minus[j]));
            batch.extend_from_slice(&plus);
            batch.extend_from_slice(&minus);
        }
    }
    let c = p.predict(&batch, batch.len() / d).expect("forward predict");
    let j_of = |c: &[f32; NUM_MEASURES], i: usize| -> f64 {
        (0..NUM_MEASURES)
            .map(|k| f64::from(w[i * NUM_MEASURES + k]) * f64::from(c[k]))
            .sum()
    };
    (0..rows)
        .map(|i| {
            (0..cols.len())
                .map(|n| {
                    let m = i * cols.len() + n;
                    (j_of(&c[2 * m], i) - j_of(&c[2 * m + 1], i)) / steps[m]
                })
                .collect()
        })
        .collect()
}

/// Relative L2 error and cosine of `fd` against the analytic gradient over (rows × cols).
fn agreement(fd: &[Vec<f64>], g: &CostGrad, cols: &[usize]) -> (f64, f64) {
    let (mut err2, mut an2, mut fd2, mut dot) = (0.0, 0.0, 0.0, 0.0);
    for (i, fd_row) in fd.iter().enumerate() {
        let grad = g.grad_row(i);
        for (n, &j) in cols.iter().enumerate() {
            let (a, f) = (f64::from(grad[j]), fd_row[n]);
            err2 += (f - a).powi(2);
            an2 += a * a;
            fd2 += f * f;
            dot += f * a;
        }
    }
    (err2.sqrt() / an2.sqrt(), dot / (an2.sqrt() * fd2.sqrt()))
}

/// The gradient graph agrees with finite differences of the forward model's cost.
///
/// The predictor is piecewise smooth only: every ReLU, the exp cap and the output clamp are
/// kinks, and a learned |position error|-like response has one at a zero lookahead (the hover
/// row of the shipped fixture). A central difference across a kink is the mean of the two
/// one-sided slopes, so single coordinates can disagree however small h is, and a large h
/// crosses many kinks (h = 1e-2·max(1, |x|) gives 8 % / 17 % relative L2 error on the lookahead
/// blocks of full / tiny_full, whose inputs vary on a centimetre scale). Hence the small step
/// (f32 rounding of c still ≪ the differences), aggregate checks over all rows, and per-coordinate
/// checks that tolerate a few kink hits. Measured (h = 3e-4·max(1, |x|)): relative L2 error
/// 0.6 % / 0.7 %, cosine 0.99998 / 0.99997 on the lookahead block.
fn check_against_finite_differences(json: &Path, fix: &common::GradParity, what: &str) {
    let (mut p, mut g) = load_both(json);
    let d = p.input_dim();
    let (x, w) = (fix.x_f32(), fix.w_f32());
    let rows = fix.inputs.len();
    let out = g.cost_grad(&x, &w, rows).unwrap();
    let all: Vec<usize> = (0..d).collect();
    let fd = finite_differences(&mut p, &x, &w, &all);
    let lookahead: Vec<usize> = (18..d).collect();
    let fd_la: Vec<Vec<f64>> = fd.iter().map(|r| r[18..].to_vec()).collect();
    let (rel_la, cos_la) = agreement(&fd_la, &out, &lookahead);
    let (rel_all, cos_all) = agreement(&fd, &out, &all);
    eprintln!(
        "{what}: finite differences vs dcost_dx over {rows} rows: lookahead block rel L2 \
         {rel_la:.4}, cosine {cos_la:.6}; all {d} columns rel L2 {rel_all:.4}, cosine {cos_all:.6}"
    );
    assert!(
        rel_la < 0.05 && cos_la > 0.999,
        "{what}: lookahead block: rel L2 {rel_la} (≥ 0.05) or cosine {cos_la} (≤ 0.999)"
    );
    assert!(
        rel_all < 0.05 && cos_all > 0.999,
        "{what}: all columns: rel L2 {rel_all} (≥ 0.05) or cosine {cos_all} (≤ 0.999)"
    );
    // Single coordinates: gains, observation and lookahead ones (not τ̄₀, which sits at the
    // |e| kink for the hover row). |fd − g| ≤ 2 % of the row's largest gradient entry + 2 %
    // of |g|; a ReLU kink may spoil a couple of the 16 × 7 pairs.
    let coords = [0usize, 6, 8, 14, 40, 59, 80];
    let mut bad = Vec::new();
    for (i, fd_row) in fd.iter().enumerate() {
        let grad = out.grad_row(i);
        let row_max = grad.iter().fold(0.0f64, |m, v| m.max(f64::from(v.abs())));
        for &j in &coords {
            let (a, f) = (f64::from(grad[j]), fd_row[j]);
            if (f - a).abs() > 0.02 * row_max + 0.02 * a.abs() {
                bad.push(format!(
                    "row {i}, {} : fd {f:.5e} vs dcost_dx {a:.5e} (row max {row_max:.3e})",
                    taco_core::ModelKind::Full.input_layout()[j]
                ));
            }
        }
    }
    assert!(
        bad.len() <= 2,
        "{what}: {} of {} coordinates disagree with finite differences:\n{}",
        bad.len(),
        rows * coords.len(),
        bad.join("\n")
    );
    if !bad.is_empty() {
        eprintln!("{what}: kink hits tolerated:\n{}", bad.join("\n"));
    }
}

#[test]
fn tiny_full_gradient_matches_finite_differences() {
    check_against_finite_differences(&tiny_json(), &tiny_fixture(), "tiny_full");
}

#[test]
fn shipped_full_gradient_matches_finite_differences() {
    check_against_finite_differences(&shipped_json(), &shipped_fixture(), "full");
}

/// c of the gradient graph is the forward model's c (same weights; the two ORT sessions fuse
/// and order their GEMMs independently, so equality is up to float rounding).
fn check_c_matches_forward(json: &Path, fix: &common::GradParity, what: &str) {
    let (mut p, mut g) = load_both(json);
    let d = p.input_dim();
    // The fixture rows, plus the same rows with shifted lookahead and gains.
    let mut x = fix.x_f32();
    let n0 = fix.inputs.len();
    for i in 0..n0 {
        let mut row = x[i * d..(i + 1) * d].to_vec();
        for (j, v) in row.iter_mut().enumerate() {
            *v *= if j < 8 { 0.9 } else { 1.0 };
            if j >= 18 {
                *v += 0.05 * ((i + j) % 5) as f32 - 0.1;
            }
        }
        x.extend_from_slice(&row);
    }
    let rows = 2 * n0;
    let weights = p.default_weights();
    let out = g.cost_grad_shared(&x, &weights, rows).unwrap();
    let c = p.predict(&x, rows).unwrap();
    let mut worst = 0.0f64;
    assert_eq!((out.c.len(), c.len()), (rows, rows));
    for (i, (cg, cf)) in out.c.iter().zip(&c).enumerate() {
        for (k, (a, b)) in cg.iter().zip(cf).enumerate() {
            let e = scaled(*a, f64::from(*b));
            assert!(
                e <= C_TOL,
                "{what}: row {i}, c[{k}]: gradient graph {a} vs forward {b} ({e:.2e})"
            );
            worst = worst.max(e);
        }
        let j = taco_core::cost(&weights, cf);
        let e = (f64::from(out.cost[i]) - j).abs() / j.abs().max(1.0);
        assert!(
            e <= C_TOL,
            "{what}: row {i}: cost {} vs wᵀc {j}",
            out.cost[i]
        );
    }
    eprintln!("{what}: gradient-graph c vs forward c over {rows} rows: worst scaled {worst:.2e}");
}

#[test]
fn tiny_full_grad_c_equals_forward_c() {
    check_c_matches_forward(&tiny_json(), &tiny_fixture(), "tiny_full");
}

#[test]
fn shipped_full_grad_c_equals_forward_c() {
    check_c_matches_forward(&shipped_json(), &shipped_fixture(), "full");
}

#[test]
fn load_routes_agree() {
    let fix = tiny_fixture();
    let (x, w, rows) = (fix.x_f32(), fix.w_f32(), fix.inputs.len());
    let (_, mut a) = load_both(&tiny_json());
    let mut b = CostGradient::load_with(tiny_json(), common::config()).unwrap();
    assert_eq!(b.grad_onnx_path(), common::fixture("tiny_full_grad.onnx"));
    assert_eq!(b.input_dim(), 81);
    assert_eq!(b.kind(), taco_core::ModelKind::Full);
    assert_eq!(
        a.cost_grad(&x, &w, rows).unwrap(),
        b.cost_grad(&x, &w, rows).unwrap()
    );
    // Batch of one = the same row of a batch (up to rounding), and zero rows are fine.
    let one = a
        .cost_grad(&x[81 * 3..81 * 4], &w[8 * 3..8 * 4], 1)
        .unwrap();
    let many = a.cost_grad(&x, &w, rows).unwrap();
    for (p, q) in one.grad_row(0).iter().zip(many.grad_row(3)) {
        assert!((p - q).abs() <= 1e-5 * q.abs().max(1.0), "{p} vs {q}");
    }
    let empty = a.cost_grad(&[], &[], 0).unwrap();
    assert_eq!((empty.rows(), empty.input_dim), (0, 81));
    assert!(empty.dcost_dx.is_empty() && empty.c.is_empty());
    // Shared weights = the same weights repeated.
    let wd = a.metadata().default_weights();
    let rep: Vec<f32> = (0..rows)
        .flat_map(|_| wd.iter().map(|v| *v as f32))
        .collect();
    assert_eq!(
        a.cost_grad_shared(&x, &wd, rows).unwrap(),
        a.cost_grad(&x, &rep, rows).unwrap()
    );
}

/// A copy of tiny_full.json in a temp dir (pointing at the fixture ONNX files by absolute
/// path), mutated.
fn tiny_full_variant(name: &str, mutate: impl FnOnce(&mut Value)) -> PathBuf {
    let text = std::fs::read_to_string(tiny_json()).unwrap();
    let mut v: Value = serde_json::from_str(&text).unwrap();
    v["onnx"] = json!(common::fixture("tiny_full.onnx").to_str().unwrap());
    v["grad_onnx"] = json!(common::fixture("tiny_full_grad.onnx").to_str().unwrap());
    mutate(&mut v);
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("taco-model-gradient");
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, v.to_string()).unwrap();
    p
}

#[test]
fn model_without_gradient_graph_is_a_clear_error() {
    // No grad_onnx field: the forward model loads and works, gradients are refused.
    let json = tiny_full_variant("no_grad.json", |v| {
        v.as_object_mut().unwrap().remove("grad_onnx");
    });
    let mut p = common::load(&json);
    assert!(!p.has_gradient());
    assert!(p.metadata().grad_onnx.is_none());
    assert_eq!(p.predict(&[0.5; 81], 1).unwrap().len(), 1);
    for err in [
        p.cost_gradient().unwrap_err(),
        CostGradient::load_with(&json, common::config()).unwrap_err(),
    ] {
        match &err {
            ModelError::NoGradient { path } => assert_eq!(path, &json),
            e => panic!("expected NoGradient, got {e}"),
        }
        let msg = err.to_string();
        assert!(
            msg.contains("grad_onnx") && msg.contains("no_grad.json"),
            "{msg}"
        );
    }
    // The No-Traj fixture has no gradient graph either.
    let nt = common::load(&common::fixture("tiny_notraj.json"));
    assert!(matches!(
        nt.cost_gradient(),
        Err(ModelError::NoGradient { .. })
    ));
    // A grad_onnx that names a missing file is an I/O error naming it.
    let json = tiny_full_variant("missing_grad.json", |v| {
        v["grad_onnx"] = json!("/nonexistent/tiny_full_grad.onnx")
    });
    let p = common::load(&json);
    assert!(p.has_gradient());
    match p.cost_gradient() {
        Err(ModelError::Io { path, .. }) => assert!(path.ends_with("tiny_full_grad.onnx")),
        other => panic!("expected an I/O error, got {other:?}"),
    }
    // A grad_onnx that names a forward graph is refused by its signature.
    let json = tiny_full_variant("forward_as_grad.json", |v| {
        v["grad_onnx"] = json!(common::fixture("tiny_full.onnx").to_str().unwrap())
    });
    match CostGradient::load_with(&json, common::config()) {
        Err(ModelError::OnnxMismatch {
            what,
            expected,
            found,
            ..
        }) => {
            assert_eq!(what, "gradient graph inputs");
            assert!(
                expected.contains("\"w\"") && !found.contains("\"w\""),
                "{found}"
            );
        }
        other => panic!("expected OnnxMismatch, got {other:?}"),
    }
    // The config is checked as for the forward model.
    let json = tiny_full_variant("bad_config.json", |_| {});
    assert!(matches!(
        CostGradient::load_with(
            &json,
            PredictorConfig {
                max_batch: 0,
                ..common::config()
            }
        ),
        Err(ModelError::Config(_))
    ));
}

#[test]
fn gradient_input_validation() {
    let mut g = CostGradient::load_with(
        tiny_json(),
        PredictorConfig {
            max_batch: 4,
            ..common::config()
        },
    )
    .unwrap();
    let x = vec![0.5f32; 81 * 2];
    let w = vec![1.0f32; 8 * 2];
    assert_eq!(g.cost_grad(&x, &w, 2).unwrap().rows(), 2);

    // Wrong x length: the forward model's error.
    assert!(matches!(
        g.cost_grad(&x[..161], &w, 2).unwrap_err(),
        ModelError::Input(InputError::Length {
            rows: 2,
            input_dim: 81,
            expected: 162,
            found: 161
        })
    ));
    // Wrong w length.
    let e = g.cost_grad(&x, &w[..15], 2).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::Input(InputError::WeightsLength {
                rows: 2,
                expected: 16,
                found: 15
            })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("cost-weight length 15"), "{e}");
    assert!(g.cost_grad(&x, &w, 1).is_err());

    // NaN in x, named by row, column and feature.
    let mut bad = x.clone();
    bad[81 + 20] = f32::NAN;
    let e = g.cost_grad(&bad, &w, 2).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::Input(InputError::NonFinite {
                row: 1,
                column: 20,
                ref feature,
                ..
            }) if feature == "tau0_z"
        ),
        "{e}"
    );
    // Infinite weight, named by row, column and measure.
    let mut bad_w = w.clone();
    bad_w[8 + 7] = f32::INFINITY;
    let e = g.cost_grad(&x, &bad_w, 2).unwrap_err();
    assert!(
        matches!(
            e,
            ModelError::Input(InputError::NonFiniteWeight {
                row: 1,
                column: 7,
                measure: "terminal_pos_err_m",
                ..
            })
        ),
        "{e}"
    );
    assert!(e.to_string().contains("terminal_pos_err_m"), "{e}");
    let mut bad_shared = [1.0f64; 8];
    bad_shared[2] = f64::NAN;
    assert!(matches!(
        g.cost_grad_shared(&x, &bad_shared, 2).unwrap_err(),
        ModelError::Input(InputError::NonFiniteWeight { column: 2, .. })
    ));

    // More rows than max_batch.
    let big = vec![0.5f32; 81 * 5];
    for e in [
        g.cost_grad(&big, &[1.0; 40], 5).unwrap_err(),
        g.cost_grad_shared(&big, &[1.0; 8], 5).unwrap_err(),
    ] {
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
    }
    assert_eq!(
        g.cost_grad(&big[..81 * 4], &[1.0; 32], 4).unwrap().rows(),
        4
    );
}

#[test]
fn cost_gradient_is_send_and_sync() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<CostGradient>();
}
