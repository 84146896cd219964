//! The `taco-sim` binary, end to end: every subcommand on good and bad input.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn taco_sim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_taco-sim"))
        .args(args)
        .env_remove("RUST_BACKTRACE")
        .output()
        .unwrap()
}

fn tmp(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("taco-sim-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(name)
}

/// A file of the simulator's bundled data (sim/data).
fn data(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../sim/data")
        .join(name)
        .display()
        .to_string()
}

const SCENARIO: &str = r#"{
 "name": "cli_hover", "vehicle": {"preset": "crazyflie", "tau_m": 0.005}, "dt": 0.01, "duration": 0.5,
 "trajectory": {"type": "hover", "position": [0, 0, 1]},
 "gains": {"kp": [6.5, 6.5, 15.0], "kv": [4.0, 4.0, 9.0], "kR": 544.0, "kOmega": 46.64},
 "initial_state": {"position": [0.1, 0, 1], "velocity": [0, 0, 0], "quat_xyzw": [0, 0, 0, 1],
                   "body_rates": [0, 0, 0], "rotor_speeds": [1788.53, 1788.53, 1788.53, 1788.53]}
}"#;

#[test]
fn rollout_writes_the_reference_columns() {
    let scen = tmp("hover.json");
    std::fs::write(&scen, SCENARIO).unwrap();
    let out = tmp("hover.csv");
    let o = taco_sim(&[
        "rollout",
        scen.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let text = std::fs::read_to_string(&out).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        taco_sim::scenario::TRACE_COLUMNS.join(",")
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 51);
    assert_eq!(rows[0][1], 0.1);
    // The vehicle moves back towards the reference at x = 0.
    assert!(rows[50][1] < 0.1 && rows[50][1] > 0.0);
}

#[test]
fn rollout_names_the_bad_field() {
    let cases = [
        (
            SCENARIO.replace("\"crazyflie\"", "\"bumblebee\""),
            "vehicle.preset",
        ),
        (
            SCENARIO.replace("[0, 0, 0, 1]", "[0, 0, 0, 2]"),
            "initial_state.quat_xyzw",
        ),
        (
            SCENARIO.replace("\"kR\": 544.0", "\"kR\": -1.0"),
            "gains.k_r",
        ),
        (SCENARIO.replace("\"dt\": 0.01", "\"dt\": 0"), "dt"),
        (SCENARIO.replace("[0.1, 0, 1]", "[0.1, 0]"), "position"),
        (
            SCENARIO.replace(
                "\"position\": [0, 0, 1]}",
                "\"position\": [0, 0, 1], \"speed\": 3}",
            ),
            "speed",
        ),
    ];
    for (i, (text, field)) in cases.iter().enumerate() {
        let scen = tmp(&format!("bad{i}.json"));
        std::fs::write(&scen, text).unwrap();
        let o = taco_sim(&[
            "rollout",
            scen.to_str().unwrap(),
            "-o",
            tmp("bad.csv").to_str().unwrap(),
        ]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "case {i} accepted");
        assert!(
            err.contains(field),
            "case {i}: `{err}` does not name `{field}`"
        );
    }
}

#[test]
fn bench_reports_a_rate() {
    let o = taco_sim(&["bench", "--batch", "9", "--steps", "20", "--reps", "1"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(s.contains("vehicle-steps/s: median"), "{s}");
    let o = taco_sim(&["bench", "--batch", "0"]);
    assert!(!o.status.success());
}

#[test]
fn minsnap_then_fly_the_csv() {
    let csv = tmp("square.csv");
    let o = taco_sim(&[
        "minsnap",
        "--waypoint",
        "0,0,1",
        "--waypoint",
        "1,0,1",
        "--waypoint",
        "1,-1,1.2",
        "--waypoint",
        "0,-1,1",
        "--v-avg",
        "1.0",
        "-o",
        csv.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).starts_with("3 pieces"));
    let trace = tmp("square_trace.csv");
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        csv.to_str().unwrap(),
        "-o",
        trace.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    let mean: f64 = s
        .split("mean ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .parse()
        .unwrap();
    assert!(mean > 0.0 && mean < 0.2, "{s}");
    assert!(std::fs::read_to_string(trace).unwrap().lines().count() > 100);
    // Bad waypoint text is refused with the offending value.
    let o = taco_sim(&[
        "minsnap",
        "--waypoint",
        "0,0",
        "--waypoint",
        "1,0,1",
        "-o",
        csv.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("expected x,y,z"));
}

#[test]
fn fly_bundled_figure8() {
    let o = taco_sim(&["fly", "--trajectory", &data("figure8.csv")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("tracking error: mean"));
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        &data("figure8.csv"),
        "--gains",
        "1,2,3,4,5,6,7,nan",
    ]);
    assert!(!o.status.success());
}

/// The bundled figure-8 as other producers write it: uav_trajectories' trailing comma on every
/// line (header too), CRLF line ends and blank lines, lower-case `duration`, spaces and a BOM.
fn figure8_shapes() -> Vec<(&'static str, String)> {
    let text = std::fs::read_to_string(data("figure8.csv")).unwrap();
    let trailing: String = text.lines().map(|l| format!("{l},\n")).collect();
    let crlf: String = text
        .replacen("Duration", "duration", 1)
        .lines()
        .map(|l| format!("{l},\r\n\r\n"))
        .collect();
    let spaced = format!("\u{feff}{}", text.replace(',', " , "));
    vec![("trailing", trailing), ("crlf", crlf), ("spaced", spaced)]
}

/// What `fly` printed after the trajectory line (the tracking error).
fn tracking_line(o: &Output) -> String {
    let s = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "{s}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    s.lines()
        .find(|l| l.starts_with("tracking error"))
        .unwrap_or_else(|| panic!("{s}"))
        .to_string()
}

#[test]
fn fly_reads_trajectory_files_as_distributed_and_places_them() {
    let reference = tracking_line(&taco_sim(&["fly", "--trajectory", &data("figure8.csv")]));
    for (name, text) in figure8_shapes() {
        let path = tmp(&format!("figure8_{name}.csv"));
        std::fs::write(&path, text).unwrap();
        let p = path.to_str().unwrap();
        assert_eq!(
            tracking_line(&taco_sim(&["fly", "--trajectory", p])),
            reference,
            "{name}"
        );
        // Placed 1 m up and flown 1.5× slower: 1.5× as long, and a different flight.
        let o = taco_sim(&[
            "fly",
            "--trajectory",
            p,
            "--offset-m",
            "0.5,-0.5,1",
            "--time-scale",
            "1.5",
        ]);
        let moved = tracking_line(&o);
        assert_ne!(moved, reference, "{name}");
        let out = String::from_utf8_lossy(&o.stdout);
        assert!(out.contains("(8.67 s, "), "{out}");
    }
    // The offset moves the reference, so the trace starts there (the bundled file starts
    // 1 m up).
    let trace = tmp("figure8_up.csv");
    let fig8 = data("figure8.csv");
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        &fig8,
        "--offset-m",
        "0,0,1",
        "-o",
        trace.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    let text = std::fs::read_to_string(&trace).unwrap();
    let header: Vec<&str> = text.lines().next().unwrap().split(',').collect();
    let row: Vec<&str> = text.lines().nth(1).unwrap().split(',').collect();
    let z = header.iter().position(|h| *h == "ref_z").unwrap();
    assert!(
        (row[z].parse::<f64>().unwrap() - 2.0).abs() < 1e-9,
        "{}",
        row[z]
    );
    // Bad placements are refused, naming the flag.
    for (args, want) in [
        (&["--offset-m", "0,0"][..], "--offset-m"),
        (&["--offset-m", "0,nan,1"][..], "--offset-m"),
        (
            &["--time-scale", "0.1"][..],
            "time scale must be in 0.5 ..= 10",
        ),
        (
            &["--time-scale", "0.1", "--vehicles", "2"][..],
            "time scale",
        ),
    ] {
        let mut a = vec!["fly", "--trajectory", &fig8];
        a.extend(args);
        let o = taco_sim(&a);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{args:?}");
        assert!(err.contains(want), "{args:?}: {err}");
    }
}

#[test]
fn fly_plot_writes_an_svg() {
    let p = tmp("fly.svg");
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        &data("figure8.csv"),
        "--plot",
        p.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stdout).contains("plot ->"));
    let svg = std::fs::read_to_string(&p).unwrap();
    assert!(svg.starts_with("<svg") && svg.contains("top view") && svg.contains("gains"));
    let _ = std::fs::remove_file(&p);
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        &data("figure8.csv"),
        "--plot",
        "/nonexistent-dir/x.svg",
    ]);
    assert!(!o.status.success());
}

fn read_npy_f32(path: &Path) -> (Vec<u64>, Vec<f32>) {
    let bytes = std::fs::read(path).unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    let shape = npy.shape().to_vec();
    (shape, npy.into_vec::<f32>().unwrap())
}

#[test]
fn datagen_shards_concatenate_to_one_run() {
    let whole = tmp("ds_whole");
    let o = taco_sim(&[
        "datagen",
        "--samples",
        "300",
        "--seed",
        "5",
        "--out",
        whole.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let parts: Vec<PathBuf> = (0..3)
        .map(|i| {
            let dir = tmp(&format!("ds_part{i}"));
            let shard = format!("{i}/3");
            let o = taco_sim(&[
                "datagen",
                "--samples",
                "300",
                "--seed",
                "5",
                "--shard",
                &shard,
                "--out",
                dir.to_str().unwrap(),
                "--block",
                "37",
            ]);
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            dir
        })
        .collect();
    for name in [
        "gains.npy",
        "obs.npy",
        "lookahead.npy",
        "pos_err.npy",
        "measures.npy",
    ] {
        let (shape, all) = read_npy_f32(&whole.join(name));
        assert_eq!(shape[0], 300);
        let mut joined = Vec::new();
        for p in &parts {
            joined.extend(read_npy_f32(&p.join(name)).1);
        }
        assert_eq!(all, joined, "{name}: shards differ from the single run");
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whole.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["samples"], 300);
    assert_eq!(manifest["config"]["seed"], 5);
    assert_eq!(
        manifest["files"]["lookahead.npy"]["shape"],
        serde_json::json!([300, 21, 3])
    );
    let sha = manifest["files"]["gains.npy"]["sha256"].as_str().unwrap();
    assert_eq!(
        sha,
        taco_sim::dataset::sha256_file(&whole.join("gains.npy")).unwrap()
    );
    // Bad requests are refused with the offending option named.
    let o = taco_sim(&[
        "datagen",
        "--samples",
        "10",
        "--shard",
        "3/3",
        "--out",
        whole.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("shard"));
    let o = taco_sim(&[
        "datagen",
        "--samples",
        "10",
        "--speed",
        "2:1",
        "--out",
        whole.to_str().unwrap(),
    ]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("lo <= hi"));
    let o = taco_sim(&[
        "datagen",
        "--samples",
        "10",
        "--closed-loop-fraction",
        "1.5",
        "--out",
        whole.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && String::from_utf8_lossy(&o.stderr).contains("closed_loop_fraction")
    );
}

#[test]
fn datagen_closed_loop_states_are_recorded_and_sharded() {
    let args = |out: &Path, shard: &str| {
        taco_sim(&[
            "datagen",
            "--samples",
            "120",
            "--seed",
            "7",
            "--closed-loop-fraction",
            "0.5",
            "--shard",
            shard,
            "--out",
            out.to_str().unwrap(),
        ])
    };
    let whole = tmp("ds_cl_whole");
    let o = args(&whole, "0/1");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(whole.join("manifest.json")).unwrap())
            .unwrap();
    assert_eq!(manifest["config"]["closed_loop_fraction"], 0.5);
    let part = tmp("ds_cl_part");
    let o = args(&part, "1/2");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (_, all) = read_npy_f32(&whole.join("obs.npy"));
    let (_, second) = read_npy_f32(&part.join("obs.npy"));
    assert_eq!(&all[all.len() / 2..], &second[..]);
    // Without the flag the same seed gives other (perturbed) states.
    let plain = tmp("ds_cl_plain");
    let o = taco_sim(&[
        "datagen",
        "--samples",
        "120",
        "--seed",
        "7",
        "--out",
        plain.to_str().unwrap(),
    ]);
    assert!(o.status.success());
    assert_ne!(all, read_npy_f32(&plain.join("obs.npy")).1);
}

#[test]
fn client_commands_refuse_remote_targets() {
    for cmd in [
        &[
            "loadtest",
            "--server",
            "10.1.2.3:50051",
            "--duration-s",
            "1",
        ][..],
        &["latency", "--server", "http://example.com:50051"][..],
        &["fly", "--server", "192.168.0.9:50051"][..],
    ] {
        let o = taco_sim(cmd);
        assert!(!o.status.success(), "{cmd:?} accepted");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("--allow-remote"), "{cmd:?}: {err}");
    }
}

/// A loopback port nothing listens on.
fn closed_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[test]
fn fly_without_a_server_keeps_the_nominal_gains_and_counts_every_miss() {
    let nominal = taco_sim(&["fly", "--trajectory", &data("figure8.csv")]);
    assert!(nominal.status.success());
    let nominal = String::from_utf8_lossy(&nominal.stdout);
    let err_line = nominal.lines().nth(1).unwrap();
    let json = tmp("unreachable.json");
    let url = format!("127.0.0.1:{}", closed_port());
    let o = taco_sim(&[
        "fly",
        "--trajectory",
        &data("figure8.csv"),
        "--server",
        &url,
        "--vehicles",
        "2",
        "--json",
        json.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let s = String::from_utf8_lossy(&o.stdout);
    // Every tick of 5.78 s is a miss (unreachable, or skipped while backing off), and the
    // flight is exactly the nominal one.
    assert!(s.contains(&format!("vehicle 1: 5.78 s, {err_line}")), "{s}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for veh in v["vehicles"].as_array().unwrap() {
        let st = &veh["loop_stats"];
        assert_eq!(st["replies"], 0);
        assert!(st["unreachable"].as_u64().unwrap() >= 2, "{st}");
        let misses = ["late", "unreachable", "overloaded", "rejected", "skipped"]
            .iter()
            .map(|k| st[k].as_u64().unwrap())
            .sum::<u64>();
        assert_eq!(misses, 12, "{st}");
        assert_eq!(st["fallbacks"], 0, "already on nominal");
    }
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("gain request missed"),
        "misses are logged: {err}"
    );
}
