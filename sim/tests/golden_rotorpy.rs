//! Golden test: every scenario in `shared/reference/rotorpy/` (or `$TACO_REFERENCE_DIR`) is
//! rolled out and compared row by row with RotorPy's trace: position within 5 mm, reference
//! position and velocity within 1e-6 m (m/s).

use std::path::PathBuf;

use taco_sim::scenario::{Scenario, TRACE_COLUMNS};

fn reference_dir() -> PathBuf {
    if let Ok(d) = std::env::var("TACO_REFERENCE_DIR") {
        return PathBuf::from(d);
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    for cand in [
        root.join("shared/reference/rotorpy"),
        root.join("../shared/reference/rotorpy"),
    ] {
        if cand.is_dir() {
            return cand;
        }
    }
    panic!(
        "RotorPy reference traces not found: set TACO_REFERENCE_DIR or place shared/ beside the repository"
    );
}

fn read_csv(path: &std::path::Path) -> Vec<Vec<f64>> {
    let mut rdr = csv::Reader::from_path(path).unwrap();
    let header: Vec<String> = rdr.headers().unwrap().iter().map(str::to_owned).collect();
    assert_eq!(header, TRACE_COLUMNS, "columns of {}", path.display());
    rdr.records()
        .map(|r| {
            r.unwrap()
                .iter()
                .map(|v| v.parse::<f64>().unwrap())
                .collect()
        })
        .collect()
}

#[test]
fn reproduces_every_rotorpy_trace() {
    let dir = reference_dir();
    let mut n = 0;
    let mut scenarios: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    scenarios.sort();
    for json in scenarios
        .iter()
        .filter(|p| p.extension().is_some_and(|e| e == "json"))
    {
        let scenario = Scenario::from_json(&std::fs::read_to_string(json).unwrap()).unwrap();
        let expected = read_csv(&json.with_extension("csv"));
        let rows = scenario.rollout().unwrap();
        assert_eq!(rows.len(), expected.len(), "{}: row count", scenario.name);
        let (mut max_pos, mut max_ref) = (0.0f64, 0.0f64);
        for (row, exp) in rows.iter().zip(&expected) {
            assert!((row.t_s - exp[0]).abs() < 1e-9);
            for k in 0..3 {
                max_pos = max_pos.max((row.state.pos_world_m[k] - exp[1 + k]).abs());
                max_ref = max_ref.max((row.ref_pos_world_m[k] - exp[18 + k]).abs());
                max_ref = max_ref.max((row.ref_vel_world_m_s[k] - exp[21 + k]).abs());
            }
        }
        println!(
            "{}: max position error {:.3e} m, max reference error {:.3e}",
            scenario.name, max_pos, max_ref
        );
        assert!(
            max_pos <= 5e-3,
            "{}: position differs from RotorPy by {max_pos} m",
            scenario.name
        );
        assert!(
            max_ref <= 1e-6,
            "{}: reference differs from RotorPy by {max_ref}",
            scenario.name
        );
        n += 1;
    }
    assert!(
        n >= 3,
        "expected at least 3 reference scenarios in {}, found {n}",
        dir.display()
    );
}
