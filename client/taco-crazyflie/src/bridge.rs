//! Assembly shared by the command line and the tests: the gain loop over gRPC, and the
//! control loop on its own thread (it never runs on the tokio runtime, which carries the RPCs
//! and the radio I/O).

use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use taco_core::BudgetRequest;
use taco_core::Gains;
use taco_gain_loop::gain_loop::GainLoop;
use taco_gain_loop::grpc::ClientSecurity;
use taco_gain_loop::replicas::{ReplicaOptions, ReplicaSet};
use taco_gain_loop::scheduler::SchedulerConfig;

use crate::clock::Clock;
use crate::error::BridgeError;
use crate::mission::{Mission, MissionReport, PoseSlot, run};
use crate::vehicle::Vehicle;

/// Where a vehicle's gains come from: the server replicas (one or more, balanced and failed
/// over by [`ReplicaSet`]), their TLS roots and token, and the search budget asked for.
#[derive(Debug, Clone, Default)]
pub struct ServerSpec {
    pub urls: Vec<String>,
    pub security: ClientSecurity,
    pub budget: Option<BudgetRequest>,
}

/// The gain loop for one vehicle `id` asking `server` (lazily connected, so an unreachable
/// server is a miss, not an error), paced by `clock`, first tick at the clock's now. Fails on a
/// URL that is not one ([`BridgeError::GainLoop`]) or an invalid `cfg`
/// ([`BridgeError::Invalid`]).
pub fn gain_loop(
    server: &ServerSpec,
    cfg: &SchedulerConfig,
    rt: &tokio::runtime::Handle,
    clock: &dyn Clock,
    id: &str,
    initial: Gains,
) -> Result<GainLoop<ReplicaSet>, BridgeError> {
    let _guard = rt.enter();
    let tuner = ReplicaSet::connect_lazy(
        &server.urls,
        server.budget,
        ReplicaOptions {
            security: server.security.clone(),
            ..Default::default()
        },
    )?;
    Ok(GainLoop::new(
        Arc::new(tuner),
        rt.clone(),
        clock.pacing(),
        cfg,
        vec![id.to_string()],
        &[initial],
        clock.now_s(),
    )?)
}

/// Flies `mission` on a dedicated control thread and returns the report and the vehicle.
pub fn fly_on_control_thread<V, C>(
    mut vehicle: V,
    clock: C,
    mission: Mission,
    mut gain_loop: Option<GainLoop<ReplicaSet>>,
    interrupt: Arc<AtomicBool>,
    poses: Option<PoseSlot>,
) -> (MissionReport, V)
where
    V: Vehicle + 'static,
    C: Clock + 'static,
{
    let h = std::thread::Builder::new()
        .name("control".into())
        .spawn(move || {
            let r = run(
                &mut vehicle,
                &clock,
                mission,
                gain_loop.as_mut(),
                &interrupt,
                poses.as_ref(),
            );
            (r, vehicle)
        })
        .expect("spawning the control thread");
    match h.join() {
        Ok(r) => r,
        Err(p) => std::panic::resume_unwind(p),
    }
}
