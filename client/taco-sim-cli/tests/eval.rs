//! `taco-sim eval table2` against the real `taco-server` (started by eval itself from the
//! binary next to `taco-sim` or `$TACO_SERVER_BIN`, with the shipped models): a tiny run of
//! every set and method completes, writes results.json / results.csv / table.md, and is
//! reproducible.

use std::path::{Path, PathBuf};
use std::process::Command;

use taco_e2e::workspace_root;

fn server_bin() -> PathBuf {
    taco_e2e::server_bin(Path::new(env!("CARGO_BIN_EXE_taco-sim")))
}

fn run(out: &Path, methods: &str) -> serde_json::Value {
    assert!(
        std::env::var_os("ORT_DYLIB_PATH").is_some(),
        "ORT_DYLIB_PATH is unset: run the tests with scripts/test"
    );
    let o = Command::new(env!("CARGO_BIN_EXE_taco-sim"))
        .current_dir(workspace_root())
        .env("TACO_SERVER_BIN", server_bin())
        .args(["eval", "table2", "--trajectories", "1", "--seed", "3"])
        .args(["--methods", methods])
        // A generous reply delay: the round trip stays below it on a loaded test machine, so
        // every reply lands at the same control step in both runs.
        .args(["--latency-ms", "100", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    if methods.contains("full") {
        assert!(stdout.contains("| TACO (Full) |"), "{stdout}");
    }
    assert!(out.join("results.csv").exists() && out.join("table.md").exists());
    serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
}

/// A tiny table with every set and the server-backed methods completes with finite,
/// well-formed numbers, and a second run reproduces every cell bit for bit (replies land at
/// the modelled latency whatever the real round trip, and the server's answers are
/// deterministic for a seed).
#[test]
fn tiny_table2_runs_and_is_reproducible() {
    let dir = std::env::temp_dir().join(format!("taco-eval-{}", std::process::id()));
    let a = run(&dir.join("a"), "nominal,full,notraj");
    let b = run(&dir.join("b"), "nominal,full,notraj");
    let cells = a["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 3 * 5, "3 methods × 5 sets");
    for c in cells {
        let flights = c["flights"].as_array().unwrap();
        assert_eq!(flights.len(), 1);
        for f in flights {
            let e = f["mean_err_m"].as_f64().unwrap();
            assert!(e.is_finite() && e >= 0.0, "{f}");
            let d = f["duration_s"].as_f64().unwrap();
            assert!((6.0..=10.0).contains(&d), "{f}");
            if c["method"] != "nominal" {
                // One request per 0.5 s of flight (a crash ends the flight early).
                let min = if f["crashed"] == true { 1 } else { 12 };
                let requests = f["requests"].as_u64().unwrap();
                assert!(requests >= min, "{f}");
                assert!(f["misses"].as_u64().unwrap() <= requests, "{f}");
            }
        }
    }
    assert_eq!(a["timing"].as_array().unwrap().len(), 3);
    let cells = |v: &serde_json::Value| -> Vec<serde_json::Value> {
        v["cells"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                let mut c = c.clone();
                c.as_object_mut().unwrap().remove("wall_s");
                c
            })
            .collect()
    };
    assert_eq!(cells(&a).len(), 15);
    assert_eq!(cells(&a), cells(&b), "two runs differ");
    let _ = std::fs::remove_dir_all(&dir);
}

/// The oracle and MPC rows need no server: a tiny run is bit-reproducible, Oracle (Static) never does
/// worse than Nominal on a trajectory (its search starts from the nominal gains and keeps the
/// best flight), and the timing reports the rollouts spent.
#[test]
fn oracle_rows_are_reproducible_and_static_never_loses_to_nominal() {
    let dir = std::env::temp_dir().join(format!("taco-eval-oracle-{}", std::process::id()));
    let run = |out: &Path| -> serde_json::Value {
        let o = Command::new(env!("CARGO_BIN_EXE_taco-sim"))
            .current_dir(workspace_root())
            .args(["eval", "table2", "--trajectories", "2", "--seed", "5"])
            .args(["--sets", "minsnap-hard,zigzag"])
            .args(["--methods", "nominal,oracle-static,oracle-adaptive,mpc"])
            .args([
                "--oracle-static-evals",
                "36",
                "--oracle-adaptive-evals",
                "24",
            ])
            .args(["--out", out.to_str().unwrap()])
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&o.stdout);
        assert!(
            o.status.success(),
            "{stdout}\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        assert!(stdout.contains("| Oracle (Static) |"), "{stdout}");
        assert!(stdout.contains("closed-loop rollouts"), "{stdout}");
        assert!(
            stdout.contains("Paired") && stdout.contains("of 2) |"),
            "{stdout}"
        );
        assert!(
            stdout.contains("| MPC |") && stdout.contains("solve time per 10 ms control step"),
            "{stdout}"
        );
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
    };
    let strip = |v: &serde_json::Value| -> Vec<serde_json::Value> {
        v["cells"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                let mut c = c.clone();
                c.as_object_mut().unwrap().remove("wall_s");
                c
            })
            .collect()
    };
    let a = run(&dir.join("a"));
    let b = run(&dir.join("b"));
    assert_eq!(strip(&a), strip(&b), "two oracle runs differ");
    let cells = a["cells"].as_array().unwrap();
    assert_eq!(cells.len(), 4 * 2);
    let flights = |method: &str, set: &str| -> Vec<f64> {
        cells
            .iter()
            .find(|c| c["method"] == method && c["set"] == set)
            .unwrap()["flights"]
            .as_array()
            .unwrap()
            .iter()
            .map(|f| {
                if f["crashed"] == true {
                    f64::INFINITY
                } else {
                    f["mean_err_m"].as_f64().unwrap()
                }
            })
            .collect()
    };
    for set in ["minsnap-hard", "zigzag"] {
        for (o, n) in flights("oracle-static", set)
            .iter()
            .zip(flights("nominal", set))
        {
            assert!(*o <= n, "{set}: oracle {o} > nominal {n}");
        }
    }
    let timing = a["timing"].as_array().unwrap();
    let evals = |m: &str| {
        timing.iter().find(|t| t["method"] == m).unwrap()["oracle_evals"]
            .as_u64()
            .unwrap()
    };
    assert!(evals("oracle-static") >= 4 * 36);
    assert!(evals("oracle-adaptive") >= 4 * 12 * 24);
    assert_eq!(evals("nominal"), 0);
    let mpc = timing.iter().find(|t| t["method"] == "mpc").unwrap();
    assert!(mpc["mpc_solve_ms_mean"].as_f64().unwrap() > 0.0, "{mpc}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// `eval adapt` against the real server: every variant flies every trajectory, the adapted
/// variants call AdaptTrajectory (constraints kept to rounding), the others never do, and the
/// keypoint errors are finite.
#[test]
fn tiny_adaptation_experiment_runs() {
    assert!(
        std::env::var_os("ORT_DYLIB_PATH").is_some(),
        "ORT_DYLIB_PATH is unset: run the tests with scripts/test"
    );
    let out = std::env::temp_dir().join(format!("taco-eval-adapt-{}", std::process::id()));
    let o = Command::new(env!("CARGO_BIN_EXE_taco-sim"))
        .current_dir(workspace_root())
        .env("TACO_SERVER_BIN", server_bin())
        .args(["eval", "adapt", "--trajectories", "2", "--seed", "1"])
        .args(["--steps", "10", "--latency-ms", "100"])
        .args(["--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(stdout.contains("| Adapted, TACO gains |"), "{stdout}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let flights = v["flights"].as_array().unwrap();
    assert_eq!(flights.len(), 4 * 2);
    for f in flights {
        let adapted = f["variant"].as_str().unwrap().starts_with("adapted");
        let n = f["adaptations"].as_u64().unwrap();
        assert_eq!(n > 0, adapted, "{f}");
        assert_eq!(f["adapt_failures"], 0, "{f}");
        assert!(f["max_constraint_residual"].as_f64().unwrap() < 1e-9, "{f}");
        assert_eq!(f["keypoint_err_m"].as_array().unwrap().len(), 4, "{f}");
        assert!(
            f["mean_keypoint_err_m"].as_f64().unwrap().is_finite(),
            "{f}"
        );
        let taco = f["variant"].as_str().unwrap().ends_with("taco");
        assert_eq!(f["gain_requests"].as_u64().unwrap() > 0, taco, "{f}");
    }
    assert!(out.join("table.md").exists() && out.join("results.csv").exists());
    let _ = std::fs::remove_dir_all(&out);
}

/// `eval speeds` (Tables I and III) against the real server: 4 × 4 cells plus the nominal row,
/// and the static oracle tuned for a speed never does worse than nominal on that speed (its
/// search starts from the nominal gains).
#[test]
fn speeds_tables_run() {
    assert!(
        std::env::var_os("ORT_DYLIB_PATH").is_some(),
        "ORT_DYLIB_PATH is unset: run the tests with scripts/test"
    );
    let out = std::env::temp_dir().join(format!("taco-eval-speeds-{}", std::process::id()));
    let o = Command::new(env!("CARGO_BIN_EXE_taco-sim"))
        .current_dir(workspace_root())
        .env("TACO_SERVER_BIN", server_bin())
        .args(["eval", "speeds", "--oracle-static-evals", "48"])
        .args(["--latency-ms", "100", "--out", out.to_str().unwrap()])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(
        stdout.contains("Table I") && stdout.contains("Table III"),
        "{stdout}"
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap();
    let t1 = v["table1"].as_array().unwrap();
    assert_eq!(t1.len(), 4 + 16);
    assert_eq!(v["table3"].as_array().unwrap().len(), 16);
    let err = |tuned: Option<u64>, flown: u64| -> f64 {
        let e = t1
            .iter()
            .find(|e| e["tuned_for"].as_u64() == tuned && e["flown_on"] == flown)
            .unwrap();
        if e["crashed"] == true {
            f64::INFINITY
        } else {
            e["mean_err_m"].as_f64().unwrap()
        }
    };
    for j in 0..4 {
        assert!(err(Some(j), j) <= err(None, j), "speed {j}");
    }
    let schedules = v["taco_schedules"].as_array().unwrap();
    assert!(schedules.iter().all(|s| !s.as_array().unwrap().is_empty()));
    assert!(out.join("table1.md").exists() && out.join("table3.md").exists());
    let _ = std::fs::remove_dir_all(&out);
}

/// `--plot-dir` writes one SVG and one gain schedule per TACO flight, and recording them does
/// not change the flights (the same results as without it).
#[test]
fn plot_dir_writes_every_tuner_flight_and_changes_nothing() {
    let dir = std::env::temp_dir().join(format!("taco-eval-plot-{}", std::process::id()));
    let run = |out: &Path, plots: Option<&Path>| -> serde_json::Value {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_taco-sim"));
        cmd.current_dir(workspace_root())
            .env("TACO_SERVER_BIN", server_bin())
            .args(["eval", "table2", "--trajectories", "2", "--seed", "3"])
            .args(["--sets", "zigzag", "--methods", "nominal,full"])
            .args(["--latency-ms", "100", "--out", out.to_str().unwrap()]);
        if let Some(p) = plots {
            cmd.args(["--plot-dir", p.to_str().unwrap()]);
        }
        let o = cmd.output().unwrap();
        assert!(
            o.status.success(),
            "{}\n{}",
            String::from_utf8_lossy(&o.stdout),
            String::from_utf8_lossy(&o.stderr)
        );
        serde_json::from_str(&std::fs::read_to_string(out.join("results.json")).unwrap()).unwrap()
    };
    let plots = dir.join("plots");
    let with = run(&dir.join("a"), Some(&plots));
    let without = run(&dir.join("b"), None);
    let flights = |v: &serde_json::Value| v["cells"][1]["flights"].clone();
    assert_eq!(
        flights(&with),
        flights(&without),
        "plotting changed a flight"
    );
    for i in 0..2 {
        let svg = std::fs::read_to_string(plots.join(format!("full-zigzag-{i:02}.svg"))).unwrap();
        assert!(svg.starts_with("<svg") && svg.contains("gains"), "{i}");
        let csv =
            std::fs::read_to_string(plots.join(format!("full-zigzag-{i:02}.gains.csv"))).unwrap();
        let mut lines = csv.lines();
        assert_eq!(
            lines.next().unwrap(),
            format!("t_s,source,{}", taco_core::GAIN_NAMES.join(","))
        );
        let rows: Vec<Vec<&str>> = lines.map(|l| l.split(',').collect()).collect();
        // One applied answer per 0.5 s of a 6–10 s flight (fewer if it crashed).
        assert!(rows.len() >= 2, "{csv}");
        for r in &rows {
            assert_eq!(r.len(), 2 + 8, "{r:?}");
            assert!(r[2..].iter().all(|g| g.parse::<f64>().unwrap().is_finite()));
        }
    }
    assert!(
        !plots.join("nominal-zigzag-00.svg").exists(),
        "only TACO flights are plotted"
    );
    let _ = std::fs::remove_dir_all(&dir);
}
