//! Golden test: every scenario in `shared/reference/rotorpy/` (or `$TACO_REFERENCE_DIR`) and in
//! `shared/reference/rotorpy-airframes/` (the Hummingbird and Crazyflie Brushless presets; or
//! `$TACO_AIRFRAMES_REFERENCE_DIR`) is rolled out and compared row by row with RotorPy's trace:
//! position within 5 mm, reference position and velocity within 1e-6 m (m/s).

use std::path::PathBuf;

use taco_sim::scenario::{Scenario, TRACE_COLUMNS};

fn reference_dir() -> PathBuf {
    shared_reference("TACO_REFERENCE_DIR", "rotorpy")
}

fn shared_reference(env: &str, name: &str) -> PathBuf {
    if let Ok(d) = std::env::var(env) {
        return PathBuf::from(d);
    }
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    for cand in [
        root.join("shared/reference").join(name),
        root.join("../shared/reference").join(name),
    ] {
        if cand.is_dir() {
            return cand;
        }
    }
    panic!(
        "RotorPy reference traces `{name}` not found: set {env} or place shared/ beside the repository"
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
    reproduces_every_trace_in(&reference_dir(), 3);
}

#[test]
fn reproduces_every_rotorpy_airframe_trace() {
    reproduces_every_trace_in(
        &shared_reference("TACO_AIRFRAMES_REFERENCE_DIR", "rotorpy-airframes"),
        2,
    );
}

fn reproduces_every_trace_in(dir: &std::path::Path, min_scenarios: usize) {
    let mut n = 0;
    let mut scenarios: Vec<_> = std::fs::read_dir(dir)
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
        n >= min_scenarios,
        "expected at least {min_scenarios} reference scenarios in {}, found {n}",
        dir.display()
    );
}

/// Scenarios harsher than the three reference ones (fast MinSnap, stiff and soft gains, large
/// initial attitude and rate errors, RotorPy 3.0's slow motor, a Lissajous, the Hummingbird and
/// the Crazyflie Brushless): the default
/// integrator must agree with a converged solution (RK4, 16 substeps, which is what RotorPy's
/// rtol-1e-10 traces are) within half the 5 mm budget, so that other scenarios of the reference
/// schema reproduce RotorPy too. Measured: 0.34, 0.11, 0.04 and 1.7 mm.
#[test]
fn default_integrator_is_converged_on_harsh_scenarios() {
    use std::sync::Arc;
    use taco_sim::dynamics::{Integrator, Model};
    use taco_sim::scenario::rollout_trace;

    let base = r#"{"name": "NAME", "vehicle": {"preset": "PRESET", "tau_m": TAU}, "dt": 0.01, "duration": 6.0,
        "gains": {"kp": KP, "kv": KV, "kR": KR, "kOmega": KW},
        "initial_state": {"position": P0, "velocity": [0.5, -0.3, 0.2], "quat_xyzw": Q0,
                          "body_rates": W0, "rotor_speeds": ROTORS},
        "trajectory": TRAJ}"#;
    let q30 = "[0.2588190451, 0, 0, 0.9659258263]";
    let fast = r#"{"type": "minsnap", "waypoints": [[0,0,1],[1.5,1,1.3],[3,-0.5,0.8],[1,-2,1.6],[-0.5,-0.5,1]], "v_avg": 2.5}"#;
    let liss = r#"{"type": "lissajous2d", "A": 1.0, "B": 0.8, "a": 2.5, "b": 1.8, "delta": 0.5, "x_offset": 0, "y_offset": 0, "height": 1.0}"#;
    let circle = r#"{"type": "circle", "center": [0,0,1], "radius": [1.2,0.8,0.3], "freq_hz": [0.4,0.4,0.2]}"#;
    let cases = [
        (
            "fast_stiff",
            "crazyflie",
            "0.005",
            "[20, 20, 30]",
            "[8, 8, 12]",
            "600",
            "60",
            "[0,0,1]",
            q30,
            "[3, -2, 1]",
            fast,
        ),
        (
            "fast_soft",
            "crazyflie",
            "0.005",
            "[3, 3, 5]",
            "[1, 1, 2]",
            "200",
            "30",
            "[0,0,1]",
            "[0,0,0,1]",
            "[0,0,0]",
            fast,
        ),
        (
            "liss_slow_motor",
            "crazyflie",
            "0.072",
            "[6.5, 6.5, 15]",
            "[4, 4, 9]",
            "310",
            "57",
            "[1,0,1]",
            q30,
            "[1, 1, 0]",
            liss,
        ),
        (
            "hummingbird_fast",
            "hummingbird",
            "0.005",
            "[10, 10, 20]",
            "[5, 5, 9]",
            "544",
            "46.64",
            "[0,0,1]",
            q30,
            "[2, -1, 0.5]",
            fast,
        ),
        (
            "brushless_circle_stiff",
            "crazyflie_brushless",
            "0.05",
            "[15, 15, 25]",
            "[6, 6, 10]",
            "450",
            "45",
            "[1.2,0,1]",
            q30,
            "[3, 3, -2]",
            circle,
        ),
        (
            "circle_rates",
            "crazyflie",
            "0.005",
            "[12, 12, 20]",
            "[5, 5, 7]",
            "450",
            "45",
            "[1.2,0,1]",
            q30,
            "[4, 4, -3]",
            circle,
        ),
    ];
    for (name, preset, tau, kp, kv, kr, kw, p0, q0, w0, traj) in cases {
        let text = base
            .replace("NAME", name)
            .replace("PRESET", preset)
            .replace("TAU", tau)
            .replace("KP", kp)
            .replace("KV", kv)
            .replace("KR", kr)
            .replace("KW", kw)
            .replace("P0", p0)
            .replace("Q0", q0)
            .replace("W0", w0)
            .replace("TRAJ", traj)
            .replace(
                "ROTORS",
                match preset {
                    "hummingbird" => "[420, 500, 450, 480]",
                    _ => "[1500, 2000, 1700, 1900]",
                },
            );
        let sc = Scenario::from_json(&text).unwrap();
        let traj = Arc::new(sc.build_trajectory().unwrap());
        let fine = Model::new(sc.params().unwrap(), sc.dt, 16)
            .unwrap()
            .with_integrator(Integrator::Rk4);
        let truth = rollout_trace(
            fine,
            sc.initial_vehicle_state(),
            sc.gains,
            traj.clone(),
            sc.steps(),
        );
        let rows = sc.rollout().unwrap();
        assert_eq!(
            rows.len(),
            truth.len(),
            "{name}: crashed in one integration and not the other"
        );
        assert_eq!(rows.len() as u64, sc.steps() + 1, "{name} crashed");
        let max = rows
            .iter()
            .zip(&truth)
            .flat_map(|(a, b)| {
                (0..3).map(move |k| (a.state.pos_world_m[k] - b.state.pos_world_m[k]).abs())
            })
            .fold(0.0f64, f64::max);
        println!("{name}: default integrator vs converged: max position difference {max:.3e} m");
        assert!(max < 2.5e-3, "{name}: {max} m");
    }
}
