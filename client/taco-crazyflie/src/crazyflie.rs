//! The real Crazyflie behind the [`Vehicle`] interface, over Bitcraze's `crazyflie-lib`.
//!
//! [`CrazyflieVehicle::connect`] (async, before the control loop starts) opens the radio URI,
//! checks the parameters the bridge relies on and sets them (`stabilizer.controller = 1`: the
//! PID controller the thrust map and the attitude setpoints assume; `flightmode.stabModeRoll
//! = stabModePitch = 1`: angle mode, `stabModeYaw = 0`: rate mode — the firmware's enum is
//! RATE = 0, ANGLE = 1), and starts one log block with the `stateEstimateZ` group at 100 Hz.
//! Then tasks on the tokio runtime do all the I/O:
//!
//! - the command task sends what the control loop queued (setpoints, arming, stop, emergency
//!   stop, external poses) in order;
//! - the log task decodes every state sample into the shared latest estimate;
//! - the parameter task writes attitude PID gains (only the latest request; a slow
//!   acknowledgement delays nothing else);
//! - a watcher marks the link lost when the connection closes.
//!
//! The control loop's calls only push onto channels or read a mutex-protected copy.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crazyflie_lib::Crazyflie;
use crazyflie_lib::subsystems::log::LogPeriod;
use taco_core::FieldError;
use tokio::sync::{mpsc, oneshot, watch};

use crate::error::BridgeError;
use crate::units::{RpytSetpoint, StateEstimateZ, pose_to_wire};
use crate::vehicle::{AttitudePid, ExternalPose, LinkStatus, StateSample, Vehicle};

/// The log variables, in the order of [`StateEstimateZ`]'s fields (22 bytes: one block).
pub const STATE_LOG_VARIABLES: [&str; 10] = [
    "stateEstimateZ.x",
    "stateEstimateZ.y",
    "stateEstimateZ.z",
    "stateEstimateZ.vx",
    "stateEstimateZ.vy",
    "stateEstimateZ.vz",
    "stateEstimateZ.quat",
    "stateEstimateZ.rateRoll",
    "stateEstimateZ.ratePitch",
    "stateEstimateZ.rateYaw",
];

/// Parameters set at connection (name, value).
pub const SETUP_PARAMS: [(&str, f64); 4] = [
    ("stabilizer.controller", 1.0),
    ("flightmode.stabModeRoll", 1.0),
    ("flightmode.stabModePitch", 1.0),
    ("flightmode.stabModeYaw", 0.0),
];

/// The attitude PID parameters [`AttitudePid`] maps to.
pub const PID_PARAMS: [&str; 4] = [
    "pid_attitude.roll_kp",
    "pid_attitude.pitch_kp",
    "pid_rate.roll_kp",
    "pid_rate.pitch_kp",
];

/// How to connect.
#[derive(Debug, Clone, PartialEq)]
pub struct CrazyflieConfig {
    /// `radio://0/80/2M/E7E7E7E7E7` or `usb://0`.
    pub uri: String,
    pub mass_kg: f64,
    pub log_period_ms: u64,
    pub connect_timeout: Duration,
}

impl CrazyflieConfig {
    /// Checks the URI ([`BridgeError::BadUri`]) and the other settings
    /// ([`BridgeError::Invalid`] naming the field).
    pub fn validate(&self) -> Result<(), BridgeError> {
        validate_uri(&self.uri)?;
        self.validate_settings()
    }

    /// Checks everything but the URI (for [`CrazyflieVehicle::connect_link`]).
    pub fn validate_settings(&self) -> Result<(), BridgeError> {
        if !(0.015..=0.1).contains(&self.mass_kg) {
            return Err(FieldError::new(
                "mass_kg",
                format!(
                    "mass {} kg is not a Crazyflie's (0.015 .. 0.1 kg)",
                    self.mass_kg
                ),
            )
            .into());
        }
        log_period(self.log_period_ms)?;
        Ok(())
    }
}

fn log_period(ms: u64) -> Result<LogPeriod, FieldError> {
    LogPeriod::from_millis(ms)
        .map_err(|e| FieldError::new("log_period_ms", format!("log period {ms} ms: {e}")))
}

/// Checks the form of a Crazyflie URI (`radio://N/CHANNEL/RATE[/ADDRESS]`, `usb://N`)
/// without touching any hardware.
pub fn validate_uri(uri: &str) -> Result<(), BridgeError> {
    let err = |why: &'static str| BridgeError::BadUri {
        uri: uri.to_string(),
        why,
    };
    if let Some(rest) = uri.strip_prefix("radio://") {
        let parts: Vec<&str> = rest.split('/').collect();
        if !(3..=4).contains(&parts.len()) {
            return Err(err("expected radio://DONGLE/CHANNEL/RATE[/ADDRESS]"));
        }
        parts[0]
            .parse::<u32>()
            .map_err(|_| err("dongle index is not a number"))?;
        let ch: u32 = parts[1]
            .parse()
            .map_err(|_| err("channel is not a number"))?;
        if ch > 125 {
            return Err(err("channel must be 0..=125"));
        }
        if !["250K", "1M", "2M"].contains(&parts[2]) {
            return Err(err("rate must be 250K, 1M or 2M"));
        }
        if let Some(a) = parts.get(3)
            && (a.len() != 10 || !a.chars().all(|c| c.is_ascii_hexdigit()))
        {
            return Err(err("address must be 10 hex digits"));
        }
        Ok(())
    } else if let Some(rest) = uri.strip_prefix("usb://") {
        rest.parse::<u32>()
            .map_err(|_| err("usb index is not a number"))?;
        Ok(())
    } else {
        Err(err("scheme must be radio:// or usb://"))
    }
}

#[derive(Debug)]
enum Cmd {
    Setpoint(RpytSetpoint),
    Arm(bool),
    Stop,
    EmergencyStop,
    Pose(ExternalPose),
    Flush(oneshot::Sender<()>),
}

type Latest = Arc<Mutex<Option<(StateEstimateZ, Instant)>>>;
type Lost = Arc<Mutex<Option<String>>>;

/// A connected Crazyflie (see the module docs).
pub struct CrazyflieVehicle {
    cf: Arc<Crazyflie>,
    tx: mpsc::UnboundedSender<Cmd>,
    pid_tx: watch::Sender<Option<AttitudePid>>,
    latest: Latest,
    lost: Lost,
    mass_kg: f64,
}

fn mark_lost(lost: &Lost, why: String) {
    let mut l = lost.lock().expect("lost flag");
    if l.is_none() {
        tracing::error!("Crazyflie link lost: {why}");
        *l = Some(why);
    }
}

impl CrazyflieVehicle {
    /// Connects and prepares the vehicle (see the module docs). Runs before the control loop.
    pub async fn connect(cfg: &CrazyflieConfig) -> Result<Self, BridgeError> {
        cfg.validate()?;
        let ctx = crazyflie_link::LinkContext::new();
        let cf = tokio::time::timeout(
            cfg.connect_timeout,
            Crazyflie::connect_from_uri(&ctx, &cfg.uri, crazyflie_lib::NoTocCache),
        )
        .await
        .map_err(|_| BridgeError::ConnectTimeout {
            uri: cfg.uri.clone(),
        })?
        .map_err(BridgeError::crazyflie(format!("connecting to {}", cfg.uri)))?;
        Self::prepare(cf, cfg).await
    }

    /// Connects over an open link (the SITL's, [`crate::sitl::Sitl::take_connection`]) and
    /// prepares the vehicle as [`Self::connect`] does; `cfg.uri` only names the link in
    /// errors.
    pub async fn connect_link(
        link: crazyflie_link::Connection,
        cfg: &CrazyflieConfig,
    ) -> Result<Self, BridgeError> {
        cfg.validate_settings()?;
        let t0 = Instant::now();
        let cf = tokio::time::timeout(
            cfg.connect_timeout,
            Crazyflie::connect_from_link(link, crazyflie_lib::NoTocCache),
        )
        .await
        .map_err(|_| BridgeError::ConnectTimeout {
            uri: cfg.uri.clone(),
        })?
        .map_err(BridgeError::crazyflie(format!("connecting to {}", cfg.uri)))?;
        tracing::info!(
            "connected to {} in {:.2} s (TOCs fetched)",
            cfg.uri,
            t0.elapsed().as_secs_f64()
        );
        Self::prepare(cf, cfg).await
    }

    async fn prepare(cf: Crazyflie, cfg: &CrazyflieConfig) -> Result<Self, BridgeError> {
        let cf = Arc::new(cf);
        for (name, value) in SETUP_PARAMS {
            cf.param
                .set_lossy(name, value)
                .await
                .map_err(BridgeError::crazyflie(format!("setting {name} = {value}")))?;
        }
        for name in PID_PARAMS {
            cf.param
                .get_lossy(name)
                .await
                .map_err(BridgeError::crazyflie(format!("reading {name}")))?;
        }
        let mut block = cf
            .log
            .create_block()
            .await
            .map_err(BridgeError::crazyflie("creating the log block"))?;
        for v in STATE_LOG_VARIABLES {
            block
                .add_variable(v)
                .await
                .map_err(BridgeError::crazyflie(format!("adding log variable {v}")))?;
        }
        let period = log_period(cfg.log_period_ms)?;
        let stream = block
            .start(period)
            .await
            .map_err(BridgeError::crazyflie("starting the log block"))?;

        let latest: Latest = Arc::default();
        let lost: Lost = Arc::default();
        // Log task.
        {
            let (latest, lost) = (latest.clone(), lost.clone());
            tokio::spawn(async move {
                loop {
                    match stream.next().await {
                        Ok(d) => match decode_state(&d.data) {
                            Ok(z) => *latest.lock().expect("latest") = Some((z, Instant::now())),
                            Err(e) => tracing::warn!("bad state log sample: {e}"),
                        },
                        Err(e) => {
                            mark_lost(&lost, format!("state log: {e}"));
                            return;
                        }
                    }
                }
            });
        }
        // Disconnect watcher.
        {
            let (cf, lost) = (cf.clone(), lost.clone());
            tokio::spawn(async move {
                let why = cf.wait_disconnect().await;
                mark_lost(&lost, format!("disconnected: {why}"));
            });
        }
        // Command task.
        let (tx, mut rx) = mpsc::unbounded_channel::<Cmd>();
        {
            let (cf, lost) = (cf.clone(), lost.clone());
            tokio::spawn(async move {
                while let Some(c) = rx.recv().await {
                    let r = match c {
                        Cmd::Setpoint(sp) => {
                            cf.commander
                                .setpoint_rpyt(
                                    sp.roll_deg,
                                    sp.pitch_deg,
                                    sp.yaw_rate_deg_s,
                                    sp.thrust_cmd,
                                )
                                .await
                        }
                        Cmd::Arm(a) => cf.supervisor.send_arming_request(a).await,
                        Cmd::Stop => cf.commander.setpoint_stop().await,
                        Cmd::EmergencyStop => {
                            let _ = cf.commander.setpoint_stop().await;
                            cf.supervisor.send_emergency_stop().await
                        }
                        Cmd::Pose(p) => {
                            let (pos, q) = pose_to_wire(
                                p.pos_world_m,
                                p.quat_xyzw.unwrap_or([0.0, 0.0, 0.0, 1.0]),
                            );
                            if p.quat_xyzw.is_some() {
                                cf.localization
                                    .external_pose
                                    .send_external_pose(pos, q)
                                    .await
                            } else {
                                cf.localization
                                    .external_pose
                                    .send_external_position(pos)
                                    .await
                            }
                        }
                        Cmd::Flush(done) => {
                            let _ = done.send(());
                            Ok(())
                        }
                    };
                    if let Err(e) = r {
                        mark_lost(&lost, format!("sending: {e}"));
                    }
                }
            });
        }
        // Parameter task.
        let (pid_tx, mut pid_rx) = watch::channel::<Option<AttitudePid>>(None);
        {
            let cf = cf.clone();
            tokio::spawn(async move {
                while pid_rx.changed().await.is_ok() {
                    let Some(p) = *pid_rx.borrow_and_update() else {
                        continue;
                    };
                    let values = [p.attitude_kp, p.attitude_kp, p.rate_kp, p.rate_kp];
                    for (name, v) in PID_PARAMS.iter().zip(values) {
                        if let Err(e) = cf.param.set_lossy(name, v).await {
                            tracing::warn!("writing {name} = {v}: {e}");
                        }
                    }
                }
            });
        }
        Ok(Self {
            cf,
            tx,
            pid_tx,
            latest,
            lost,
            mass_kg: cfg.mass_kg,
        })
    }

    fn queue(&self, c: Cmd) {
        if self.tx.send(c).is_err() {
            mark_lost(&self.lost, "command task ended".into());
        }
    }

    /// Waits (at most `timeout`) until everything queued so far is sent, then disconnects.
    pub async fn shutdown(self, timeout: Duration) {
        let (done, wait) = oneshot::channel();
        self.queue(Cmd::Flush(done));
        let _ = tokio::time::timeout(timeout, wait).await;
        self.cf.disconnect().await;
    }
}

/// One `stateEstimateZ` sample from a log block's values; the error names the log variable
/// that is missing or out of its type's range.
pub fn decode_state(
    data: &std::collections::HashMap<String, crazyflie_lib::Value>,
) -> Result<StateEstimateZ, FieldError> {
    let get = |i: usize| -> Result<f64, FieldError> {
        data.get(STATE_LOG_VARIABLES[i])
            .map(|v| v.to_f64_lossy())
            .ok_or_else(|| FieldError::new(STATE_LOG_VARIABLES[i], "missing"))
    };
    let i16v = |i: usize| -> Result<i16, FieldError> {
        let v = get(i)?;
        if v.fract() != 0.0 || v < f64::from(i16::MIN) || v > f64::from(i16::MAX) {
            return Err(FieldError::new(
                STATE_LOG_VARIABLES[i],
                format!("{v} is not an int16"),
            ));
        }
        Ok(v as i16)
    };
    let q = get(6)?;
    if q.fract() != 0.0 || !(0.0..=f64::from(u32::MAX)).contains(&q) {
        return Err(FieldError::new(
            STATE_LOG_VARIABLES[6],
            format!("{q} is not a uint32"),
        ));
    }
    Ok(StateEstimateZ {
        x_mm: i16v(0)?,
        y_mm: i16v(1)?,
        z_mm: i16v(2)?,
        vx_mm_s: i16v(3)?,
        vy_mm_s: i16v(4)?,
        vz_mm_s: i16v(5)?,
        quat: q as u32,
        rate_roll_mrad_s: i16v(7)?,
        rate_pitch_mrad_s: i16v(8)?,
        rate_yaw_mrad_s: i16v(9)?,
    })
}

impl Vehicle for CrazyflieVehicle {
    fn latest_state(&mut self) -> Option<StateSample> {
        let l = *self.latest.lock().expect("latest");
        l.map(|(z, at)| StateSample {
            state: z.to_si().into(),
            age_s: at.elapsed().as_secs_f64(),
        })
    }

    fn send_setpoint(&mut self, sp: RpytSetpoint) {
        self.queue(Cmd::Setpoint(sp));
    }

    fn arm(&mut self) {
        self.queue(Cmd::Arm(true));
    }

    fn stop_motors(&mut self) {
        self.queue(Cmd::Stop);
        self.queue(Cmd::Arm(false));
    }

    fn emergency_stop(&mut self) {
        self.queue(Cmd::EmergencyStop);
    }

    fn forward_pose(&mut self, pose: &ExternalPose) {
        self.queue(Cmd::Pose(*pose));
    }

    fn set_attitude_pid(&mut self, pid: AttitudePid) {
        let _ = self.pid_tx.send(Some(pid));
    }

    fn link(&self) -> LinkStatus {
        match &*self.lost.lock().expect("lost flag") {
            Some(why) => LinkStatus::Lost(why.clone()),
            None => LinkStatus::Up,
        }
    }

    fn mass_kg(&self) -> f64 {
        self.mass_kg
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crazyflie_lib::Value;
    use std::collections::HashMap;

    #[test]
    fn uris_are_validated_without_hardware() {
        for ok in [
            "radio://0/80/2M/E7E7E7E7E7",
            "radio://1/125/250K",
            "usb://0",
        ] {
            assert!(validate_uri(ok).is_ok(), "{ok}");
        }
        for bad in [
            "udp://127.0.0.1:19850",
            "radio://0/80",
            "radio://0/126/2M",
            "radio://0/80/3M",
            "radio://0/80/2M/E7E7",
            "radio://x/80/2M",
            "usb://",
            "",
        ] {
            let e = validate_uri(bad).unwrap_err();
            assert!(
                matches!(&e, BridgeError::BadUri { uri, .. } if uri == bad),
                "{bad}: {e:?}"
            );
            assert!(e.to_string().contains("not a Crazyflie URI"), "{bad}: {e}");
        }
        let c = CrazyflieConfig {
            uri: "radio://0/80/2M".into(),
            mass_kg: 0.5,
            log_period_ms: 10,
            connect_timeout: Duration::from_secs(1),
        };
        let field = |c: &CrazyflieConfig| match c.validate() {
            Err(BridgeError::Invalid(e)) => e.field,
            other => panic!("{other:?}"),
        };
        assert_eq!(field(&c), "mass_kg");
        let c = CrazyflieConfig {
            mass_kg: 0.03,
            log_period_ms: 5,
            ..c
        };
        assert_eq!(field(&c), "log_period_ms");
        assert!(c.validate().unwrap_err().to_string().contains("log period"));
        let c = CrazyflieConfig {
            uri: "udp://x".into(),
            ..c
        };
        assert!(matches!(c.validate(), Err(BridgeError::BadUri { .. })));
        let c = CrazyflieConfig {
            uri: "usb://0".into(),
            log_period_ms: 10,
            ..c
        };
        assert!(c.validate().is_ok());
    }

    #[test]
    fn log_samples_decode() {
        let z = StateEstimateZ {
            x_mm: 1,
            y_mm: -2,
            z_mm: 300,
            vx_mm_s: 4,
            vy_mm_s: 5,
            vz_mm_s: -6,
            quat: 3 << 30,
            rate_roll_mrad_s: 7,
            rate_pitch_mrad_s: 8,
            rate_yaw_mrad_s: 9,
        };
        let vals = [1i16, -2, 300, 4, 5, -6];
        let mut d: HashMap<String, Value> = HashMap::new();
        for (i, v) in vals.iter().enumerate() {
            d.insert(STATE_LOG_VARIABLES[i].into(), Value::I16(*v));
        }
        d.insert(STATE_LOG_VARIABLES[6].into(), Value::U32(3 << 30));
        for (i, v) in [7i16, 8, 9].iter().enumerate() {
            d.insert(STATE_LOG_VARIABLES[7 + i].into(), Value::I16(*v));
        }
        assert_eq!(decode_state(&d).unwrap(), z);
        d.insert(STATE_LOG_VARIABLES[6].into(), Value::F32(0.5));
        assert_eq!(decode_state(&d).unwrap_err().field, "stateEstimateZ.quat");
        d.insert(STATE_LOG_VARIABLES[6].into(), Value::U32(3 << 30));
        d.insert(STATE_LOG_VARIABLES[2].into(), Value::F32(1e6));
        assert_eq!(decode_state(&d).unwrap_err().field, "stateEstimateZ.z");
        d.insert(STATE_LOG_VARIABLES[2].into(), Value::I16(300));
        d.remove("stateEstimateZ.rateYaw");
        let e = decode_state(&d).unwrap_err();
        assert_eq!(e.field, "stateEstimateZ.rateYaw");
        assert_eq!(e.msg, "missing");
    }
}
