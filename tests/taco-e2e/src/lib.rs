//! The end-to-end harness: start the real `taco-server` binary on 127.0.0.1 (free port),
//! connect the generated clients, build valid requests.
//!
//! Callers pass the binary: tests of the `taco-server` package use
//! `env!("CARGO_BIN_EXE_taco-server")`, which cargo builds fresh, in the same invocation and
//! with the same features, before running them (see server/taco-server/tests/e2e_*.rs).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitStatus;
use std::time::Duration;

use taco_proto::pb;
use taco_proto::pb::gain_tuner_client::GainTunerClient;
use tonic::transport::Channel;

pub use taco_proto;
pub use taco_server_process::{SIGINT, SIGTERM, ServerProcess};

/// The workspace root.
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .ancestors()
        .nth(2)
        .expect("tests/taco-e2e sits two levels below the workspace root")
        .to_path_buf()
}

/// The `taco-server` binary a test starts: `$TACO_SERVER_BIN`, else the one in the same
/// `target/<profile>/` folder as `beside` (a binary of the package under test,
/// `env!("CARGO_BIN_EXE_…")`, or the test's own `deps/` folder). Panics with how to build it.
pub fn server_bin(beside: &Path) -> PathBuf {
    if let Some(p) = std::env::var_os("TACO_SERVER_BIN") {
        return p.into();
    }
    let p = beside.with_file_name("taco-server");
    assert!(
        p.exists(),
        "{} missing: build the server first (cargo build --release -p taco-server, the same \
         profile as this test) or set TACO_SERVER_BIN",
        p.display()
    );
    p
}

/// A fixture model of `taco-model` (`tiny_full.json`, `tiny_notraj.json`).
pub fn fixture(name: &str) -> PathBuf {
    workspace_root()
        .join("models/taco-model/tests/fixtures")
        .join(name)
}

/// A running `taco-server` child process ([`ServerProcess`]) with panicking helpers for
/// tests; killed on drop unless it already exited.
pub struct Server {
    process: ServerProcess,
    pub addr: SocketAddr,
}

impl Server {
    /// Starts `bin` with `--model <model> --listen 127.0.0.1:0` plus `extra` flags and waits
    /// for its `listening on ADDR` line.
    pub fn start(bin: &Path, model: &Path, extra: &[&str]) -> Self {
        assert!(
            std::env::var_os("ORT_DYLIB_PATH").is_some(),
            "ORT_DYLIB_PATH is unset: run the tests with scripts/test"
        );
        let process = ServerProcess::start(bin, model, extra)
            .unwrap_or_else(|e| panic!("starting {}: {e}", bin.display()));
        let addr = process.addr();
        Self { process, addr }
    }

    pub fn pid(&self) -> i32 {
        i32::try_from(self.process.pid()).expect("pid fits i32")
    }

    pub fn url(&self) -> String {
        self.process.url()
    }

    /// Sends `signal` ([`SIGTERM`], [`SIGINT`]) to the server.
    pub fn signal(&self, signal: i32) {
        self.process
            .signal(signal)
            .unwrap_or_else(|e| panic!("{e}"));
    }

    /// Waits for the process to exit, at most `timeout`.
    pub fn wait_exit(&mut self, timeout: Duration) -> ExitStatus {
        self.process
            .wait_exit(timeout)
            .unwrap_or_else(|e| panic!("{e}"))
    }

    pub async fn channel(&self) -> Channel {
        Channel::from_shared(self.url())
            .expect("valid url")
            .connect_timeout(Duration::from_secs(5))
            .connect()
            .await
            .unwrap_or_else(|e| panic!("connecting to {}: {e}", self.url()))
    }

    pub async fn client(&self) -> GainTunerClient<Channel> {
        GainTunerClient::new(self.channel().await)
    }
}

pub fn v3(x: f64, y: f64, z: f64) -> pb::Vec3 {
    pb::Vec3 { x, y, z }
}

/// A hovering vehicle at rest, identity attitude.
pub fn state() -> pb::VehicleState {
    pb::VehicleState {
        velocity_world_m_s: Some(v3(0.1, 0.0, 0.0)),
        attitude: Some(pb::Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
        body_rates_body_rad_s: Some(v3(0.0, 0.0, 0.0)),
        position_world_m: Some(v3(0.0, 0.0, 1.0)),
    }
}

/// τ̄ of a reference moving along x at `speed_m_s`, starting `offset_m` ahead.
pub fn lookahead(offset_m: f64, speed_m_s: f64) -> pb::Lookahead {
    pb::Lookahead {
        relative_position_m: (0..21)
            .map(|k| v3(offset_m + speed_m_s * 0.05 * k as f64, 0.0, 0.0))
            .collect(),
    }
}

/// A line x(t) = 0.5 t, z = 1 (one piece of 4 s).
pub fn trajectory() -> pb::TrajectoryReference {
    let mut x = vec![0.0; 8];
    x[1] = 0.5;
    let mut z = vec![0.0; 8];
    z[0] = 1.0;
    pb::TrajectoryReference {
        trajectory: Some(pb::PiecewisePolynomial {
            pieces: vec![pb::PolynomialPiece {
                duration_s: 4.0,
                x,
                y: vec![0.0; 8],
                z,
                yaw: vec![0.0; 8],
            }],
        }),
        time_s: 1.0,
    }
}

pub fn query(id: &str, offset_m: f64) -> pb::VehicleQuery {
    pb::VehicleQuery {
        vehicle_id: id.into(),
        state: Some(state()),
        reference: Some(pb::vehicle_query::Reference::Lookahead(lookahead(
            offset_m, 1.0,
        ))),
        weights: None,
        current_gains: None,
        airframe: None,
    }
}

/// Gains inside the fixture models' bounds.
pub fn gains() -> pb::Gains {
    pb::Gains {
        kp_x: 6.0,
        kp_y: 6.0,
        kp_z: 12.0,
        kv_x: 4.0,
        kv_y: 4.0,
        kv_z: 8.0,
        k_r: 400.0,
        k_omega: 45.0,
    }
}

pub fn row(gains: pb::Gains, offset_m: f64) -> pb::PredictionRow {
    pb::PredictionRow {
        gains: Some(gains),
        state: Some(state()),
        reference: Some(pb::prediction_row::Reference::Lookahead(lookahead(
            offset_m, 1.0,
        ))),
        airframe: None,
    }
}

/// The 8 measures as an array, in PerformanceMeasures order.
pub fn measures(m: &pb::PerformanceMeasures) -> [f64; 8] {
    [
        m.mean_abs_pos_err_x_m,
        m.mean_abs_pos_err_y_m,
        m.mean_abs_pos_err_z_m,
        m.mean_vel_err_m_s,
        m.mean_body_rate_rad_s,
        m.mean_thrust_n,
        m.mean_moment_nm,
        m.terminal_pos_err_m,
    ]
}

pub fn gains_array(g: &pb::Gains) -> [f64; 8] {
    [
        g.kp_x, g.kp_y, g.kp_z, g.kv_x, g.kv_y, g.kv_z, g.k_r, g.k_omega,
    ]
}

/// A small budget that keeps the tests fast.
pub fn small_budget() -> pb::SearchBudget {
    pb::SearchBudget {
        uniform_samples: 64,
        perturbations: 32,
        iterations: 2,
        perturbation_std: 0.05,
        // The server's default mode.
        mode: pb::SearchMode::Unspecified as i32,
        confirm_candidates: 0,
        // The server's default rule.
        selection: pb::SelectionRule::Unspecified as i32,
    }
}
