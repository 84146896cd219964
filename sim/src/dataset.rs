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

use crate::datagen::{DatagenConfig, LOOKAHEAD_POINTS, OBS_DIM, SampleBlock, TrajKind, generate};
use crate::dynamics::{Integrator, Model};
use crate::measures::{MEASURE_NAMES, NUM_MEASURES};

/// Manifest format tag.
pub const FORMAT: &str = "taco-dataset/1";

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: u64,
    pub count: u64,
}

impl Shard {
    pub const WHOLE: Shard = Shard { index: 0, count: 1 };

    /// Parses `i/n` with 0 ≤ i < n.
    pub fn parse(s: &str) -> Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("shard `{s}`: expected i/n"))?;
        let index: u64 = i
            .trim()
            .parse()
            .map_err(|e| format!("shard index `{i}`: {e}"))?;
        let count: u64 = n
            .trim()
            .parse()
            .map_err(|e| format!("shard count `{n}`: {e}"))?;
        if count == 0 || index >= count {
            return Err(format!("shard `{s}`: need 0 <= i < n"));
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
    pub files: std::collections::BTreeMap<String, FileEntry>,
    /// SHA-256 over the files' checksums in name order: one value naming the whole shard.
    pub checksum: String,
    pub elapsed_s: f64,
    pub samples_per_s: f64,
}

/// Feature layout recorded in the manifest (and checked by the training pipeline).
pub fn feature_layout() -> serde_json::Value {
    serde_json::json!({
        "gains": ["kp_x", "kp_y", "kp_z", "kv_x", "kv_y", "kv_z", "kR", "kOmega"],
        "obs": ["vx_world_m_s", "vy_world_m_s", "vz_world_m_s", "qx", "qy", "qz", "qw",
                "wx_body_rad_s", "wy_body_rad_s", "wz_body_rad_s"],
        "lookahead": format!("[{LOOKAHEAD_POINTS}, 3]: tau(t + k*lookahead_dt_s) - x(t), k = 0..{}, world x, y, z, m", LOOKAHEAD_POINTS - 1),
        "pos_err": ["ex_world_m", "ey_world_m", "ez_world_m"],
        "measures": MEASURE_NAMES,
        "crashed": "1 where the vehicle crashed (error > 5 m or non-finite state) within the horizon",
        "traj_kind": TrajKind::ALL.iter().map(|k| serde_json::to_value(k).unwrap()).collect::<Vec<_>>(),
        "quaternion_order": "x, y, z, w (world_from_body)",
    })
}

type NpyOut<T> = npyz::NpyWriter<T, BufWriter<File>>;

fn open_npy<T: npyz::AutoSerialize>(
    dir: &Path,
    name: &str,
    shape: &[u64],
) -> anyhow::Result<NpyOut<T>> {
    use npyz::WriterBuilder;
    let path = dir.join(name);
    let file =
        File::create(&path).map_err(|e| anyhow::anyhow!("creating {}: {e}", path.display()))?;
    let w = BufWriter::with_capacity(1 << 20, file);
    Ok(npyz::WriteOptions::new()
        .default_dtype()
        .shape(shape)
        .writer(w)
        .begin_nd()?)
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
}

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
    fn open(dir: &Path, n: u64) -> anyhow::Result<Self> {
        let s = shapes(n);
        Ok(Self {
            gains: open_npy(dir, FILES[0].0, &s[0])?,
            obs: open_npy(dir, FILES[1].0, &s[1])?,
            lookahead: open_npy(dir, FILES[2].0, &s[2])?,
            pos_err: open_npy(dir, FILES[3].0, &s[3])?,
            measures: open_npy(dir, FILES[4].0, &s[4])?,
            crashed: open_npy(dir, FILES[5].0, &s[5])?,
            traj_kind: open_npy(dir, FILES[6].0, &s[6])?,
        })
    }

    fn push(&mut self, b: &SampleBlock) -> std::io::Result<()> {
        self.gains.extend(b.gains.iter().flatten().copied())?;
        self.obs.extend(b.obs.iter().flatten().copied())?;
        self.lookahead
            .extend(b.lookahead.iter().flatten().copied())?;
        self.pos_err.extend(b.pos_err.iter().flatten().copied())?;
        self.measures.extend(b.measures.iter().flatten().copied())?;
        self.crashed.extend(b.crashed.iter().copied())?;
        self.traj_kind.extend(b.traj_kind.iter().copied())
    }

    /// Finishes every file (the shape in each header is checked against the rows written).
    fn finish(self) -> std::io::Result<()> {
        self.gains.finish()?;
        self.obs.finish()?;
        self.lookahead.finish()?;
        self.pos_err.finish()?;
        self.measures.finish()?;
        self.crashed.finish()?;
        self.traj_kind.finish()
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
pub fn run_datagen(job: &DatagenJob) -> anyhow::Result<Manifest> {
    job.config
        .validate()
        .map_err(|e| anyhow::anyhow!("datagen config: {e}"))?;
    anyhow::ensure!(job.block > 0, "block must be >= 1");
    std::fs::create_dir_all(&job.out_dir)?;
    let range = job.shard.range(job.samples_total);
    let n = range.end - range.start;
    let mut writers = Writers::open(&job.out_dir, n)?;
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
        let b = generate(&job.config, at..end)
            .map_err(|e| anyhow::anyhow!("samples {at}..{end}: {e}"))?;
        crashed += b.crashed.iter().map(|&c| u64::from(c)).sum::<u64>();
        writers.push(&b)?;
        bar.inc(end - at);
        at = end;
    }
    writers.finish()?;
    bar.finish_and_clear();
    let elapsed_s = t.elapsed().as_secs_f64();
    let sh = shapes(n);
    let mut files = std::collections::BTreeMap::new();
    let mut all = Sha256::new();
    for (k, (name, dtype)) in FILES.iter().enumerate() {
        files.insert(
            name.to_string(),
            FileEntry {
                dtype: dtype.to_string(),
                shape: sh[k].clone(),
                sha256: sha256_file(&job.out_dir.join(name))?,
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
        files,
        checksum: hex(&all.finalize()),
        elapsed_s,
        samples_per_s: n as f64 / elapsed_s.max(1e-9),
    };
    let path = job.out_dir.join("manifest.json");
    std::fs::write(&path, serde_json::to_string_pretty(&manifest)? + "\n")?;
    Ok(manifest)
}

#[cfg(test)]
mod tests {
    use super::*;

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
        assert!(Shard::parse("3/3").is_err());
        assert!(Shard::parse("x/3").is_err());
        assert_eq!(Shard::parse("2/5").unwrap(), Shard { index: 2, count: 5 });
    }
}
