//! `taco-server`: serves `taco.v1.GainTuner` with the model given by `--model`.

use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use taco_server::{Budget, Engine, EngineConfig, Limits, ServeConfig};
use tracing_subscriber::EnvFilter;

/// taco's gRPC gain-tuning server (TACO: Trajectory-Aware Controller Optimization).
///
/// Prints `listening on ADDR` on stdout once it accepts connections; logs go to stderr
/// (filter with RUST_LOG, default `info`). SIGINT / SIGTERM: health NOT_SERVING, stop
/// accepting, drain in-flight requests, exit 0.
#[derive(Debug, Parser)]
#[command(name = "taco-server", version)]
struct Args {
    /// Model metadata file (`X.json`, next to its `X.onnx`), relative to the current directory.
    #[arg(long, env = "TACO_MODEL", default_value = "models/full.json")]
    model: PathBuf,
    /// Address to listen on; port 0 picks a free port.
    #[arg(long, env = "TACO_LISTEN", default_value = "127.0.0.1:50051")]
    listen: String,
    /// Vehicles per OptimizeGains request.
    #[arg(long, env = "TACO_MAX_VEHICLES", default_value_t = Limits::default().max_vehicles)]
    max_vehicles: usize,
    /// Rows per PredictPerformance request.
    #[arg(long, env = "TACO_MAX_ROWS", default_value_t = Limits::default().max_rows)]
    max_rows: usize,
    /// Candidate rows per search round and request (vehicles × (N + N_r)).
    #[arg(long, env = "TACO_MAX_ROUND_ROWS", default_value_t = Limits::default().max_round_rows)]
    max_round_rows: usize,
    /// ONNX Runtime intra-op threads.
    #[arg(long, env = "TACO_THREADS", default_value_t = 1)]
    threads: usize,
    /// Default N: uniform samples per round (requests' zero budget fields take the defaults).
    #[arg(long, default_value_t = Budget::default().uniform_samples)]
    uniform_samples: usize,
    /// Default N_r: Gaussian perturbations of the best candidate per iteration.
    #[arg(long, default_value_t = Budget::default().perturbations)]
    perturbations: usize,
    /// Default refinement iterations.
    #[arg(long, default_value_t = Budget::default().iterations)]
    iterations: usize,
    /// Default perturbation std, as a fraction of each gain's bound width, (0, 1].
    #[arg(long, default_value_t = Budget::default().perturbation_std)]
    perturbation_std: f64,
    /// Requests queued or running at once; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "TACO_MAX_PENDING", default_value_t = ServeConfig::default().max_pending)]
    max_pending: usize,
    /// Seconds in-flight requests may take after SIGINT/SIGTERM.
    #[arg(long, default_value_t = ServeConfig::default().shutdown_grace.as_secs_f64())]
    shutdown_grace_s: f64,
}

fn main() -> ExitCode {
    let args = Args::parse();
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .init();
    if !(args.shutdown_grace_s.is_finite() && args.shutdown_grace_s >= 0.0) {
        eprintln!("taco-server: --shutdown-grace-s must be a finite number >= 0");
        return ExitCode::from(2);
    }
    let config = EngineConfig {
        limits: Limits {
            max_vehicles: args.max_vehicles,
            max_rows: args.max_rows,
            max_round_rows: args.max_round_rows,
        },
        default_budget: Budget {
            uniform_samples: args.uniform_samples,
            perturbations: args.perturbations,
            iterations: args.iterations,
            perturbation_std: args.perturbation_std,
        },
    };
    let engine = match Engine::load(&args.model, args.threads, config) {
        Ok(e) => e,
        Err(e) => {
            eprintln!(
                "taco-server: cannot start with model {}: {e}\n(choose the model with --model PATH or TACO_MODEL)",
                args.model.display()
            );
            return ExitCode::from(2);
        }
    };
    tracing::info!(
        model = %args.model.display(),
        name = %engine.info().name,
        version = %engine.info().version,
        "model loaded"
    );
    let serve_config = ServeConfig {
        max_pending: args.max_pending,
        shutdown_grace: Duration::from_secs_f64(args.shutdown_grace_s),
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("taco-server: cannot start the async runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(&args.listen, engine, serve_config)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("taco-server: {e}");
            ExitCode::FAILURE
        }
    }
}

async fn run(listen: &str, engine: Engine, config: ServeConfig) -> Result<(), String> {
    // Install the signal handlers before announcing the address: a SIGINT/SIGTERM that
    // arrives right after `listening on` must drain, not kill the process.
    let shutdown = shutdown_signal()?;
    let listener = tokio::net::TcpListener::bind(listen)
        .await
        .map_err(|e| format!("cannot listen on {listen}: {e}"))?;
    let addr = listener
        .local_addr()
        .map_err(|e| format!("cannot read the bound address: {e}"))?;
    {
        let mut out = std::io::stdout().lock();
        writeln!(out, "listening on {addr}")
            .and_then(|()| out.flush())
            .map_err(|e| format!("writing to stdout: {e}"))?;
    }
    tracing::info!(%addr, "serving taco.v1.GainTuner, grpc.health.v1.Health, reflection");
    taco_server::serve(engine, config, listener, shutdown)
        .await
        .map_err(|e| e.to_string())
}

/// Registers the SIGINT and SIGTERM handlers now; the future completes on either.
fn shutdown_signal() -> Result<impl std::future::Future<Output = ()> + Send + 'static, String> {
    use tokio::signal::unix::{SignalKind, signal};
    let mut term =
        signal(SignalKind::terminate()).map_err(|e| format!("cannot listen for SIGTERM: {e}"))?;
    let mut int =
        signal(SignalKind::interrupt()).map_err(|e| format!("cannot listen for SIGINT: {e}"))?;
    Ok(async move {
        tokio::select! {
            _ = int.recv() => tracing::info!("SIGINT"),
            _ = term.recv() => tracing::info!("SIGTERM"),
        }
    })
}
