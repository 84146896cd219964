//! `scripts/pool_table2.py`, the tool behind docs/results.md's pooled multi-seed tables, on
//! synthetic `eval table2 --out` folders whose pooled line is worked out by hand below.

use std::path::{Path, PathBuf};
use std::process::Command;

const HEADER: &str = "method,set,trajectory,duration_s,mean_err_m,rms_err_m,max_err_m,crashed,requests,applied,misses,fallbacks";

/// A MinSnap flight: trajectory, mean error (m), crashed.
type Flight = (u32, f64, bool);

/// Nominal's flights on the two seeds of the test (10: three trajectories, 11: one); every run
/// of a seed shares them.
const SEEDS: [u64; 2] = [10, 11];
const NOMINAL: [&[Flight]; 2] = [
    &[(0, 0.3, false), (1, 0.1, false), (2, 0.5, false)],
    &[(0, 0.2, false)],
];

/// One table2 output folder per seed of [`SEEDS`]: `results.json` with the seed, `results.csv`
/// with Nominal's flights and TACO (Full)'s `full[i]`.
fn runs(dir: &Path, name: &str, full: [&[Flight]; 2]) -> [PathBuf; 2] {
    std::array::from_fn(|i| {
        let seed = SEEDS[i];
        let d = dir.join(format!("{name}_s{seed}"));
        std::fs::create_dir_all(&d).unwrap();
        std::fs::write(
            d.join("results.json"),
            format!("{{\"config\": {{\"seed\": {seed}}}}}"),
        )
        .unwrap();
        let mut csv = format!("{HEADER}\n");
        let flights = NOMINAL[i].iter().map(|f| ("nominal", f));
        for (method, (t, err, crashed)) in flights.chain(full[i].iter().map(|f| ("full", f))) {
            csv.push_str(&format!(
                "{method},minsnap,{t},8.0,{err},{err},{err},{crashed},16,16,0,0\n"
            ));
        }
        std::fs::write(d.join("results.csv"), csv).unwrap();
        d
    })
}

fn pool(args: &[String]) -> std::process::Output {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scripts/pool_table2.py");
    Command::new("python3")
        .arg(script)
        .args(args)
        .output()
        .expect("python3 runs")
}

fn join(dirs: &[PathBuf]) -> String {
    dirs.iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join(",")
}

#[test]
fn pooled_line_matches_the_hand_count() {
    let tmp = std::env::temp_dir().join(format!("taco-pool-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    // Seed 10: the baseline crashes on trajectory 2; the candidate flies it, and is worse
    // than Nominal on trajectory 1. Seed 11: the candidate crashes where Nominal survives.
    let base = runs(
        &tmp,
        "base",
        [
            &[(0, 0.10, false), (1, 0.20, false), (2, 9.0, true)],
            &[(0, 0.1, false)],
        ],
    );
    let cand = runs(
        &tmp,
        "cand",
        [
            &[(0, 0.05, false), (1, 0.30, false), (2, 0.40, false)],
            &[(0, 7.0, true)],
        ],
    );
    let out = pool(&[join(&base), join(&cand)]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let lines: Vec<&str> = stdout.lines().collect();
    assert!(lines[0].starts_with("seeds [10, 11]"), "{stdout}");
    assert!(lines[1].ends_with("| crashes | crash* | worse | seeds ≤ base crashes |"));
    // The baseline against itself: 1 crash (Nominal survives it), worse on trajectory 1.
    let unflown = "— (0) | — (0) | — (0) | — (0)";
    assert!(
        lines[3].ends_with(&format!("| +0.0 % (1) | {unflown} | 1 | 1 | 1 | 2 of 2 |")),
        "{stdout}"
    );
    // Paired over seed 10's trajectories 0 and 1: (0.05 + 0.30) / (0.10 + 0.20) − 1 = +16.7 %;
    // seed 11's crash is the candidate's only one, a crash*, and makes seed 11 fail the
    // per-seed check (1 crash against 0).
    assert!(
        lines[4].ends_with(&format!("| +16.7 % (1) | {unflown} | 1 | 1 | 1 | 1 of 2 |")),
        "{stdout}"
    );

    // Runs of other seeds than the baseline's are refused, naming the argument.
    let out = pool(&[join(&base), join(&[cand[0].clone(), base[0].clone()])]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("differ from the baseline's [10, 11]"),
        "{stderr}"
    );
    // A folder without results is named, not a traceback.
    let missing = tmp.join("missing");
    let out = pool(&[join(&base), join(&[cand[0].clone(), missing.clone()])]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.starts_with(&format!("{}: no results.json", missing.display())),
        "{stderr}"
    );
    std::fs::remove_dir_all(&tmp).unwrap();
}
