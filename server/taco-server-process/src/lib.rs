//! The one way taco starts a `taco-server` of its own: the experiments (`taco-sim eval`) and
//! the end-to-end tests both run the real binary as a child process on `127.0.0.1:0`, wait for
//! its `listening on ADDR` line, talk to it over gRPC and kill it on drop.

use std::io::{BufRead, BufReader};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

pub use libc::{SIGINT, SIGKILL, SIGTERM};

/// Environment variable naming the server binary ([`ServerProcess::default_bin`]).
pub const SERVER_BIN_VAR: &str = "TACO_SERVER_BIN";
/// Environment variable with the child's `RUST_LOG` (default `warn`).
pub const SERVER_LOG_VAR: &str = "TACO_SERVER_LOG";
/// How long [`ServerProcess::start`] waits for the server to listen.
pub const START_TIMEOUT: Duration = Duration::from_secs(60);

/// Why a server could not be started or supervised.
#[derive(Debug, thiserror::Error)]
pub enum ProcessError {
    #[error("{path} missing: build it (cargo build --release -p taco-server), set {SERVER_BIN_VAR} or pass the server URLs", path = .0.display())]
    BinaryMissing(PathBuf),
    #[error("locating this executable: {0}")]
    CurrentExe(#[source] std::io::Error),
    #[error("spawning {path}: {source}", path = .path.display())]
    Spawn {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("taco-server exited before listening: {0}")]
    ExitedEarly(ExitStatus),
    #[error("taco-server ({model}) closed stdout before listening", model = .0.display())]
    ClosedStdout(PathBuf),
    #[error("taco-server did not listen within {0:?}")]
    StartTimeout(Duration),
    #[error("taco-server printed an address that does not parse: {0:?}")]
    BadAddress(String),
    #[error("taco-server did not exit within {0:?}")]
    ExitTimeout(Duration),
    #[error("kill({pid}, {signal}): {source}")]
    Signal {
        pid: u32,
        signal: i32,
        #[source]
        source: std::io::Error,
    },
    #[error("waiting for taco-server: {0}")]
    Wait(#[source] std::io::Error),
}

/// A running `taco-server` child process; killed (SIGKILL) on drop unless it already exited.
#[derive(Debug)]
pub struct ServerProcess {
    child: Child,
    addr: SocketAddr,
}

impl ServerProcess {
    /// The server binary: `$TACO_SERVER_BIN`, else `taco-server` next to this executable.
    pub fn default_bin() -> Result<PathBuf, ProcessError> {
        if let Some(p) = std::env::var_os(SERVER_BIN_VAR) {
            return Ok(p.into());
        }
        let exe = std::env::current_exe().map_err(ProcessError::CurrentExe)?;
        let p = exe.with_file_name("taco-server");
        if p.exists() {
            Ok(p)
        } else {
            Err(ProcessError::BinaryMissing(p))
        }
    }

    /// Starts `bin --model MODEL --listen 127.0.0.1:0 EXTRA…` and waits (≤ [`START_TIMEOUT`])
    /// for its `listening on ADDR` line. The child's log level is `$TACO_SERVER_LOG`, else
    /// `$RUST_LOG`, else `warn`; its stderr is this process's.
    pub fn start(bin: &Path, model: &Path, extra: &[&str]) -> Result<Self, ProcessError> {
        let log = std::env::var(SERVER_LOG_VAR)
            .or_else(|_| std::env::var("RUST_LOG"))
            .unwrap_or_else(|_| "warn".into());
        let mut child = Command::new(bin)
            .arg("--model")
            .arg(model)
            .args(["--listen", "127.0.0.1:0"])
            .args(extra)
            .env("RUST_LOG", log)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|source| ProcessError::Spawn {
                path: bin.to_path_buf(),
                source,
            })?;
        let stdout = child.stdout.take();
        // The guard first, so that the child is killed on every early return.
        let mut server = ServerProcess {
            child,
            addr: SocketAddr::from(([127, 0, 0, 1], 0)),
        };
        let Some(stdout) = stdout else {
            return Err(ProcessError::ClosedStdout(model.to_path_buf()));
        };
        let (tx, rx) = mpsc::channel();
        // Keeps draining stdout after the address so the child never blocks on a full pipe.
        std::thread::spawn(move || {
            let mut sent = false;
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if !sent && let Some(a) = line.strip_prefix("listening on ") {
                    sent = tx.send(a.trim().to_string()).is_ok();
                }
            }
        });
        let deadline = Instant::now() + START_TIMEOUT;
        loop {
            match rx.recv_timeout(Duration::from_millis(50)) {
                Ok(a) => {
                    server.addr = a.parse().map_err(|_| ProcessError::BadAddress(a))?;
                    return Ok(server);
                }
                Err(mpsc::RecvTimeoutError::Timeout) => {
                    if let Some(s) = server.child.try_wait().map_err(ProcessError::Wait)? {
                        return Err(ProcessError::ExitedEarly(s));
                    }
                    if Instant::now() > deadline {
                        return Err(ProcessError::StartTimeout(START_TIMEOUT));
                    }
                }
                Err(mpsc::RecvTimeoutError::Disconnected) => {
                    return Err(ProcessError::ClosedStdout(model.to_path_buf()));
                }
            }
        }
    }

    /// The address it listens on.
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// `http://ADDR`.
    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Sends `signal` ([`SIGTERM`], [`SIGINT`], [`SIGKILL`]) to the server.
    #[allow(unsafe_code)]
    pub fn signal(&self, signal: i32) -> Result<(), ProcessError> {
        let pid = self.pid();
        let raw = libc::pid_t::try_from(pid).map_err(|_| ProcessError::Signal {
            pid,
            signal,
            source: std::io::Error::from(std::io::ErrorKind::InvalidInput),
        })?;
        // SAFETY: kill(2) on our own child's pid; no memory is shared with the callee.
        let r = unsafe { libc::kill(raw, signal) };
        if r == 0 {
            Ok(())
        } else {
            Err(ProcessError::Signal {
                pid,
                signal,
                source: std::io::Error::last_os_error(),
            })
        }
    }

    /// Waits for the process to exit, at most `timeout`.
    pub fn wait_exit(&mut self, timeout: Duration) -> Result<ExitStatus, ProcessError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.child.try_wait().map_err(ProcessError::Wait)? {
                return Ok(s);
            }
            if Instant::now() >= deadline {
                return Err(ProcessError::ExitTimeout(timeout));
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
        }
        let _ = self.child.wait();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_binary_is_a_spawn_error() {
        let e = ServerProcess::start(
            Path::new("/nonexistent/taco-server"),
            Path::new("m.json"),
            &[],
        )
        .unwrap_err();
        assert!(matches!(e, ProcessError::Spawn { .. }), "{e}");
    }

    #[test]
    fn a_binary_that_exits_is_reported() {
        // `true` ignores its arguments and exits 0 without printing an address.
        let e = ServerProcess::start(Path::new("true"), Path::new("m.json"), &[]).unwrap_err();
        assert!(
            matches!(
                e,
                ProcessError::ExitedEarly(_) | ProcessError::ClosedStdout(_)
            ),
            "{e}"
        );
    }
}
