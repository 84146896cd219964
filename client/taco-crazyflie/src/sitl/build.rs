//! Builds the firmware's SITL binary (`cf2`) from the vendored source tree, which is
//! read-only: the tree is copied to a work folder, patched there, then built with the recipe
//! of its `PROVENANCE.md` (`cmake` + `make cf2`, Debian's gcc).
//!
//! The patches ([`PATCHES`]), each applied to exactly one line of the copy or the build fails:
//!
//! 1. The fork reports CRTP protocol version 7 (`src/modules/interface/crtp.h`), which
//!    `crazyflie-lib` 0.8 refuses (it accepts `MIN_SUPPORTED_PROTOCOL_VERSION` 12 to 13). The
//!    copy reports 12. What the bridge uses of protocol 12 and what this firmware answers is
//!    listed in the bridge README (SITL section): parameter TOC v2 and writes, log blocks v2,
//!    the RPYT commander, the localization service's external pose and emergency stop; the
//!    supervisor port is translated ([`super::wire::translate_uplink`]).
//! 2. The socket link's receive queue holds 5 packets and drops the next one
//!    (`xQueueSend(crtpPacketDelivery, &p, 0)`, `src/hal/src/socketlink.c`). The IMU alone
//!    arrives at 1 kHz, so on a loaded machine a parameter or log-TOC request of the client
//!    was sometimes dropped, and `crazyflie-lib`, which relies on the radio's link layer to
//!    retransmit, then waits for its answer forever. The copy's queue holds 256.
//! 3. to 5. **The motor command's latency.** On a Crazyflie the stabilizer task writes the
//!    motor timers itself, a fraction of a millisecond after the IMU sample. In the fork the
//!    stabilizer hands its motor packet to the CRTP TX queue (`crtpSendPacket`,
//!    `src/modules/src/power_distribution_sitl.c`), and sends at most one per FreeRTOS tick;
//!    the TX task runs at priority 2, time-sliced on the 1 ms tick with the socket, RX and
//!    Kalman tasks. The answer to an IMU packet came 0.93 ms after it (median; a third after
//!    more than 1 ms, half of the IMU packets got none), too late for the next physics step.
//!    That delay in the 500 Hz rate loop (its derivative term unfiltered, `pid_rate.*_kd`
//!    2.5) kept it in a 50 Hz limit cycle of ±17 °/s that drove the motors between 0 and full
//!    PWM, and the figure-8 with TACO's stiffer position gains tracked 14–32 cm instead of 3
//!    (bridge README, SITL section). The copy sends the motor packet from the stabilizer
//!    straight to the socket (3: `socketlinkSendNow` in `src/hal/src/socketlink.c`, 4: its
//!    call in `motorsSetRatio`), every stabilizer iteration (5: no once-per-tick gate).
//! 6. to 8. **The socket task.** It waits for packets in `poll(2)`, which FreeRTOS cannot
//!    see: to FreeRTOS the task is running. At the fork's priority 2 it held the processor
//!    from every task below it (the log and parameter tasks and the timer task that starts
//!    the log blocks at 1, the platform and link services at 0) except while it slept a tick
//!    after each `poll` that the tick signal interrupted, and a packet that came meanwhile
//!    waited for the next tick; when the idle task had the processor it spun (`cf2` took
//!    1.35 cores). So the state log came late or not at all whenever the IMU packets' phase
//!    to the tick kept the socket task out of its sleeps: flights landed on a stale estimate
//!    (0.2 s without a sample). The copy's socket task has the lowest priority (6: 0), so
//!    every other task preempts it at the next tick and it receives whenever nothing else
//!    has work, and a received packet hands the processor to the RX task at once (its
//!    priority is higher); an interrupted `poll` is polled again at once (7); the idle task
//!    yields to it (8: `configIDLE_SHOULD_YIELD`). The answer to an IMU packet now comes
//!    within a millisecond and `cf2` takes 0.7 cores.

use std::path::{Path, PathBuf};
use std::process::Command;

use super::SitlError;

/// The header that defines the protocol version, relative to the tree.
pub const PROTOCOL_HEADER: &str = "src/modules/interface/crtp.h";

/// One line of the vendored tree and what the copy has instead.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Patch {
    /// Relative to the tree.
    pub file: &'static str,
    pub from: &'static str,
    pub to: &'static str,
}

/// The patches (see the module docs).
pub const PATCHES: [Patch; 8] = [
    Patch {
        file: PROTOCOL_HEADER,
        from: "#define CRTP_PROTOCOL_VERSION 7\n",
        to: "#define CRTP_PROTOCOL_VERSION 12 /* taco SITL: crazyflie-lib 0.8 needs 12..=13 */\n",
    },
    Patch {
        file: "src/hal/src/socketlink.c",
        from: "  crtpPacketDelivery = xQueueCreate(5, sizeof(CRTPPacket));\n",
        to: "  crtpPacketDelivery = xQueueCreate(256, sizeof(CRTPPacket)); /* taco SITL: was 5 */\n",
    },
    Patch {
        file: "src/hal/src/socketlink.c",
        from: "static int socketlinkSendPacket(CRTPPacket *p);\n",
        to: "static int socketlinkSendPacket(CRTPPacket *p);\n\
/* taco SITL: a packet straight to the simulator, from the calling task (the stabilizer's\n\
 * motor packet: not through the CRTP TX queue and its time-sliced task). */\n\
int socketlinkSendNow(const CRTPPacket *p)\n\
{\n\
  uint8_t b[CRTP_MAX_DATA_SIZE + 1];\n\
  if (!isInit || p->size > CRTP_MAX_DATA_SIZE) {\n\
    return 0;\n\
  }\n\
  memcpy(b, p->raw, p->size + 1);\n\
  return sendto(fd, b, p->size + 1, 0, (struct sockaddr *)&remaddr, sizeof(remaddr)) > 0;\n\
}\n",
    },
    Patch {
        file: "src/modules/src/power_distribution_sitl.c",
        from: "    crtpSendPacket(&p);\n",
        to: "    { extern int socketlinkSendNow(const CRTPPacket *p); socketlinkSendNow(&p); } /* taco SITL: was crtpSendPacket */\n",
    },
    Patch {
        file: "src/modules/src/power_distribution_sitl.c",
        from: "  if (xTaskGetTickCount() - lastSentTime >= M2T(1)){\n",
        to: "  if (true) { /* taco SITL: every iteration, was once per tick */\n",
    },
    Patch {
        file: "src/hal/src/socketlink.c",
        from: "              USBLINK_TASK_STACKSIZE, NULL, USBLINK_TASK_PRI-1, NULL);\n",
        to: "              USBLINK_TASK_STACKSIZE, NULL, tskIDLE_PRIORITY, NULL); /* taco SITL: was USBLINK_TASK_PRI-1 */\n",
    },
    Patch {
        file: "src/hal/src/socketlink.c",
        from: "      vTaskDelay(M2T(1));\n",
        to: "      if (errno != EINTR) { vTaskDelay(M2T(1)); } /* taco SITL: EINTR polls again at once */\n",
    },
    Patch {
        file: "src/config/FreeRTOSConfig.h",
        from: "#define configIDLE_SHOULD_YIELD\t\t0\n",
        to: "#define configIDLE_SHOULD_YIELD\t\t1 /* taco SITL: the idle task yields to the socket task */\n",
    },
];

/// The tools the build needs, with the Debian package that has each.
pub const TOOLS: [(&str, &str); 4] = [
    ("cmake", "cmake"),
    ("make", "make"),
    ("gcc", "gcc"),
    ("python", "python-is-python3"),
];

/// Fails with [`SitlError::ToolMissing`] naming the first tool that does not run.
pub fn check_tools() -> Result<(), SitlError> {
    for (tool, package) in TOOLS {
        let ok = Command::new(tool)
            .arg("--version")
            .output()
            .is_ok_and(|o| o.status.success());
        if !ok {
            return Err(SitlError::ToolMissing { tool, package });
        }
    }
    Ok(())
}

fn io(doing: String) -> impl FnOnce(std::io::Error) -> SitlError {
    move |source| SitlError::Io { doing, source }
}

/// Copies `src` into `dst` (created; files made writable: the source may be read-only).
pub fn copy_tree(src: &Path, dst: &Path) -> Result<(), SitlError> {
    std::fs::create_dir_all(dst).map_err(io(format!("creating {}", dst.display())))?;
    for e in std::fs::read_dir(src).map_err(io(format!("reading {}", src.display())))? {
        let e = e.map_err(io(format!("reading {}", src.display())))?;
        let (from, to) = (e.path(), dst.join(e.file_name()));
        let ty = e
            .file_type()
            .map_err(io(format!("reading {}", from.display())))?;
        if ty.is_dir() {
            copy_tree(&from, &to)?;
        } else if ty.is_file() {
            std::fs::copy(&from, &to).map_err(io(format!("copying {}", from.display())))?;
            let mut perm = std::fs::metadata(&to)
                .map_err(io(format!("reading {}", to.display())))?
                .permissions();
            #[allow(clippy::permissions_set_readonly_false)]
            perm.set_readonly(false);
            std::fs::set_permissions(&to, perm)
                .map_err(io(format!("making {} writable", to.display())))?;
        }
        // Symbolic links: the vendored tree has none the build needs.
    }
    Ok(())
}

/// Applies `patch` to the tree at `root` (which must hold the vendored line once).
pub fn apply(root: &Path, patch: &Patch) -> Result<(), SitlError> {
    let path = root.join(patch.file);
    let text = std::fs::read_to_string(&path).map_err(io(format!("reading {}", path.display())))?;
    if text.matches(patch.from).count() != 1 {
        return Err(SitlError::PatchDoesNotApply {
            file: path,
            expected: patch.from.trim().to_string(),
        });
    }
    std::fs::write(&path, text.replacen(patch.from, patch.to, 1))
        .map_err(io(format!("writing {}", path.display())))
}

fn run(cmd: &mut Command, log: &Path, what: &'static str) -> Result<(), SitlError> {
    let out = cmd.output().map_err(io(format!("running {what}")))?;
    let mut text = String::from_utf8_lossy(&out.stdout).into_owned();
    text += &String::from_utf8_lossy(&out.stderr);
    let _ = std::fs::write(log, &text);
    if out.status.success() {
        return Ok(());
    }
    let tail: Vec<&str> = text.lines().rev().take(15).collect();
    Err(SitlError::BuildFailed {
        step: what,
        log: log.to_path_buf(),
        tail: tail.into_iter().rev().collect::<Vec<_>>().join("\n"),
    })
}

/// Copies the firmware tree `src` to `work/crazyflie-firmware`, patches it and builds `cf2`
/// with `make -j{jobs}`; returns the binary's path. Logs: `work/cmake.log`, `work/make.log`.
pub fn build_cf2(src: &Path, work: &Path, jobs: u32) -> Result<PathBuf, SitlError> {
    if !src.join(PROTOCOL_HEADER).is_file() {
        return Err(SitlError::NotAFirmwareTree(src.to_path_buf()));
    }
    check_tools()?;
    let tree = work.join("crazyflie-firmware");
    if tree.exists() {
        std::fs::remove_dir_all(&tree).map_err(io(format!("removing {}", tree.display())))?;
    }
    copy_tree(src, &tree)?;
    for p in &PATCHES {
        apply(&tree, p)?;
    }
    let build = tree.join("sitl_make/build");
    std::fs::create_dir_all(&build).map_err(io(format!("creating {}", build.display())))?;
    run(
        Command::new("cmake").arg("..").current_dir(&build),
        &work.join("cmake.log"),
        "cmake",
    )?;
    run(
        Command::new("make")
            .arg(format!("-j{}", jobs.max(1)))
            .arg("cf2")
            .current_dir(&build),
        &work.join("make.log"),
        "make cf2",
    )?;
    let bin = build.join("cf2");
    if !bin.is_file() {
        return Err(SitlError::NotAFirmwareTree(src.to_path_buf()));
    }
    Ok(bin)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_protocol_patch_applies_once_or_fails() {
        let dir = std::env::temp_dir().join(format!("taco-cf-patch-{}", std::process::id()));
        let h = dir.join(PROTOCOL_HEADER);
        std::fs::create_dir_all(h.parent().unwrap()).unwrap();
        std::fs::write(&h, format!("#ifndef X\n{}#define Y 1\n", PATCHES[0].from)).unwrap();
        apply(&dir, &PATCHES[0]).unwrap();
        let t = std::fs::read_to_string(&h).unwrap();
        assert!(t.contains("#define CRTP_PROTOCOL_VERSION 12 "), "{t}");
        assert!(!t.contains("VERSION 7"));
        // Patched already (or a different upstream): refused, naming the line it wanted.
        let e = apply(&dir, &PATCHES[0]).unwrap_err();
        assert!(matches!(e, SitlError::PatchDoesNotApply { .. }), "{e}");
        assert!(e.to_string().contains("CRTP_PROTOCOL_VERSION 7"), "{e}");
        let e = build_cf2(&dir.join("nothing"), &dir, 1).unwrap_err();
        assert!(matches!(e, SitlError::NotAFirmwareTree(_)), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Every patch applies to the vendored tree (where it is: the SITL test builds it anyway),
    /// in order, and each replaced line is gone afterwards.
    #[test]
    fn all_patches_apply_to_the_vendored_tree() {
        let src = std::env::var_os("TACO_CF_FIRMWARE_DIR").map_or_else(
            || {
                Path::new(env!("CARGO_MANIFEST_DIR"))
                    .join("../../../shared/vendor/crazyflie-firmware-sitl")
            },
            PathBuf::from,
        );
        if !src.join(PROTOCOL_HEADER).is_file() {
            eprintln!("no firmware tree at {}: skipped", src.display());
            return;
        }
        let dir = std::env::temp_dir().join(format!("taco-cf-patches-{}", std::process::id()));
        for p in &PATCHES {
            let to = dir.join(p.file);
            if !to.is_file() {
                std::fs::create_dir_all(to.parent().unwrap()).unwrap();
                std::fs::copy(src.join(p.file), &to).unwrap();
            }
        }
        for p in &PATCHES {
            apply(&dir, p).unwrap_or_else(|e| panic!("{e}"));
        }
        for p in &PATCHES {
            let t = std::fs::read_to_string(dir.join(p.file)).unwrap();
            assert!(t.contains(p.to), "{}: {}", p.file, p.to);
        }
        let motors = std::fs::read_to_string(dir.join(PATCHES[3].file)).unwrap();
        assert!(!motors.contains("crtpSendPacket(&p)"), "{motors}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
