//! `taco-server`: serves `taco.v1.GainTuner` with the model given by `--model`.

// ARCHITECTURE.md: no `unwrap` in server and proto code outside tests (tests may; clippy.toml).
#![deny(clippy::unwrap_used)]

use std::io::{IsTerminal, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use taco_core::{BudgetRequest, SearchMode, Selection};
use taco_server::{Engine, EngineConfig, Limits, SearchBudget, ServeConfig};
use tracing_subscriber::EnvFilter;

/// taco's gRPC gain-tuning server (TACO: Trajectory-Aware Controller Optimization).
///
/// Prints `listening on ADDR` on stdout once it accepts connections; logs go to stderr
/// (filter with RUST_LOG, default `info`). SIGINT / SIGTERM: health NOT_SERVING, stop
/// accepting, drain in-flight requests, exit 0.
#[derive(Debug, Parser)]
#[command(name = "taco-server", version, args_conflicts_with_subcommands = true)]
struct Args {
    #[command(subcommand)]
    command: Option<Command>,
    /// Model metadata file (`X.json`, next to its `X.onnx`), relative to the current directory.
    /// Repeat it (or separate by commas) to host several models: a request goes to the first
    /// one whose airframes hold all its vehicles (e.g. `--model models/full.json --model
    /// models/full_airframe.json`: the Crazyflies on Full, other airframes on the
    /// multi-airframe model).
    #[arg(
        long,
        env = "TACO_MODEL",
        default_value = "models/full.json",
        value_delimiter = ','
    )]
    model: Vec<PathBuf>,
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
    /// ONNX Runtime intra-op threads; 0 = one per available CPU.
    #[arg(long, env = "TACO_THREADS", default_value_t = 0)]
    threads: usize,
    /// Default search mode: `auto` (each hosted model's: `proposal` where it ships a gain
    /// proposal, else `full`), `full` (every candidate on the model, the paper's search),
    /// `cascade` (screened on the model's distilled screening model `screen_model`, the best
    /// re-evaluated on the model; about 39× fewer FLOPs per decision) or `proposal` (the
    /// model's learned gain proposal `proposal_model`, refined by a local search on the model;
    /// about 43× fewer FLOPs per decision; equal closed-loop quality on 2 750 validation
    /// flights, docs/results.md).
    #[arg(long, env = "TACO_SEARCH_MODE", default_value = "auto", value_parser = parse_mode)]
    mode: ModeArg,
    /// Default N: uniform samples per round (requests' zero budget fields take the defaults;
    /// unset: the default mode's, full 256, cascade 96, proposal 0).
    #[arg(long)]
    uniform_samples: Option<usize>,
    /// Default N_r: Gaussian perturbations of the best candidate per iteration (full 256,
    /// cascade 64, proposal 24).
    #[arg(long)]
    perturbations: Option<usize>,
    /// Default refinement iterations (full 2, cascade 1, proposal 1).
    #[arg(long)]
    iterations: Option<usize>,
    /// Default perturbation std, as a fraction of each gain's bound width, (0, 1] (full and
    /// cascade 0.05, proposal 0.1).
    #[arg(long)]
    perturbation_std: Option<f64>,
    /// Default screened candidates re-evaluated on the model (cascade only; 8).
    #[arg(long)]
    confirm: Option<usize>,
    /// Default selection rule, every mode: `argmin` (the search's minimum of the model's
    /// prediction, the paper's rule) or `pessimistic` (the search's answer, the current and
    /// the nominal gains scored on the model's ensemble `ensemble`: lowest mean + κ·std of J).
    /// Unset: argmin.
    #[arg(long, env = "TACO_SELECTION", value_parser = parse_selection)]
    selection: Option<Selection>,
    /// Weight λ of the horizon guard's J in the search's score J_F̂ + λ·J_guard, for models
    /// whose metadata names a guard [default: the metadata's]; 0 switches the guard off.
    #[arg(long, env = "TACO_GUARD_WEIGHT")]
    guard_weight: Option<f64>,
    /// Seed of the search's random streams for requests that send none (same seed and inputs
    /// → same gains; another seed draws other candidates).
    #[arg(long, env = "TACO_DEFAULT_SEED", default_value_t = 0)]
    default_seed: u64,
    /// Requests queued or running at once; more get RESOURCE_EXHAUSTED.
    #[arg(long, env = "TACO_MAX_PENDING", default_value_t = ServeConfig::default().max_pending)]
    max_pending: usize,
    /// Seconds in-flight requests may take after SIGINT/SIGTERM.
    #[arg(long, default_value_t = ServeConfig::default().shutdown_grace.as_secs_f64())]
    shutdown_grace_s: f64,
    /// Predicted work (ms) of one coalesced batch of OptimizeGains requests; a request alone
    /// may take longer. Larger: fewer, bigger forward passes; smaller: lower latency.
    #[arg(long, env = "TACO_MAX_BATCH_MS", default_value_t = ServeConfig::default().max_batch_time.as_secs_f64() * 1e3)]
    max_batch_ms: f64,
    /// Milliseconds kept free before each request's deadline (grpc-timeout, a TuneStream
    /// message's deadline_ms) for the answer's way back, at most a tenth of the deadline: the
    /// engine plans each job to finish that long before its deadline and sheds
    /// (RESOURCE_EXHAUSTED) what cannot. 0 to 1 000.
    #[arg(long, env = "TACO_DEADLINE_MARGIN_MS", default_value_t = ServeConfig::default().deadline_margin.as_secs_f64() * 1e3)]
    deadline_margin_ms: f64,
    /// Pieces of an AdaptTrajectory trajectory.
    #[arg(long, default_value_t = Limits::default().max_trajectory_pieces)]
    max_trajectory_pieces: usize,
    /// Serve Prometheus metrics on http://ADDR/metrics (off when unset).
    #[arg(long, env = "TACO_METRICS_LISTEN")]
    metrics_listen: Option<SocketAddr>,
    /// TLS certificate chain (PEM); with --tls-key, the server speaks TLS only.
    #[arg(long, env = "TACO_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// TLS private key (PEM).
    #[arg(long, env = "TACO_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    /// File whose first line is the bearer token GainTuner calls must carry
    /// (`authorization: Bearer <token>`); health and reflection stay open.
    #[arg(long, env = "TACO_AUTH_TOKEN_FILE")]
    auth_token_file: Option<PathBuf>,
}

#[derive(Debug, clap::Subcommand)]
enum Command {
    /// In-process benchmark of the engine: OptimizeGains latency per budget against the FLOP
    /// floor, the budgets' quality/latency trade-off, AdaptTrajectory per step.
    Bench {
        /// Model metadata file.
        #[arg(long, default_value = "models/full.json")]
        model: PathBuf,
        /// ONNX Runtime intra-op threads.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// Latency samples per budget.
        #[arg(long, default_value_t = 200)]
        requests: usize,
        /// Queries for the regret of each budget.
        #[arg(long, default_value_t = 100)]
        quality_queries: usize,
        /// Budgets to compare besides the default, separated by `;`: `N,N_r,iterations` (full
        /// mode), `c:N,N_r,iterations,confirm` (cascade; needs the model's screening model) or
        /// `p:N,N_r,iterations` (proposal, σ 0.1; needs the model's proposal model).
        #[arg(
            long,
            default_value = "64,64,1;128,128,1;128,128,2;256,256,1;256,256,3;512,512,2;1024,1024,2;\
                             c:32,32,1,4;c:64,32,1,4;c:64,64,1,8;c:96,64,1,8;c:128,128,1,8;\
                             c:256,256,2,16;c:512,512,2,32;\
                             p:0,0,0;p:0,16,1;p:0,24,1;p:0,48,1;p:0,24,2;p:0,32,2;p:8,24,2"
        )]
        budgets: String,
        /// Also write the report as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Asks a running server's grpc.health.v1 service; exits 0 iff it is SERVING (for
    /// container health checks).
    Health {
        /// The server's address.
        #[arg(long, default_value = "127.0.0.1:50051")]
        addr: String,
        /// Service to ask about ("" = the whole server).
        #[arg(long, default_value = "")]
        service: String,
        /// CA certificate (PEM) to verify a TLS server with; plaintext when unset.
        #[arg(long)]
        tls_ca: Option<PathBuf>,
        /// Give up after this many seconds.
        #[arg(long, default_value_t = 3.0)]
        timeout_s: f64,
    },
}

/// `--mode`.
#[derive(Debug, Clone, Copy)]
struct ModeArg(Option<SearchMode>);

fn parse_mode(s: &str) -> Result<ModeArg, String> {
    if s == "auto" {
        return Ok(ModeArg(None));
    }
    SearchMode::from_name(s)
        .map(|m| ModeArg(Some(m)))
        .ok_or_else(|| format!("`{s}`: expected auto or one of {}", SearchMode::names()))
}

fn parse_selection(s: &str) -> Result<Selection, String> {
    Selection::from_name(s).ok_or_else(|| format!("`{s}`: expected one of {}", Selection::names()))
}

fn parse_budgets(s: &str) -> Result<Vec<SearchBudget>, String> {
    s.split(';')
        .filter(|p| !p.trim().is_empty())
        .map(|p| {
            let p = p.trim();
            let (mode, nums) = if let Some(rest) = p.strip_prefix("c:") {
                (SearchMode::Cascade, rest)
            } else if let Some(rest) = p.strip_prefix("p:") {
                (SearchMode::Proposal, rest)
            } else {
                (SearchMode::Full, p)
            };
            let v: Vec<usize> = nums
                .split(',')
                .map(|x| x.trim().parse::<usize>())
                .collect::<Result<_, _>>()
                .map_err(|e| format!("--budgets `{p}`: {e}"))?;
            let b = |n, nr, it, confirm| SearchBudget {
                uniform_samples: n,
                perturbations: nr,
                iterations: it,
                perturbation_std: mode.default_budget().perturbation_std,
                mode,
                confirm,
                selection: Selection::Argmin,
            };
            match (mode, &v[..]) {
                (SearchMode::Full, &[n, nr, it]) if n > 0 => Ok(b(n, nr, it, 0)),
                (SearchMode::Cascade, &[n, nr, it, c]) if n > 0 && c > 0 => Ok(b(n, nr, it, c)),
                (SearchMode::Proposal, &[n, nr, it]) => Ok(b(n, nr, it, 0)),
                _ => Err(format!(
                    "--budgets `{p}`: expected N,N_r,iterations, c:N,N_r,iterations,confirm or \
                     p:N,N_r,iterations with N >= 1 (N >= 0 for p:) and confirm >= 1"
                )),
            }
        })
        .collect()
}

fn bench(
    model: &std::path::Path,
    threads: usize,
    requests: usize,
    quality_queries: usize,
    budgets: &str,
    json: Option<&std::path::Path>,
) -> ExitCode {
    let budgets = match parse_budgets(budgets) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("taco-server bench: {e}");
            return ExitCode::from(2);
        }
    };
    let mut engine = match Engine::load(model, threads, EngineConfig::default()) {
        Ok(e) => e,
        Err(e) => {
            eprintln!("taco-server bench: cannot load {}: {e}", model.display());
            return ExitCode::from(2);
        }
    };
    let started = std::time::Instant::now();
    let report = taco_server::bench::run(
        &mut engine,
        &model.display().to_string(),
        threads,
        requests.max(1),
        quality_queries.max(1),
        &budgets,
        &mut |what| eprintln!("[{:6.1} s] {what}", started.elapsed().as_secs_f64()),
    );
    match report {
        Ok(r) => {
            print!("{}", taco_server::bench::markdown(&r));
            if let Some(path) = json {
                let text = serde_json::to_string_pretty(&r).expect("serialisable report");
                if let Err(e) = std::fs::write(path, text + "\n") {
                    eprintln!("taco-server bench: writing {}: {e}", path.display());
                    return ExitCode::FAILURE;
                }
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("taco-server bench: {e}");
            ExitCode::FAILURE
        }
    }
}

fn read_file(path: &std::path::Path, what: &str) -> Result<Vec<u8>, String> {
    std::fs::read(path).map_err(|e| format!("cannot read the {what} {}: {e}", path.display()))
}

/// `taco-server health`: 0 iff SERVING.
fn health_check(
    addr: &str,
    service: &str,
    tls_ca: Option<&std::path::Path>,
    timeout_s: f64,
) -> ExitCode {
    use tonic_health::pb::health_check_response::ServingStatus;
    use tonic_health::pb::{HealthCheckRequest, health_client::HealthClient};
    let runtime = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("taco-server health: {e}");
            return ExitCode::FAILURE;
        }
    };
    let timeout = Duration::from_secs_f64(timeout_s.clamp(0.01, 3600.0));
    let result = runtime.block_on(async {
        let scheme = if tls_ca.is_some() { "https" } else { "http" };
        let mut endpoint = tonic::transport::Endpoint::from_shared(format!("{scheme}://{addr}"))
            .map_err(|e| format!("bad address {addr}: {e}"))?
            .connect_timeout(timeout)
            .timeout(timeout);
        if let Some(ca) = tls_ca {
            let pem = read_file(ca, "CA certificate")?;
            endpoint = endpoint
                .tls_config(
                    tonic::transport::ClientTlsConfig::new()
                        .ca_certificate(tonic::transport::Certificate::from_pem(pem)),
                )
                .map_err(|e| format!("TLS: {e}"))?;
        }
        let channel = endpoint
            .connect()
            .await
            .map_err(|e| format!("cannot connect to {addr}: {e}"))?;
        let reply = HealthClient::new(channel)
            .check(HealthCheckRequest {
                service: service.to_string(),
            })
            .await
            .map_err(|s| format!("health check failed: {s}"))?;
        Ok::<_, String>(reply.into_inner().status())
    });
    match result {
        Ok(ServingStatus::Serving) => {
            println!("SERVING");
            ExitCode::SUCCESS
        }
        Ok(status) => {
            println!("{}", status.as_str_name());
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("taco-server health: {e}");
            ExitCode::FAILURE
        }
    }
}

fn main() -> ExitCode {
    let args = Args::parse();
    if let Some(Command::Health {
        addr,
        service,
        tls_ca,
        timeout_s,
    }) = &args.command
    {
        return health_check(addr, service, tls_ca.as_deref(), *timeout_s);
    }
    if let Some(Command::Bench {
        model,
        threads,
        requests,
        quality_queries,
        budgets,
        json,
    }) = &args.command
    {
        return bench(
            model,
            *threads,
            *requests,
            *quality_queries,
            budgets,
            json.as_deref(),
        );
    }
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
    if !(args.max_batch_ms.is_finite() && args.max_batch_ms >= 0.0) {
        eprintln!("taco-server: --max-batch-ms must be a finite number >= 0");
        return ExitCode::from(2);
    }
    if !(args.deadline_margin_ms.is_finite() && (0.0..=1000.0).contains(&args.deadline_margin_ms)) {
        eprintln!("taco-server: --deadline-margin-ms must be a finite number in [0, 1000]");
        return ExitCode::from(2);
    }
    let config = EngineConfig {
        limits: Limits {
            max_vehicles: args.max_vehicles,
            max_rows: args.max_rows,
            max_round_rows: args.max_round_rows,
            max_trajectory_pieces: args.max_trajectory_pieces,
        },
        default_budget: BudgetRequest {
            uniform_samples: args.uniform_samples,
            perturbations: args.perturbations,
            iterations: args.iterations,
            perturbation_std: args.perturbation_std,
            mode: args.mode.0,
            confirm: args.confirm,
            selection: args.selection,
        },
        guard_weight: args.guard_weight,
        default_seed: args.default_seed,
    };
    let threads = if args.threads == 0 {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    } else {
        args.threads
    };
    let mut engines = Vec::with_capacity(args.model.len());
    for path in &args.model {
        let engine = match Engine::load(path, threads, config) {
            Ok(e) => e,
            Err(e) => {
                eprintln!(
                    "taco-server: cannot start with model {}: {e}\n(choose the model with --model PATH or TACO_MODEL)",
                    path.display()
                );
                return ExitCode::from(2);
            }
        };
        tracing::info!(
            model = %path.display(),
            name = %engine.info().name,
            version = %engine.info().version,
            airframes = ?engine.info().airframes.presets,
            onnx_threads = threads,
            "model loaded"
        );
        engines.push(engine);
    }
    let tls = match (&args.tls_cert, &args.tls_key) {
        (Some(c), Some(k)) => match (read_file(c, "TLS certificate"), read_file(k, "TLS key")) {
            (Ok(cert_chain), Ok(key)) => Some(taco_server::server::TlsPem { cert_chain, key }),
            (Err(e), _) | (_, Err(e)) => {
                eprintln!("taco-server: {e}");
                return ExitCode::from(2);
            }
        },
        _ => None,
    };
    let auth_token = match &args.auth_token_file {
        None => None,
        Some(path) => match read_file(path, "auth token file") {
            Ok(bytes) => {
                let text = String::from_utf8_lossy(&bytes);
                let token = text.lines().next().unwrap_or("").trim().to_string();
                if token.is_empty() {
                    eprintln!(
                        "taco-server: the auth token file {} is empty",
                        path.display()
                    );
                    return ExitCode::from(2);
                }
                Some(token)
            }
            Err(e) => {
                eprintln!("taco-server: {e}");
                return ExitCode::from(2);
            }
        },
    };
    let serve_config = ServeConfig {
        max_pending: args.max_pending,
        shutdown_grace: Duration::from_secs_f64(args.shutdown_grace_s),
        max_batch_time: Duration::from_secs_f64(args.max_batch_ms / 1e3),
        deadline_margin: Duration::from_secs_f64(args.deadline_margin_ms / 1e3),
        tls,
        auth_token,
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
    match runtime.block_on(run(
        &args.listen,
        args.metrics_listen,
        engines,
        serve_config,
    )) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("taco-server: {e}");
            ExitCode::FAILURE
        }
    }
}

async fn run(
    listen: &str,
    metrics_listen: Option<SocketAddr>,
    engines: Vec<Engine>,
    config: ServeConfig,
) -> Result<(), String> {
    // Install the signal handlers before announcing the address: a SIGINT/SIGTERM that
    // arrives right after `listening on` must drain, not kill the process.
    let shutdown = shutdown_signal()?;
    if let Some(addr) = metrics_listen {
        taco_server::metrics::install(addr)
            .map_err(|e| format!("cannot serve metrics on {addr}: {e}"))?;
        tracing::info!(%addr, "Prometheus metrics on http://{addr}/metrics");
    }
    let tls = config.tls.is_some();
    let auth = config.auth_token.is_some();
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
    tracing::info!(%addr, tls, auth, "serving taco.v1.GainTuner, grpc.health.v1.Health, reflection");
    taco_server::serve(engines, config, listener, shutdown)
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;
    use taco_core::{SearchBudget, SearchMode};

    /// The help of a budget flag, one line.
    fn help(flag: &str) -> String {
        let cmd = Args::command();
        let arg = cmd
            .get_arguments()
            .find(|a| a.get_long() == Some(flag))
            .unwrap_or_else(|| panic!("no --{flag}"));
        arg.get_help().map(|h| h.to_string()).unwrap_or_default()
    }

    /// Regression: the help once said the proposal default was 48 × 1 while the budget was
    /// 24 × 2. Every mode's default in the help must be the constant the server uses.
    #[test]
    fn budget_flag_help_states_every_mode_default() {
        for mode in SearchMode::ALL {
            let b: SearchBudget = mode.default_budget();
            let std = format!("{}", b.perturbation_std);
            for (flag, value) in [
                ("uniform-samples", b.uniform_samples.to_string()),
                ("perturbations", b.perturbations.to_string()),
                ("iterations", b.iterations.to_string()),
            ] {
                let h = help(flag);
                let want = format!("{} {value}", mode.name());
                assert!(h.contains(&want), "--{flag}: {h:?} lacks {want:?}");
            }
            assert!(
                help("perturbation-std").contains(&std),
                "--perturbation-std lacks {std}"
            );
        }
    }
}
