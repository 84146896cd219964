//! The tuner policy on the tiny fixture model: on-policy states are deterministic, tile across
//! shards, differ from the random policy's, and the manifest names the model by checksum.
//! Needs ONNX Runtime (`ORT_DYLIB_PATH`): run through scripts/test.

use std::path::{Path, PathBuf};

use taco_core::{SearchBudget, SearchMode};
use taco_dagger::{TunerPolicy, TunerPolicyConfig};
use taco_sim::datagen::GainPolicy;
use taco_sim::datagen::{DatagenConfig, generate, generate_with};
use taco_sim::dataset::{DatagenJob, Shard, run_datagen_with, sha256_file};

fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../taco-model/tests/fixtures/tiny_full.json")
}

fn policy(explore: f64) -> TunerPolicy {
    policy_of(&fixture(), explore)
}

/// The tuner policy of the model `json` with a small full search (16 + 8 rows, one round).
fn policy_of(json: &Path, explore: f64) -> TunerPolicy {
    assert!(
        std::env::var_os("ORT_DYLIB_PATH").is_some(),
        "ORT_DYLIB_PATH is unset: run the tests with scripts/test"
    );
    TunerPolicy::load(
        json,
        TunerPolicyConfig {
            explore,
            budget: SearchBudget {
                uniform_samples: 16,
                perturbations: 8,
                iterations: 1,
                ..SearchBudget::default()
            },
            seed: 3,
            guard_weight: None,
        },
    )
    .unwrap()
}

fn cfg() -> DatagenConfig {
    DatagenConfig {
        seed: 9,
        samples_per_trajectory: 8,
        closed_loop_fraction: 1.0,
        ..Default::default()
    }
}

#[test]
fn on_policy_states_are_deterministic_and_tile() {
    let n = 24;
    let all = generate_with(&cfg(), 0..n, &mut policy(0.0)).unwrap();
    let again = generate_with(&cfg(), 0..n, &mut policy(0.0)).unwrap();
    assert_eq!(all, again);
    let mut p = policy(0.0);
    let a = generate_with(&cfg(), 0..11, &mut p).unwrap();
    let b = generate_with(&cfg(), 11..n, &mut p).unwrap();
    assert_eq!(&all.obs[..11], &a.obs[..]);
    assert_eq!(&all.obs[11..], &b.obs[..]);
    assert_eq!(&all.measures[11..], &b.measures[..]);
    let random = generate(&cfg(), 0..n).unwrap();
    assert_eq!(all.gains, random.gains, "sample gains stay uniform");
    let differ = (0..n as usize)
        .filter(|&i| all.obs[i] != random.obs[i])
        .count();
    assert!(differ > n as usize / 2, "{differ} of {n} states differ");
    // Full exploration flies uniform gains: other draws again, but still deterministic.
    let explore = generate_with(&cfg(), 0..n, &mut policy(1.0)).unwrap();
    assert_eq!(
        explore,
        generate_with(&cfg(), 0..n, &mut policy(1.0)).unwrap()
    );
    assert_ne!(explore.obs, all.obs);
}

#[test]
fn the_manifest_names_the_model() {
    let dir = std::env::temp_dir().join(format!("taco-dagger-test-{}", std::process::id()));
    let job = DatagenJob {
        config: cfg(),
        samples_total: 16,
        shard: Shard { index: 1, count: 2 },
        out_dir: dir.clone(),
        block: 5,
        progress: false,
    };
    let m = run_datagen_with(&job, &mut policy(0.2)).unwrap();
    assert_eq!(m.samples, 8);
    let p = m.policy.expect("policy recorded");
    assert_eq!(p["kind"], "taco-tuner");
    assert_eq!(p["explore"], 0.2);
    assert_eq!(
        p["metadata_sha256"].as_str().unwrap(),
        sha256_file(&fixture()).unwrap()
    );
    assert_eq!(p["budget"]["uniform_samples"], 16);
    let text = std::fs::read_to_string(dir.join("manifest.json")).unwrap();
    assert!(text.contains("\"onnx_sha256\""), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_bad_model_or_setting_is_refused() {
    let e = TunerPolicy::load(
        Path::new("/nonexistent/model.json"),
        TunerPolicyConfig::default(),
    )
    .err()
    .expect("no model");
    assert!(e.to_string().contains("/nonexistent/model.json"), "{e}");
    let e = TunerPolicy::load(
        &fixture(),
        TunerPolicyConfig {
            explore: -0.1,
            ..Default::default()
        },
    )
    .err()
    .expect("bad explore");
    assert!(e.to_string().starts_with("explore:"), "{e}");
}

fn guarded() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../taco-model/tests/fixtures/tiny_guarded.json")
}

fn served(guard_weight: Option<f64>) -> TunerPolicy {
    TunerPolicy::load(
        &guarded(),
        TunerPolicyConfig {
            explore: 0.0,
            budget: SearchMode::Proposal.default_budget(),
            seed: 3,
            guard_weight,
        },
    )
    .unwrap()
}

/// The served search (proposal + horizon guard) flies the flights: deterministic, tiling, its
/// states differ from the unguarded proposal search's and from the full search's, and the
/// manifest records the mode and the guard.
#[test]
fn the_served_proposal_search_with_its_guard_flies_the_flights() {
    let n = 24;
    let all = generate_with(&cfg(), 0..n, &mut served(None)).unwrap();
    assert_eq!(all, generate_with(&cfg(), 0..n, &mut served(None)).unwrap());
    let mut p = served(None);
    let a = generate_with(&cfg(), 0..13, &mut p).unwrap();
    let b = generate_with(&cfg(), 13..n, &mut p).unwrap();
    assert_eq!(&all.obs[..13], &a.obs[..]);
    assert_eq!(&all.obs[13..], &b.obs[..]);
    let unguarded = generate_with(&cfg(), 0..n, &mut served(Some(0.0))).unwrap();
    assert_ne!(all.obs, unguarded.obs, "the guard changes the choices");
    let full = generate_with(&cfg(), 0..n, &mut policy(0.0)).unwrap();
    assert_ne!(all.obs, full.obs);
    assert_eq!(all.gains, full.gains, "sample gains stay uniform");

    let p = served(None).describe().unwrap();
    assert_eq!(p["mode"], "proposal");
    assert_eq!(p["guard"]["weight"], 1.0, "the fixture's metadata weight");
    assert!(
        p["guard"]["model"]
            .as_str()
            .unwrap()
            .ends_with("tiny_full_guard.json")
    );
    assert!(p["proposal_sha256"].is_string());
    let p = served(Some(0.0)).describe().unwrap();
    assert!(p["guard"].is_null(), "λ = 0 loads no guard: {p}");
}

#[test]
fn a_mode_the_policy_cannot_fly_is_refused() {
    let cascade = TunerPolicy::load(
        &guarded(),
        TunerPolicyConfig {
            budget: SearchMode::Cascade.default_budget(),
            ..Default::default()
        },
    );
    assert!(cascade.err().unwrap().to_string().contains("mode cascade"));
    let no_proposal = TunerPolicy::load(
        &fixture(),
        TunerPolicyConfig {
            budget: SearchMode::Proposal.default_budget(),
            ..Default::default()
        },
    );
    assert!(
        no_proposal
            .err()
            .unwrap()
            .to_string()
            .contains("names no proposal_model")
    );
    let bad_weight = TunerPolicy::load(
        &guarded(),
        TunerPolicyConfig {
            guard_weight: Some(f64::NAN),
            ..Default::default()
        },
    );
    assert!(
        bad_weight
            .err()
            .unwrap()
            .to_string()
            .starts_with("guard_weight:")
    );
}

/// The multi-airframe tuner flies sampled airframes (a config with `airframes`, as
/// `taco-dagger --config` takes it): each run of `samples_per_airframe` is flown by the policy
/// with that run's vehicle (the one `airframe.npy` records), deterministically and tiling
/// across shards, and its states are the tuner's, not the random schedule's.
#[test]
fn the_multi_airframe_tuner_flies_sampled_airframes() {
    /// The tuner policy, recording the airframe of every replan it answers.
    struct Recording(TunerPolicy, Vec<[f64; taco_core::airframe::AIRFRAME_DIM]>);
    impl GainPolicy for Recording {
        type Error = taco_dagger::DaggerError;
        fn choose(
            &mut self,
            cfg: &DatagenConfig,
            flights: &mut [taco_sim::datagen::PolicyFlight<'_>],
        ) -> Result<Vec<taco_core::Gains>, Self::Error> {
            let a = cfg.vehicle.airframe().expect("an X-quadrotor airframe");
            self.1.push(a.to_array());
            self.0.choose(cfg, flights)
        }
    }
    let load = || {
        let json = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../taco-model/tests/fixtures/tiny_full_airframe.json");
        Recording(policy_of(&json, 0.0), Vec::new())
    };
    let mut sampling = taco_sim::airframes::AirframeSampling::default_mixture();
    sampling.samples_per_airframe = 8;
    let cfg = DatagenConfig {
        airframes: Some(sampling),
        ..cfg()
    };
    let n = 32;
    let mut p = load();
    let all = generate_with(&cfg, 0..n, &mut p).unwrap();
    assert_eq!(all, generate_with(&cfg, 0..n, &mut load()).unwrap());
    let mut q = load();
    let a = generate_with(&cfg, 0..13, &mut q).unwrap();
    let b = generate_with(&cfg, 13..n, &mut q).unwrap();
    assert_eq!(&all.obs[..13], &a.obs[..]);
    assert_eq!(&all.obs[13..], &b.obs[..]);
    assert_eq!(&all.airframe[13..], &b.airframe[..]);
    // The policy saw exactly the recorded airframes, and more than one of them.
    let recorded: Vec<[f32; taco_core::airframe::AIRFRAME_DIM]> =
        all.airframe.chunks(8).map(|run| run[0]).collect();
    let seen: Vec<[f32; taco_core::airframe::AIRFRAME_DIM]> =
        p.1.iter().map(|a| a.map(|v| v as f32)).collect();
    for r in &recorded {
        assert!(
            seen.contains(r),
            "run airframe {r:?} never reached the policy"
        );
    }
    assert!(seen.iter().all(|s| recorded.contains(s)));
    assert!(recorded.iter().any(|r| r != &recorded[0]));
    let random = generate(&cfg, 0..n).unwrap();
    assert_eq!(all.gains, random.gains, "sample gains stay uniform");
    assert_eq!(all.airframe, random.airframe);
    assert_ne!(
        all.obs, random.obs,
        "the tuner's states, not the random schedule's"
    );
}

/// The on-policy flights search with the budget the server would use: the multi-airframe π's
/// own `search_budget` (0/24/2) in Proposal mode, the mode's constant for the Crazyflie's π
/// (which names none) and in Full mode (the shipped models).
#[test]
fn the_flights_search_with_the_served_budget() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let airframe = models.join("full_airframe.json");
    let b = taco_dagger::served_budget(&airframe, SearchMode::Proposal).unwrap();
    assert_eq!(
        (b.uniform_samples, b.perturbations, b.iterations, b.mode),
        (0, 24, 2, SearchMode::Proposal)
    );
    let full = models.join("full.json");
    assert_eq!(
        taco_dagger::served_budget(&full, SearchMode::Proposal).unwrap(),
        SearchBudget::PROPOSAL
    );
    assert_eq!(
        taco_dagger::served_budget(&airframe, SearchMode::Full).unwrap(),
        SearchBudget::default()
    );
    assert!(
        taco_dagger::served_budget(&models.join("missing.json"), SearchMode::Proposal).is_err()
    );
}
