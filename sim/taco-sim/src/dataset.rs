//! Writing a dataset to disk: one `.npy` file per field (readable with `numpy.load`, no custom
//! code) plus `manifest.json` with the seed, counts, gain bounds, feature layout, simulator
//! parameters and SHA-256 checksums. A shard `i/n` writes the rows a single run would write at
//! sample indices [i·N/n, (i+1)·N/n), so shards concatenate (in index order) to the same dataset.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use taco_core::layout::{LOOKAHEAD_POINTS, OBS_DIM, OBS_NAMES, POS_ERR_NAMES};
use taco_core::measures::{MEASURE_NAMES, NUM_MEASURES};
use taco_core::{AIRFRAME_DIM, AIRFRAME_NAMES, GAIN_NAMES};

use crate::datagen::{
    DatagenConfig, GainPolicy, RandomGains, SampleBlock, TrajKind, generate_with,
};
use crate::dynamics::{Integrator, Model};
use crate::error::{FieldError, SimError};

/// Manifest format tag.
pub const FORMAT: &str = "taco-dataset/1";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Parses `i/n` with 0 ≤ i < n; the error's field is `shard`, `shard.index` or
    /// `shard.count`.
    pub fn parse(s: &str) -> Result<Self, FieldError> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| FieldError::new("shard", format!("`{s}`: expected i/n")))?;
        let index: u64 = i
            .trim()
            .parse()
            .map_err(|e| FieldError::new("shard.index", format!("`{i}`: {e}")))?;
        let count: u64 = n
            .trim()
            .parse()
            .map_err(|e| FieldError::new("shard.count", format!("`{n}`: {e}")))?;
        if count == 0 || index >= count {
            return Err(FieldError::new("shard", format!("`{s}`: need 0 <= i < n")));
        }
        Ok(Self { index, count })
    }

    /// Sample indices of this shard among `total`.
    pub fn range(&self, total: u64) -> std::ops::Range<u64> {
        let at = |k: u64| ((total as u128 * k as u128) / self.count as u128) as u64;
        at(self.index)..at(self.index + 1)
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct FileEntry {
    pub dtype: String,
    pub shape: Vec<u64>,
    pub sha256: String,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: String,
    pub generator: String,
    pub samples_total: u64,
    pub shard: Shard,
    pub first_sample: u64,
    pub samples: u64,
    pub crashed: u64,
    pub config: DatagenConfig,
    pub integrator: Integrator,
    pub substeps: u32,
    pub feature_layout: serde_json::Value,
    /// Who picked the closed-loop flights' gains when not the default random policy (e.g. the
    /// model and its checksum for on-policy data; [`crate::datagen::GainPolicy::describe`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub policy: Option<serde_json::Value>,
    pub files: std::collections::BTreeMap<String, FileEntry>,
    /// SHA-256 over the files' checksums in name order: one value naming the whole shard.
    pub checksum: String,
    pub elapsed_s: f64,
    pub samples_per_s: f64,
}

/// Feature layout recorded in the manifest (and checked by the training pipeline).
pub fn feature_layout() -> serde_json::Value {
    serde_json::json!({
        "gains": GAIN_NAMES,
        "obs": OBS_NAMES,
        "lookahead": format!("[{LOOKAHEAD_POINTS}, 3]: tau(t + k*lookahead_dt_s) - x(t), k = 0..{}, world x, y, z, m", LOOKAHEAD_POINTS - 1),
        "pos_err": POS_ERR_NAMES,
        "measures": MEASURE_NAMES,
        "crashed": "1 where the vehicle crashed (error > 5 m or non-finite state) within the horizon",
        "traj_kind": TrajKind::ALL.iter().map(|k| serde_json::to_value(k).unwrap()).collect::<Vec<_>>(),
        "quaternion_order": "x, y, z, w (world_from_body)",
        "airframe": AIRFRAME_NAMES,
    })
}

type NpyOut<T> = npyz::NpyWriter<T, BufWriter<File>>;

fn open_npy<T: npyz::AutoSerialize>(
    dir: &Path,
    name: &str,
    shape: &[u64],
) -> Result<NpyOut<T>, SimError> {
    use npyz::WriterBuilder;
    let path = dir.join(name);
    let file = File::create(&path).map_err(|e| SimError::io(&path, e))?;
    let w = BufWriter::with_capacity(1 << 20, file);
    npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(w)
        .begin_nd()
        .map_err(|e| SimError::io(&path, e))
}

/// Writers of the seven arrays.
struct Writers {
    gains: NpyOut<f32>,
    obs: NpyOut<f32>,
    lookahead: NpyOut<f32>,
    pos_err: NpyOut<f32>,
    measures: NpyOut<f32>,
    crashed: NpyOut<u8>,
    traj_kind: NpyOut<u8>,
    /// `airframe.npy`, only when the dataset samples airframes.
    airframe: Option<NpyOut<f32>>,
}

/// The per-sample airframes of a dataset that samples them ([`AIRFRAME_NAMES`]).
const AIRFRAME_FILE: (&str, &str) = ("airframe.npy", "<f4");

const FILES: [(&str, &str); 7] = [
    ("gains.npy", "<f4"),
    ("obs.npy", "<f4"),
    ("lookahead.npy", "<f4"),
    ("pos_err.npy", "<f4"),
    ("measures.npy", "<f4"),
    ("crashed.npy", "|u1"),
    ("traj_kind.npy", "|u1"),
];

fn shapes(n: u64) -> [Vec<u64>; 7] {
    [
        vec![n, 8],
        vec![n, OBS_DIM as u64],
        vec![n, LOOKAHEAD_POINTS as u64, 3],
        vec![n, 3],
        vec![n, NUM_MEASURES as u64],
        vec![n],
        vec![n],
    ]
}

impl Writers {
    fn open(dir: &Path, n: u64, airframes: bool) -> Result<Self, SimError> {
        let s = shapes(n);
        Ok(Self {
            gains: open_npy(dir, FILES[0].0, &s[0])?,
            obs: open_npy(dir, FILES[1].0, &s[1])?,
            lookahead: open_npy(dir, FILES[2].0, &s[2])?,
            pos_err: open_npy(dir, FILES[3].0, &s[3])?,
            measures: open_npy(dir, FILES[4].0, &s[4])?,
            crashed: open_npy(dir, FILES[5].0, &s[5])?,
            traj_kind: open_npy(dir, FILES[6].0, &s[6])?,
            airframe: if airframes {
                Some(open_npy(dir, AIRFRAME_FILE.0, &[n, AIRFRAME_DIM as u64])?)
            } else {
                None
            },
        })
    }

    /// Appends a block's rows; an error names the file (in `dir`) that failed.
    fn push(&mut self, dir: &Path, b: &SampleBlock) -> Result<(), SimError> {
        let at = |k: usize| move |e| SimError::io(dir.join(FILES[k].0), e);
        self.gains
            .extend(b.gains.iter().flatten().copied())
            .map_err(at(0))?;
        self.obs
            .extend(b.obs.iter().flatten().copied())
            .map_err(at(1))?;
        self.lookahead
            .extend(b.lookahead.iter().flatten().copied())
            .map_err(at(2))?;
        self.pos_err
            .extend(b.pos_err.iter().flatten().copied())
            .map_err(at(3))?;
        self.measures
            .extend(b.measures.iter().flatten().copied())
            .map_err(at(4))?;
        self.crashed
            .extend(b.crashed.iter().copied())
            .map_err(at(5))?;
        self.traj_kind
            .extend(b.traj_kind.iter().copied())
            .map_err(at(6))?;
        if let Some(w) = &mut self.airframe {
            w.extend(b.airframe.iter().flatten().copied())
                .map_err(|e| SimError::io(dir.join(AIRFRAME_FILE.0), e))?;
        }
        Ok(())
    }

    /// Finishes every file (the shape in each header is checked against the rows written).
    fn finish(self, dir: &Path) -> Result<(), SimError> {
        let at = |k: usize| move |e| SimError::io(dir.join(FILES[k].0), e);
        self.gains.finish().map_err(at(0))?;
        self.obs.finish().map_err(at(1))?;
        self.lookahead.finish().map_err(at(2))?;
        self.pos_err.finish().map_err(at(3))?;
        self.measures.finish().map_err(at(4))?;
        self.crashed.finish().map_err(at(5))?;
        self.traj_kind.finish().map_err(at(6))?;
        if let Some(w) = self.airframe {
            w.finish()
                .map_err(|e| SimError::io(dir.join(AIRFRAME_FILE.0), e))?;
        }
        Ok(())
    }
}

/// SHA-256 of a file, hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut f = File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = std::io::Read::read(&mut f, &mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(hex(&h.finalize()))
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// A datagen config from a JSON file (the form of a manifest's `config`; fields with defaults
/// may be left out). [`SimError::Io`] names the file when it cannot be read or parsed.
pub fn read_config(path: &Path) -> Result<DatagenConfig, SimError> {
    let text = std::fs::read_to_string(path).map_err(|e| SimError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| SimError::io(path, e.into()))
}

/// Options of one `datagen` run.
#[derive(Debug, Clone)]
pub struct DatagenJob {
    pub config: DatagenConfig,
    pub samples_total: u64,
    pub shard: Shard,
    pub out_dir: PathBuf,
    /// Samples simulated per batch (memory ~ 1 KB per sample).
    pub block: u64,
    pub progress: bool,
}

/// Generates the shard's samples block by block, streaming them to `out_dir`.
///
/// Errors: [`SimError::Invalid`] for an invalid configuration (its field under `config`, e.g.
/// `config.speed_m_s`) or `block` = 0, [`SimError::Io`] naming the file or directory that
/// could not be written, [`SimError::Samples`] for a block whose samples failed.
pub fn run_datagen(job: &DatagenJob) -> Result<Manifest, SimError> {
    run_datagen_with(job, &mut RandomGains)
}

/// [`run_datagen`] with the closed-loop flights' gains picked by `policy` (recorded in the
/// manifest as `policy`).
pub fn run_datagen_with<P: GainPolicy>(
    job: &DatagenJob,
    policy: &mut P,
) -> Result<Manifest, SimError> {
    job.config.validate().map_err(|e| e.under("config"))?;
    if job.block == 0 {
        return Err(FieldError::new("block", "must be >= 1").into());
    }
    std::fs::create_dir_all(&job.out_dir).map_err(|e| SimError::io(&job.out_dir, e))?;
    let range = job.shard.range(job.samples_total);
    let n = range.end - range.start;
    let airframes = job.config.airframes.is_some();
    let mut writers = Writers::open(&job.out_dir, n, airframes)?;
    let bar = if job.progress {
        indicatif::ProgressBar::new(n)
    } else {
        indicatif::ProgressBar::hidden()
    };
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {human_pos}/{human_len} samples, {per_sec}, ETA {eta}",
        )
        .expect("valid template")
        .progress_chars("=> "),
    );
    let t = Instant::now();
    let mut crashed = 0u64;
    let mut at = range.start;
    while at < range.end {
        let end = (at + job.block).min(range.end);
        let b = generate_with(&job.config, at..end, policy).map_err(|e| SimError::Samples {
            start: at,
            end,
            source: Box::new(e),
        })?;
        crashed += b.crashed.iter().map(|&c| u64::from(c)).sum::<u64>();
        writers.push(&job.out_dir, &b)?;
        bar.inc(end - at);
        at = end;
    }
    writers.finish(&job.out_dir)?;
    bar.finish_and_clear();
    let elapsed_s = t.elapsed().as_secs_f64();
    let sh = shapes(n);
    let mut files = std::collections::BTreeMap::new();
    let mut all = Sha256::new();
    let listed = FILES
        .iter()
        .zip(sh)
        .chain(airframes.then(|| (&AIRFRAME_FILE, vec![n, AIRFRAME_DIM as u64])));
    for ((name, dtype), shape) in listed {
        let path = job.out_dir.join(name);
        files.insert(
            name.to_string(),
            FileEntry {
                dtype: dtype.to_string(),
                shape,
                sha256: sha256_file(&path).map_err(|e| SimError::io(&path, e))?,
            },
        );
    }
    for e in files.values() {
        all.update(e.sha256.as_bytes());
    }
    let manifest = Manifest {
        format: FORMAT.into(),
        generator: format!("taco-sim {}", env!("CARGO_PKG_VERSION")),
        samples_total: job.samples_total,
        shard: job.shard,
        first_sample: range.start,
        samples: n,
        crashed,
        config: job.config.clone(),
        integrator: Integrator::default(),
        substeps: Model::DEFAULT_SUBSTEPS,
        feature_layout: feature_layout(),
        policy: policy.describe(),
        files,
        checksum: hex(&all.finalize()),
        elapsed_s,
        samples_per_s: n as f64 / elapsed_s.max(1e-9),
    };
    let path = job.out_dir.join("manifest.json");
    let text =
        serde_json::to_string_pretty(&manifest).map_err(|e| SimError::io(&path, e.into()))?;
    std::fs::write(&path, text + "\n").map_err(|e| SimError::io(&path, e))?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn configs_are_read_back_from_json() {
        let dir = std::env::temp_dir().join(format!("taco-config-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("config.json");
        let cfg = DatagenConfig {
            seed: 17,
            gains_per_state: 4,
            ..Default::default()
        };
        std::fs::write(&path, serde_json::to_string(&cfg).unwrap()).unwrap();
        assert_eq!(read_config(&path).unwrap(), cfg);
        std::fs::write(&path, "{\"seed\": 1}").unwrap();
        let e = read_config(&path).unwrap_err();
        assert!(
            matches!(&e, SimError::Io { path: p, .. } if *p == path),
            "{e}"
        );
        assert!(matches!(
            read_config(&dir.join("missing.json")),
            Err(SimError::Io { .. })
        ));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn shard_ranges_tile_the_dataset() {
        for total in [0u64, 1, 7, 100, 8_000_000] {
            for count in [1u64, 3, 8] {
                let mut next = 0;
                for index in 0..count {
                    let r = Shard { index, count }.range(total);
                    assert_eq!(r.start, next);
                    next = r.end;
                }
                assert_eq!(next, total);
            }
        }
        assert_eq!(Shard::parse("2/5").unwrap(), Shard { index: 2, count: 5 });
        assert_eq!(Shard::parse(" 0 / 1 ").unwrap(), Shard::WHOLE);
    }

    #[test]
    fn bad_shards_name_the_part() {
        for (text, field) in [
            ("3/3", "shard"),
            ("3/2", "shard"),
            ("0/0", "shard"),
            ("3", "shard"),
            ("x/3", "shard.index"),
            ("1/-2", "shard.count"),
        ] {
            let e = Shard::parse(text).unwrap_err();
            assert_eq!(e.field, field, "{text}: {e}");
            assert!(e.msg.contains('`'), "{text}: {e}");
        }
        assert_eq!(
            Shard::parse("3/2").unwrap_err().to_string(),
            "shard: `3/2`: need 0 <= i < n"
        );
    }

    fn job(out_dir: PathBuf) -> DatagenJob {
        DatagenJob {
            config: DatagenConfig {
                samples_per_trajectory: 2,
                horizon_steps: 5,
                ..Default::default()
            },
            samples_total: 4,
            shard: Shard::WHOLE,
            out_dir,
            block: 2,
            progress: false,
        }
    }

    #[test]
    fn run_datagen_errors_are_typed() {
        let dir = std::env::temp_dir().join(format!("taco-sim-dataset-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        // An invalid configuration names its field under `config`, before anything is written.
        let mut bad = job(dir.join("bad"));
        bad.config.speed_m_s = [2.0, 1.0];
        match run_datagen(&bad) {
            Err(SimError::Invalid(e)) => assert_eq!(e.field, "config.speed_m_s", "{e}"),
            other => panic!("expected SimError::Invalid, got {other:?}"),
        }
        let mut zero = job(dir.join("zero"));
        zero.block = 0;
        assert_eq!(
            run_datagen(&zero).unwrap_err().field_error().unwrap().field,
            "block"
        );
        assert!(!dir.exists());
        // An output directory below a file cannot be created: the error names the path.
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("not-a-dir");
        std::fs::write(&file, "x").unwrap();
        let out = file.join("out");
        match run_datagen(&job(out.clone())) {
            Err(SimError::Io { path, .. }) => assert_eq!(path, out),
            other => panic!("expected SimError::Io, got {other:?}"),
        }
        // And a good job writes the seven arrays and the manifest.
        let m = run_datagen(&job(dir.join("ok"))).unwrap();
        assert_eq!((m.samples, m.files.len()), (4, 7));
        assert!(dir.join("ok/manifest.json").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
