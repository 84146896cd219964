//! Software in the loop: the real Crazyflie firmware (the SITL build of `crazyflie-firmware`,
//! a GPL-3.0 test fixture vendored under `shared/vendor/crazyflie-firmware-sitl`, run as a
//! separate process and never linked) flies with taco's simulator as its physics, and
//! [`crate::crazyflie::CrazyflieVehicle`] talks to it over a CRTP link ([`link::SitlLink`])
//! exactly as it talks to a radio. This is what checks the bridge's assumptions about the
//! firmware (parameters, log blocks, the RPYT commander, arming, the watchdogs, the PID
//! cascade, the Kalman estimator fed by motion capture) against the firmware itself instead
//! of against taco's own emulation ([`crate::firmware`]).
//!
//! [`Sitl::start`] starts the `cf2` binary (built by [`build::build_cf2`]) by pid on a UDP
//! port of its own (the OS picks a free one), answers its handshake and runs the physics on a
//! thread, paced on the wall clock because the firmware's FreeRTOS POSIX port runs on it:
//!
//! - every 1 ms ([`IMU_PERIOD_S`], the stabilizer's 1 kHz `RATE_MAIN_LOOP`): one step of
//!   taco_sim's Crazyflie 2.0 model ([`taco_sim::dynamics::Model`]) with the latest motor
//!   PWM of the firmware through the Crazyflie 2.x PWM → thrust map
//!   ([`crate::units::motor_force_n`]) and the rotor speed for that thrust, then the IMU
//!   packet: the specific force and the body rates in the body frame;
//! - every 10 ms ([`SitlConfig::pose_period_s`]): the true pose as an external pose, the
//!   motion-capture path the TACO paper used (the firmware's Kalman filter fuses it), from
//!   the first motor packet on (poses during the firmware's start-up can hang it);
//! - a flat ground at the start height, as in [`crate::sim_vehicle`];
//! - every other packet of the firmware goes to the link, and the link's packets to the
//!   firmware ([`wire::translate_uplink`] for the supervisor port).
//!
//! Once the stabilizer runs, each step waits for the firmware's answer to the previous IMU
//! packet (lockstep, see [`physics`]), so the motors run on the command computed from the
//! latest sample as on the vehicle, however the host schedules the firmware.
//!
//! The firmware process and the physics thread run in the real-time scheduling class
//! (`SCHED_RR`, priority [`REALTIME_PRIORITY`]) where the OS grants it (root, `CAP_SYS_NICE`
//! or an `RLIMIT_RTPRIO` of at least that; [`SitlConfig::realtime`]): they are the vehicle,
//! whose stabilizer has a processor of its own. At normal priority, with two busy loops beside
//! a build on this 2-core machine, the physics got out 320–430 IMU packets a second instead
//! of 1000, the firmware's clock lost 18–23 % of its ticks, and the figure-8 crashed. The
//! bridge, crazyflie-lib and the server keep their normal priority, as on a ground station.
//! Where real time is refused the SITL runs at normal priority and says so
//! ([`SitlTelemetry::realtime`]).
//!
//! A [`LinkSwitch`] cuts the CRTP link (the firmware and the physics run on); a link cut in
//! both directions for [`SitlConfig::link_timeout_s`] is reported lost, as a radio reports a
//! link without acknowledgements. The firmware process is killed when the [`Sitl`] is
//! dropped (also when a test panics).

pub mod build;
pub mod link;
pub mod wire;

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use taco_core::FieldError;
use taco_sim::dynamics::{Model, StateX4, VehicleState};
use taco_sim::lanes::{LANES, splat};
use taco_sim::params::VehicleParams;
use tokio::sync::{mpsc, watch};

use crate::crazyflie::{CrazyflieConfig, CrazyflieVehicle};
use crate::error::BridgeError;
use crate::position::{euler_zyx, quat_from_euler_zyx, tilt_rad};
use crate::sim_vehicle::{CRASH_TILT_DEG, CRASH_TOUCHDOWN_M_S, LinkFault, LinkSwitch};
use crate::units::{GRAVITY_M_S2, motor_force_n};
use wire::FromFirmware;

/// The IMU period, s: the firmware's stabilizer runs one iteration per sensor packet and
/// expects 1 kHz (`RATE_MAIN_LOOP`, `stabilizer_types.h`; sensors_sitl.c's filters are set
/// for 1000 Hz).
pub const IMU_PERIOD_S: f64 = 0.001;

/// The `SCHED_RR` priority of the firmware and the physics thread (1..=99; low: kernel
/// threads and anything else real-time stay above).
pub const REALTIME_PRIORITY: i32 = 10;

/// Why the SITL could not be built or run.
#[derive(Debug, thiserror::Error)]
pub enum SitlError {
    #[error(
        "`{tool}` is needed to build the Crazyflie firmware (SITL) but does not run: install it (Debian: apt-get install {package})"
    )]
    ToolMissing {
        tool: &'static str,
        package: &'static str,
    },
    #[error("{doing}: {source}")]
    Io {
        doing: String,
        #[source]
        source: std::io::Error,
    },
    #[error(
        "{}: the SITL patch does not apply (expected the line `{expected}` once)",
        file.display()
    )]
    PatchDoesNotApply { file: PathBuf, expected: String },
    #[error("building the firmware: {step} failed (log {}):\n{tail}", log.display())]
    BuildFailed {
        step: &'static str,
        log: PathBuf,
        tail: String,
    },
    #[error(
        "{} is not the Crazyflie firmware's SITL tree (no {} or no cf2 after the build)",
        .0.display(),
        build::PROTOCOL_HEADER
    )]
    NotAFirmwareTree(PathBuf),
    #[error("the firmware sent no handshake within {waited_s} s (its output: {})", log.display())]
    NoHandshake { waited_s: f64, log: PathBuf },
    #[error(
        "the firmware did not calibrate its gyroscope within {waited_s} s ({imu_sent} IMU packets sent, {from_firmware} packets received; its output: {})",
        log.display()
    )]
    NotReady {
        waited_s: f64,
        imu_sent: u64,
        from_firmware: u64,
        log: PathBuf,
    },
    #[error("the firmware process exited ({status}; its output: {})", log.display())]
    Exited { status: String, log: PathBuf },
    #[error(transparent)]
    Invalid(#[from] FieldError),
    #[error(transparent)]
    Sim(#[from] taco_sim::SimError),
}

/// How to run the SITL.
#[derive(Debug, Clone, PartialEq)]
pub struct SitlConfig {
    /// The `cf2` binary ([`build::build_cf2`]).
    pub firmware_bin: PathBuf,
    /// Where the firmware's standard output and error go.
    pub firmware_log: PathBuf,
    /// The physics (taco_sim's Crazyflie 2.0 preset by default).
    pub params: VehicleParams,
    /// Where it sits before take-off; the ground is the plane z = start z.
    pub start_pos_world_m: [f64; 3],
    pub start_yaw_rad: f64,
    /// External pose period, s (motion capture; 10 ms: 100 Hz).
    pub pose_period_s: f64,
    /// A link cut in both directions is reported lost after this long, s.
    pub link_timeout_s: f64,
    /// How long to wait for the firmware's handshake, s.
    pub ready_timeout_s: f64,
    /// Run the firmware and the physics thread as real-time threads where permitted (see the
    /// module docs).
    pub realtime: bool,
}

impl SitlConfig {
    /// The defaults for the binary `firmware_bin`, logging to `firmware_log`.
    pub fn new(firmware_bin: PathBuf, firmware_log: PathBuf) -> Self {
        Self {
            firmware_bin,
            firmware_log,
            params: VehicleParams::crazyflie(),
            start_pos_world_m: [0.0; 3],
            start_yaw_rad: 0.0,
            pose_period_s: 0.01,
            link_timeout_s: 1.0,
            ready_timeout_s: 15.0,
            realtime: true,
        }
    }

    /// Fails with [`SitlError::Invalid`] naming the field.
    pub fn validate(&self) -> Result<(), SitlError> {
        self.params.validate().map_err(|e| e.under("params"))?;
        let pos = self.start_pos_world_m;
        if !pos
            .iter()
            .chain([&self.start_yaw_rad])
            .all(|v| v.is_finite())
        {
            return Err(FieldError::new(
                "start_pos_world_m",
                format!(
                    "start pose must be finite, got {pos:?}, yaw {}",
                    self.start_yaw_rad
                ),
            )
            .into());
        }
        for (field, v, lo, hi) in [
            ("pose_period_s", self.pose_period_s, IMU_PERIOD_S, 1.0),
            ("link_timeout_s", self.link_timeout_s, 0.01, 60.0),
            ("ready_timeout_s", self.ready_timeout_s, 0.1, 600.0),
        ] {
            if !(lo..=hi).contains(&v) {
                return Err(
                    FieldError::new(field, format!("must be in {lo} ..= {hi} s, got {v}")).into(),
                );
            }
        }
        if !self.firmware_bin.is_file() {
            return Err(FieldError::new(
                "firmware_bin",
                format!("{} is not a file", self.firmware_bin.display()),
            )
            .into());
        }
        Ok(())
    }
}

/// One sample of the true flight, every 10 ms.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoint {
    pub t_s: f64,
    pub pos_world_m: [f64; 3],
    pub tilt_rad: f64,
    pub motors_on: bool,
    /// The largest of the four PWM ratios (65535: a motor at full power).
    pub max_pwm: u16,
}

/// What happened in the SITL (times in s since [`Sitl::start`]).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SitlTelemetry {
    pub time_s: f64,
    pub state: Option<VehicleState>,
    /// The latest PWM ratios of M1..M4.
    pub pwm_m1_m4: [u16; 4],
    pub airborne: bool,
    pub max_altitude_m: f64,
    pub max_tilt_rad: f64,
    /// Largest vertical speed at a ground contact, m/s.
    pub max_touchdown_speed_m_s: f64,
    /// A touchdown faster than 1.5 m/s or more than 60° tilted.
    pub crashed: bool,
    pub motors_on: bool,
    /// Last time the motors went from spinning to all off.
    pub motors_off_at_s: Option<f64>,
    pub gyro_calibrated_at_s: Option<f64>,
    pub imu_sent: u64,
    pub poses_sent: u64,
    pub motor_packets: u64,
    /// CRTP packets relayed client → firmware and firmware → client.
    pub to_firmware: u64,
    pub to_client: u64,
    /// Packets lost to a cut link (both directions).
    pub lost_to_cut: u64,
    /// Supervisor-port packets of the client: arming requests (not forwarded), emergency
    /// stops (sent as the localization service's), others (not forwarded).
    pub arm_requests: u64,
    pub emergency_stops: u64,
    pub supervisor_dropped: u64,
    /// Physics steps that started more than 2 ms late, and the largest delay, ms.
    pub late_steps: u64,
    pub max_lag_ms: f64,
    /// Steps that waited for the firmware's answer to the last IMU packet (it came later than
    /// the next step was due), answers that did not come within [`REPLY_TIMEOUT`], and how far
    /// the simulated time fell behind the wall clock, ms (see [`physics`]).
    pub late_replies: u64,
    pub reply_timeouts: u64,
    pub max_behind_ms: f64,
    /// The mean of how far behind, ms, over the steps since the stabilizer runs.
    pub mean_behind_ms: f64,
    /// The firmware and the physics thread ran as real-time threads ([`SitlConfig::realtime`]
    /// and permitted); why not, where they did not.
    pub realtime: bool,
    pub realtime_refused: Option<String>,
    pub link_cut_at_s: Option<f64>,
    pub link_lost_at_s: Option<f64>,
    pub trace: Vec<TracePoint>,
    pub firmware_exit: Option<String>,
}

struct Shared {
    socket: UdpSocket,
    firmware_addr: SocketAddr,
    child: Mutex<Child>,
    stop: AtomicBool,
    switch: LinkSwitch,
    /// Why the CRTP link is gone (latched).
    lost: watch::Sender<Option<String>>,
    telemetry: Mutex<SitlTelemetry>,
    t0: Instant,
    log: PathBuf,
}

impl Shared {
    fn tel(&self) -> std::sync::MutexGuard<'_, SitlTelemetry> {
        self.telemetry.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn mark_lost(&self, why: String) {
        self.lost.send_if_modified(|l| {
            if l.is_none() {
                *l = Some(why);
                true
            } else {
                false
            }
        });
    }

    fn exited(&self) -> Option<String> {
        let mut c = self.child.lock().unwrap_or_else(|p| p.into_inner());
        match c.try_wait() {
            Ok(Some(s)) => Some(s.to_string()),
            Ok(None) => None,
            Err(e) => Some(format!("unknown: {e}")),
        }
    }
}

/// A running SITL: the firmware process, the physics thread and the CRTP link (see the module
/// docs).
pub struct Sitl {
    shared: Arc<Shared>,
    link: Option<link::SitlLink>,
    thread: Option<JoinHandle<()>>,
    port: u16,
    pid: u32,
    attempts: u32,
}

/// How long one start may take to calibrate the gyroscope, s (it takes about 1.1 s: 1024
/// samples and at least 1 s of ticks, `sensorsFindBiasValue`, sensors_sitl.c).
pub const CALIBRATION_TIMEOUT_S: f64 = 3.5;
/// How many times [`Sitl::start`] starts the firmware before it gives up.
pub const START_ATTEMPTS: u32 = 6;

fn io(doing: impl Into<String>) -> impl FnOnce(std::io::Error) -> SitlError {
    let doing = doing.into();
    move |source| SitlError::Io { doing, source }
}

impl Sitl {
    /// Starts the firmware and the physics and returns once the firmware has calibrated its
    /// gyroscope (its estimator runs from then on); see the module docs.
    ///
    /// The firmware hangs before its calibration in some starts (here 1 in 11 with the IMU
    /// paced by spinning until the stabilizer runs; 4 in 14 with sleeping; more with bursts,
    /// see [`physics`]): a start that has not
    /// calibrated within [`CALIBRATION_TIMEOUT_S`] is killed and retried, up to
    /// [`START_ATTEMPTS`] times in all ([`Sitl::start_attempts`] says how many it took).
    pub fn start(cfg: SitlConfig) -> Result<Self, SitlError> {
        cfg.validate()?;
        let mut attempt = 1;
        loop {
            match Self::start_once(&cfg) {
                Ok(mut s) => {
                    s.attempts = attempt;
                    return Ok(s);
                }
                Err(SitlError::NotReady { .. }) if attempt < START_ATTEMPTS => {
                    tracing::warn!(
                        "the SITL firmware did not calibrate within {CALIBRATION_TIMEOUT_S} s (start {attempt} of {START_ATTEMPTS}): restarting it"
                    );
                    attempt += 1;
                }
                Err(e) => return Err(e),
            }
        }
    }

    fn start_once(cfg: &SitlConfig) -> Result<Self, SitlError> {
        let model = Model::new(cfg.params.clone(), IMU_PERIOD_S, 1)?;
        let socket = UdpSocket::bind("127.0.0.1:0").map_err(io("binding the SITL's UDP port"))?;
        let port = socket
            .local_addr()
            .map_err(io("reading the UDP port"))?
            .port();
        let log = std::fs::File::create(&cfg.firmware_log)
            .map_err(io(format!("creating {}", cfg.firmware_log.display())))?;
        let log2 = log.try_clone().map_err(io("duplicating the log file"))?;
        // Line-buffered through coreutils' stdbuf where there is one: the firmware prints with
        // printf and is killed, so a fully buffered log would lose its last lines.
        let mut cmd = if line_buffering() {
            let mut c = Command::new("stdbuf");
            c.args(["-oL", "-eL"]).arg(&cfg.firmware_bin);
            c
        } else {
            Command::new(&cfg.firmware_bin)
        };
        cmd.arg(port.to_string())
            .arg("127.0.0.1")
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log2);
        // Spawned from a thread of its own that is real-time first: the process and every
        // thread its FreeRTOS creates inherit the policy (sched(7)), with no window in which
        // one of them runs at normal priority.
        let (spawned, refused) = std::thread::scope(|s| {
            s.spawn(|| {
                let refused = if cfg.realtime {
                    set_realtime(REALTIME_PRIORITY).err()
                } else {
                    None
                };
                (cmd.spawn(), refused)
            })
            .join()
            .unwrap_or_else(|p| std::panic::resume_unwind(p))
        });
        let mut child = spawned.map_err(io(format!("starting {}", cfg.firmware_bin.display())))?;
        if let Some(e) = &refused {
            tracing::warn!(
                "the SITL firmware runs at normal priority (SCHED_RR {REALTIME_PRIORITY} refused: {e}): on a loaded machine its timing suffers"
            );
        }
        let pid = child.id();
        tracing::info!("SITL firmware pid {pid}, simulator on 127.0.0.1:{port}");
        let t0 = Instant::now();
        // The handshake (socketlink.c): the firmware sends 0xF3 until it hears 0xF3 back.
        let handshake = (|| -> Result<SocketAddr, SitlError> {
            socket
                .set_read_timeout(Some(Duration::from_millis(50)))
                .map_err(io("setting a socket timeout"))?;
            let mut buf = [0u8; 64];
            while t0.elapsed().as_secs_f64() < cfg.ready_timeout_s {
                if let Ok(Some(s)) = child.try_wait() {
                    return Err(SitlError::Exited {
                        status: s.to_string(),
                        log: cfg.firmware_log.clone(),
                    });
                }
                if let Ok((n, from)) = socket.recv_from(&mut buf)
                    && classify_is_handshake(&buf[..n])
                {
                    socket
                        .send_to(&[wire::HANDSHAKE], from)
                        .map_err(io("answering the firmware's handshake"))?;
                    return Ok(from);
                }
            }
            Err(SitlError::NoHandshake {
                waited_s: cfg.ready_timeout_s,
                log: cfg.firmware_log.clone(),
            })
        })();
        let firmware_addr = match handshake {
            Ok(a) => a,
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(e);
            }
        };
        if let Err(e) = socket.set_nonblocking(true) {
            let _ = child.kill();
            let _ = child.wait();
            return Err(io("making the socket non-blocking")(e));
        }
        let (lost, lost_rx) = watch::channel(None);
        let shared = Arc::new(Shared {
            socket,
            firmware_addr,
            child: Mutex::new(child),
            stop: AtomicBool::new(false),
            switch: LinkSwitch::default(),
            lost,
            telemetry: Mutex::new(SitlTelemetry {
                realtime: cfg.realtime && refused.is_none(),
                realtime_refused: refused.map(|e| e.to_string()),
                ..Default::default()
            }),
            t0,
            log: cfg.firmware_log.clone(),
        });
        let (down_tx, down_rx) = mpsc::unbounded_channel();
        let thread = {
            let (shared, cfg) = (shared.clone(), cfg.clone());
            std::thread::Builder::new()
                .name("sitl-physics".into())
                .spawn(move || {
                    let want = shared.tel().realtime;
                    if want && let Err(e) = set_realtime(REALTIME_PRIORITY) {
                        tracing::warn!("the SITL physics thread runs at normal priority: {e}");
                        let mut t = shared.tel();
                        t.realtime = false;
                        t.realtime_refused = Some(e.to_string());
                    }
                    physics(&shared, &cfg, &model, &down_tx)
                })
                .map_err(io("spawning the physics thread"))?
        };
        let mut sitl = Self {
            link: Some(link::SitlLink::new(shared.clone(), down_rx, lost_rx)),
            shared,
            thread: Some(thread),
            port,
            pid,
            attempts: 1,
        };
        let since = Instant::now();
        loop {
            {
                // The notice can be lost to a full transmit queue; the stabilizer sends motor
                // commands only once the sensors are calibrated (stabilizer.c).
                let t = sitl.shared.tel();
                if t.gyro_calibrated_at_s.is_some() || t.motor_packets > 0 {
                    break;
                }
            }
            if let Some(status) = sitl.shared.exited() {
                return Err(SitlError::Exited {
                    status,
                    log: cfg.firmware_log.clone(),
                });
            }
            if since.elapsed().as_secs_f64() > CALIBRATION_TIMEOUT_S {
                let t = sitl.telemetry();
                return Err(SitlError::NotReady {
                    waited_s: CALIBRATION_TIMEOUT_S,
                    imu_sent: t.imu_sent,
                    from_firmware: t.motor_packets + t.to_client + t.lost_to_cut,
                    log: cfg.firmware_log.clone(),
                });
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        // The estimator has run on the IMU and the poses for this long when this returns.
        std::thread::sleep(Duration::from_millis(300));
        sitl.port = port;
        Ok(sitl)
    }

    /// The CRTP link for `crazyflie-lib` (once).
    pub fn take_connection(&mut self) -> Option<crazyflie_link::Connection> {
        self.link
            .take()
            .map(|l| crazyflie_link::Connection::new(Box::new(l)))
    }

    /// The switch that cuts the CRTP link.
    pub fn link_switch(&self) -> LinkSwitch {
        self.shared.switch.clone()
    }

    /// What happened so far.
    pub fn telemetry(&self) -> SitlTelemetry {
        self.shared.tel().clone()
    }

    /// How many starts it took (see [`Sitl::start`], [`start_connected`]).
    pub fn start_attempts(&self) -> u32 {
        self.attempts
    }

    /// The firmware process's id.
    pub fn firmware_pid(&self) -> u32 {
        self.pid
    }

    /// The simulator's UDP port (the firmware's is its own, picked by the OS).
    pub fn port(&self) -> u16 {
        self.port
    }

    /// The firmware's output.
    pub fn firmware_log(&self) -> &Path {
        &self.shared.log
    }

    /// Seconds since the start.
    pub fn now_s(&self) -> f64 {
        self.shared.t0.elapsed().as_secs_f64()
    }
}

/// Puts the calling thread in the `SCHED_RR` class at `priority` (threads and processes it
/// starts inherit it).
#[cfg(target_os = "linux")]
fn set_realtime(priority: i32) -> std::io::Result<()> {
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: sched_setscheduler(2) with pid 0 changes only the calling thread's policy; it
    // reads `param`, a valid sched_param alive for the call, and touches no other memory.
    #[allow(unsafe_code)]
    let r = unsafe { libc::sched_setscheduler(0, libc::SCHED_RR, &param) };
    if r == 0 {
        Ok(())
    } else {
        Err(std::io::Error::last_os_error())
    }
}

#[cfg(not(target_os = "linux"))]
fn set_realtime(_priority: i32) -> std::io::Result<()> {
    Err(std::io::Error::new(
        std::io::ErrorKind::Unsupported,
        "real-time scheduling is only set up on Linux",
    ))
}

fn line_buffering() -> bool {
    Command::new("stdbuf")
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Starts the SITL ([`Sitl::start`]) and connects a [`CrazyflieVehicle`] to it over its CRTP
/// link, with `vehicle.connect_timeout` for the connection (TOCs included; 0.7 s here).
/// On a loaded machine one start in about a dozen connected in 13 s and then delivered its
/// log with gaps over 200 ms; a connection slower than the timeout restarts the firmware, up
/// to [`START_ATTEMPTS`] starts in all (counting [`Sitl::start`]'s).
pub fn start_connected(
    cfg: &SitlConfig,
    vehicle: &CrazyflieConfig,
    rt: &tokio::runtime::Handle,
) -> Result<(Sitl, CrazyflieVehicle), BridgeError> {
    let mut attempt = 1;
    loop {
        let mut sitl = Sitl::start(cfg.clone())?;
        let Some(link) = sitl.take_connection() else {
            unreachable!("a fresh SITL has its link");
        };
        match rt.block_on(CrazyflieVehicle::connect_link(link, vehicle)) {
            Ok(v) => {
                sitl.attempts += attempt - 1;
                return Ok((sitl, v));
            }
            Err(BridgeError::ConnectTimeout { .. }) if attempt < START_ATTEMPTS => {
                tracing::warn!(
                    "no connection to the SITL firmware within {:.1} s (start {attempt} of {START_ATTEMPTS}): restarting it",
                    vehicle.connect_timeout.as_secs_f64()
                );
                attempt += 1;
            }
            Err(e) => return Err(e),
        }
    }
}

fn classify_is_handshake(d: &[u8]) -> bool {
    wire::classify(d) == FromFirmware::Handshake
}

impl Drop for Sitl {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
        self.shared.mark_lost("the SITL was stopped".into());
        let mut c = self.shared.child.lock().unwrap_or_else(|p| p.into_inner());
        let _ = c.kill();
        let _ = c.wait();
    }
}

/// `v` (world frame) in the body frame of `q` (world_from_body, x y z w): Rᵀ v.
pub fn world_to_body(q: [f64; 4], v: [f64; 3]) -> [f64; 3] {
    let [x, y, z, w] = q;
    // R's columns are the body axes in the world frame; Rᵀ v is their dot products with v.
    let r = [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ],
        [
            2.0 * (x * y - w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z + w * x),
        ],
        [
            2.0 * (x * z + w * y),
            2.0 * (y * z - w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ];
    r.map(|axis| axis[0] * v[0] + axis[1] * v[1] + axis[2] * v[2])
}

/// The specific force (what an accelerometer reads), body frame, m/s², over a step from
/// `before` to `after` of `dt_s`: the mean acceleration minus gravity.
pub fn specific_force_body_m_s2(
    before: &VehicleState,
    after: &VehicleState,
    dt_s: f64,
) -> [f64; 3] {
    let a: [f64; 3] =
        std::array::from_fn(|i| (after.vel_world_m_s[i] - before.vel_world_m_s[i]) / dt_s);
    world_to_body(after.quat_xyzw, [a[0], a[1], a[2] + GRAVITY_M_S2])
}

/// The rotor speed commands for the firmware's PWM ratios M1..M4 (taco_sim's order), rad/s.
pub fn rotor_commands_rad_s(params: &VehicleParams, pwm_m1_m4: [u16; 4]) -> [f64; 4] {
    wire::pwm_in_rotor_order(pwm_m1_m4).map(|p| (motor_force_n(f64::from(p)) / params.k_eta).sqrt())
}

/// The flat ground (as [`crate::sim_vehicle`]'s): below it, the vehicle stops, level.
fn ground_contact(s: &mut VehicleState, ground_z_m: f64, tel: &mut SitlTelemetry) {
    let tilt = tilt_rad(s.quat_xyzw);
    if s.is_finite() {
        tel.max_tilt_rad = tel.max_tilt_rad.max(tilt);
        tel.max_altitude_m = tel.max_altitude_m.max(s.pos_world_m[2]);
    } else {
        tel.crashed = true;
    }
    if s.pos_world_m[2] < ground_z_m {
        if tel.airborne {
            let v = -s.vel_world_m_s[2];
            tel.max_touchdown_speed_m_s = tel.max_touchdown_speed_m_s.max(v);
            if v > CRASH_TOUCHDOWN_M_S || tilt > CRASH_TILT_DEG.to_radians() {
                tel.crashed = true;
            }
        }
        tel.airborne = false;
        s.pos_world_m[2] = ground_z_m;
        s.vel_world_m_s = [0.0; 3];
        s.omega_body_rad_s = [0.0; 3];
        let yaw = euler_zyx(s.quat_xyzw)[2];
        s.quat_xyzw = quat_from_euler_zyx(0.0, 0.0, yaw);
    } else if s.pos_world_m[2] > ground_z_m + 0.01 {
        tel.airborne = true;
    }
}

/// What one pass over the firmware's datagrams found.
struct Drained {
    motor_packets: u64,
}

/// Handles everything the firmware sent so far: motor packets (the latest sets `pwm`), the
/// gyro-calibration notice, and CRTP for the client (relayed unless the link is cut).
fn drain(
    shared: &Shared,
    tel: &mut SitlTelemetry,
    pwm: &mut [u16; 4],
    fault: LinkFault,
    t_s: f64,
    downlink: &mpsc::UnboundedSender<Vec<u8>>,
) -> Drained {
    let mut buf = [0u8; 64];
    let mut d = Drained { motor_packets: 0 };
    while let Ok((n, from)) = shared.socket.recv_from(&mut buf) {
        if from != shared.firmware_addr {
            continue;
        }
        match wire::classify(&buf[..n]) {
            FromFirmware::Motors(p) => {
                *pwm = p;
                tel.motor_packets += 1;
                d.motor_packets += 1;
            }
            FromFirmware::GyroCalibrated => {
                tel.gyro_calibrated_at_s.get_or_insert(t_s);
            }
            FromFirmware::Crtp(c) => {
                if fault == LinkFault::None {
                    let _ = downlink.send(c.to_vec());
                    tel.to_client += 1;
                } else {
                    tel.lost_to_cut += 1;
                }
            }
            FromFirmware::Handshake | FromFirmware::OtherSim(_) | FromFirmware::Malformed(_) => {}
        }
    }
    d
}

/// The physics thread (see the module docs).
///
/// Once the stabilizer runs, the physics is in lockstep with it: the firmware answers every
/// IMU packet with one motor packet (one stabilizer iteration per sensor packet, a motor
/// packet per iteration: build patches 3 to 5), and each step waits for the answer to the
/// previous IMU packet, at most [`REPLY_TIMEOUT`] after it was sent. So the motors always run
/// on the command computed from the latest sample, as on the vehicle, however late the host
/// schedules the firmware; a late answer stretches the simulated time a little instead of
/// delaying the rate loop (a millisecond of delay there made it oscillate: bridge README,
/// SITL section). The steps after a wait come faster (at least [`MIN_IMU_GAP`] apart) until
/// the simulation is back on the wall clock; more than [`MAX_LOCKSTEP_LAG_STEPS`] behind, the
/// steps due beyond that are integrated at once. A missing answer ends the lockstep until
/// the next motor packet (the firmware stopped or lost the packet).
fn physics(
    shared: &Shared,
    cfg: &SitlConfig,
    model: &Model,
    downlink: &mpsc::UnboundedSender<Vec<u8>>,
) {
    let mut state = VehicleState::hover_at(&cfg.params, cfg.start_pos_world_m);
    state.rotor_rad_s = [0.0; 4];
    state.quat_xyzw = quat_from_euler_zyx(0.0, 0.0, cfg.start_yaw_rad);
    let ground_z_m = cfg.start_pos_world_m[2];
    let pose_every = ((cfg.pose_period_s / IMU_PERIOD_S).round() as u64).max(1);
    let mut pwm = [0u16; 4];
    let mut cut_since: Option<Instant> = None;
    let start = Instant::now();
    let send = |d: &[u8]| {
        let _ = shared.socket.send_to(d, shared.firmware_addr);
    };
    let mut k: u64 = 0;
    let mut last_imu: Option<Instant> = None;
    let mut running = false;
    // In lockstep, and the IMU packets sent since that the firmware has not answered yet.
    let mut lockstep = false;
    let mut owed: u64 = 0;
    let mut behind_steps: u64 = 0;
    // A real-time thread's sleep ends on time (no timer slack): it spins only briefly, and
    // a spinning real-time thread would take the processor from everything else.
    let realtime = shared.tel().realtime;
    let (spin, start_up_spin) = if realtime {
        (REALTIME_SPIN, REALTIME_SPIN)
    } else {
        (SPIN, START_UP_SPIN)
    };
    loop {
        if shared.stop.load(Ordering::Acquire) {
            return;
        }
        // Wait for the next step, at least MIN_IMU_GAP after the last IMU packet. Packets in
        // bursts hung the firmware at start-up (a Python probe sending 5 IMU packets every
        // 5 ms hung it in 4 of 6 starts, one every 1 ms in none of 12), so a late step
        // integrates the missed ones and sends one IMU packet, never a burst.
        let due = start + Duration::from_secs_f64(k as f64 * IMU_PERIOD_S);
        // Until the stabilizer runs, not even the catch-up goes faster than 1 kHz.
        let gap = if running {
            MIN_IMU_GAP
        } else {
            START_UP_IMU_GAP
        };
        let due = last_imu.map_or(due, |l| due.max(l + gap));
        let lag_ms = wait_until(due, if running { spin } else { start_up_spin });
        let fault = shared.switch.get();
        let t_s = shared.t0.elapsed().as_secs_f64();
        // The firmware's answers; in lockstep, the one to the last IMU packet.
        let mut waited = false;
        loop {
            let d = drain(shared, &mut shared.tel(), &mut pwm, fault, t_s, downlink);
            if d.motor_packets > 0 {
                lockstep = true;
            }
            owed = owed.saturating_sub(d.motor_packets);
            if !lockstep || owed == 0 {
                break;
            }
            if last_imu.is_some_and(|l| l.elapsed() >= REPLY_TIMEOUT) {
                shared.tel().reply_timeouts += 1;
                lockstep = false;
                owed = 0;
                break;
            }
            waited = true;
            std::thread::sleep(REPLY_POLL);
        }
        let now = Instant::now();
        let behind = now.saturating_duration_since(start).as_secs_f64() / IMU_PERIOD_S;
        let lead = (behind.floor() as u64 + 1).saturating_sub(k);
        let steps = if lockstep {
            lead.saturating_sub(MAX_LOCKSTEP_LAG_STEPS)
                .clamp(1, MAX_CATCH_UP_STEPS)
        } else {
            lead.clamp(1, MAX_CATCH_UP_STEPS)
        };
        let mut tel = shared.tel();
        if lag_ms > 2.0 {
            tel.late_steps += 1;
        }
        tel.max_lag_ms = tel.max_lag_ms.max(lag_ms);
        if waited {
            tel.late_replies += 1;
        }
        if running {
            let behind_ms = lead.saturating_sub(1) as f64 * IMU_PERIOD_S * 1e3;
            tel.max_behind_ms = tel.max_behind_ms.max(behind_ms);
            behind_steps += 1;
            tel.mean_behind_ms += (behind_ms - tel.mean_behind_ms) / behind_steps as f64;
        }
        // The physics steps due, on the latest motor command; one IMU packet.
        let cmd = rotor_commands_rad_s(&cfg.params, pwm);
        let mut f = [0.0; 3];
        let mut pose_due = false;
        for _ in 0..steps {
            let x = StateX4::from_lanes(&[state; LANES]);
            let mut next = model.step(&x, &cmd.map(splat)).lane(0);
            ground_contact(&mut next, ground_z_m, &mut tel);
            f = specific_force_body_m_s2(&state, &next, IMU_PERIOD_S);
            state = next;
            pose_due |= k.is_multiple_of(pose_every);
            if k.is_multiple_of(10) {
                tel.trace.push(TracePoint {
                    t_s,
                    pos_world_m: state.pos_world_m,
                    tilt_rad: tilt_rad(state.quat_xyzw),
                    motors_on: pwm.iter().any(|p| *p > 0),
                    max_pwm: pwm.iter().copied().max().unwrap_or(0),
                });
            }
            k += 1;
        }
        send(&wire::imu_packet(f, state.omega_body_rad_s));
        last_imu = Some(Instant::now());
        tel.imu_sent += 1;
        if lockstep {
            owed += 1;
        }
        // Poses only once the stabilizer runs: poses during the firmware's start-up hung it
        // before its gyroscope calibration in 2 of 6 starts (the Python probe, one IMU packet
        // per ms and a pose every 10 ms).
        running = tel.gyro_calibrated_at_s.is_some() || tel.motor_packets > 0;
        if running && pose_due {
            send(&wire::ext_pose_packet(state.pos_world_m, state.quat_xyzw));
            tel.poses_sent += 1;
        }
        let on = pwm.iter().any(|p| *p > 0);
        if tel.motors_on && !on {
            tel.motors_off_at_s = Some(t_s);
        }
        tel.motors_on = on;
        tel.pwm_m1_m4 = pwm;
        tel.time_s = t_s;
        tel.state = Some(state);
        // The link: a radio link without acknowledgements for the timeout is lost.
        if fault == LinkFault::Total {
            let since = *cut_since.get_or_insert_with(Instant::now);
            tel.link_cut_at_s.get_or_insert(t_s);
            if since.elapsed().as_secs_f64() >= cfg.link_timeout_s && tel.link_lost_at_s.is_none() {
                tel.link_lost_at_s = Some(t_s);
                shared.mark_lost(format!(
                    "no acknowledgement for {:.1} s",
                    cfg.link_timeout_s
                ));
            }
        } else {
            cut_since = None;
        }
        if tel.imu_sent.is_multiple_of(100)
            && tel.firmware_exit.is_none()
            && let Some(status) = shared.exited()
        {
            tracing::error!("the SITL firmware exited: {status}");
            tel.firmware_exit = Some(status.clone());
            shared.mark_lost(format!("the firmware process exited ({status})"));
        }
    }
}

/// How long a step waits for the firmware's answer to the last IMU packet (see [`physics`];
/// it normally comes within 0.9 ms).
pub const REPLY_TIMEOUT: Duration = Duration::from_millis(10);
/// In lockstep, how far the simulation may fall behind the wall clock, steps, before the
/// steps beyond are integrated at once.
const MAX_LOCKSTEP_LAG_STEPS: u64 = 20;

/// The shortest time between two IMU packets (see [`physics`]), and before the firmware's
/// stabilizer runs.
const MIN_IMU_GAP: Duration = Duration::from_micros(500);
const START_UP_IMU_GAP: Duration = Duration::from_micros(950);
/// A step later than this many periods is not caught up (the physics then runs slow).
const MAX_CATCH_UP_STEPS: u64 = 50;
/// How long before a deadline the wait stops sleeping and spins (sleeps overshoot).
const SPIN: Duration = Duration::from_micros(150);

/// Until the stabilizer runs, the wait only spins (a steady 1 kHz from the first packet).
const START_UP_SPIN: Duration = Duration::from_millis(2);
/// The spin of a real-time physics thread, from start-up on.
const REALTIME_SPIN: Duration = Duration::from_micros(30);
/// How often a step waiting for the firmware's answer looks for it.
const REPLY_POLL: Duration = Duration::from_micros(20);

/// Sleeps, then spins for the last `spin`, until `due`; returns how late it is already, ms.
fn wait_until(due: Instant, spin: Duration) -> f64 {
    let now = Instant::now();
    if now >= due {
        return (now - due).as_secs_f64() * 1e3;
    }
    if due - now > spin {
        std::thread::sleep(due - now - spin);
    }
    while Instant::now() < due {
        std::thread::yield_now();
    }
    0.0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_vehicle_at_rest_reads_one_g_up_in_its_body_frame() {
        let p = VehicleParams::crazyflie();
        let s = VehicleState::hover_at(&p, [0.0, 0.0, 1.0]);
        let f = specific_force_body_m_s2(&s, &s, IMU_PERIOD_S);
        assert!(
            (f[2] - GRAVITY_M_S2).abs() < 1e-12 && f[0].abs() < 1e-12,
            "{f:?}"
        );
        // Rolled by +90° (right-handed about x): the world's up is the body's +y.
        let mut r = s;
        r.quat_xyzw = quat_from_euler_zyx(std::f64::consts::FRAC_PI_2, 0.0, 0.0);
        let f = specific_force_body_m_s2(&r, &r, IMU_PERIOD_S);
        assert!(
            (f[1] - GRAVITY_M_S2).abs() < 1e-9 && f[2].abs() < 1e-9,
            "{f:?}"
        );
        // Pitched nose down by 30° (+pitch): the world's up has a body −x component.
        r.quat_xyzw = quat_from_euler_zyx(0.0, 30f64.to_radians(), 0.0);
        let f = specific_force_body_m_s2(&r, &r, IMU_PERIOD_S);
        assert!((f[0] + GRAVITY_M_S2 * 0.5).abs() < 1e-9, "{f:?}");
        // In free fall the accelerometer reads nothing.
        let mut falling = s;
        falling.vel_world_m_s[2] = -GRAVITY_M_S2 * IMU_PERIOD_S;
        let f = specific_force_body_m_s2(&s, &falling, IMU_PERIOD_S);
        assert!(f.iter().all(|v| v.abs() < 1e-9), "{f:?}");
    }

    #[test]
    fn hover_pwm_holds_the_model_up() {
        let p = VehicleParams::crazyflie();
        // The PWM at which the Crazyflie 2.x map gives m·g/4 per motor.
        let pwm = crate::units::motor_pwm_for_force(p.mass_kg * GRAVITY_M_S2 / 4.0).round() as u16;
        let cmd = rotor_commands_rad_s(&p, [pwm; 4]);
        let thrust: f64 = cmd.iter().map(|w| p.k_eta * w * w).sum();
        assert!(
            (thrust / (p.mass_kg * GRAVITY_M_S2) - 1.0).abs() < 1e-3,
            "{thrust}"
        );
        assert_eq!(rotor_commands_rad_s(&p, [0; 4]), [0.0; 4]);
        // M1 alone spins taco_sim's rotor 1 (front-right).
        let c = rotor_commands_rad_s(&p, [pwm, 0, 0, 0]);
        assert!(c[1] > 0.0 && c[0] == 0.0 && c[2] == 0.0 && c[3] == 0.0);
    }

    #[test]
    fn config_is_validated() {
        let mut c = SitlConfig::new("/nonexistent/cf2".into(), "/tmp/x.log".into());
        let field = |c: &SitlConfig| match c.validate() {
            Err(SitlError::Invalid(e)) => e.field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(&c), "firmware_bin");
        c.pose_period_s = 0.0;
        assert_eq!(field(&c), "pose_period_s");
        c.pose_period_s = 0.01;
        c.start_pos_world_m[0] = f64::NAN;
        assert_eq!(field(&c), "start_pos_world_m");
        c.start_pos_world_m[0] = 0.0;
        c.link_timeout_s = -1.0;
        assert_eq!(field(&c), "link_timeout_s");
        c.link_timeout_s = 1.0;
        c.params.mass_kg = 0.0;
        assert_eq!(field(&c), "params.mass_kg");
    }
}
