//! The CRTP link from `crazyflie-lib` to the SITL firmware: a
//! [`crazyflie_link::ConnectionTrait`] (public since crazyflie-link 0.5.1) so that
//! `Crazyflie::connect_from_link` and with it [`crate::crazyflie::CrazyflieVehicle`] run
//! unchanged. Uplink packets go to the firmware's UDP address as they are
//! ([`super::wire::translate_uplink`] for the supervisor port); downlink packets come from
//! the physics thread, which owns the socket's receive side. The link is lost (and stays
//! lost) when the [`super::LinkSwitch`] has cut it for the link timeout, when the firmware
//! process exits, or when it is closed.

use std::sync::Arc;

use async_trait::async_trait;
use crazyflie_link::{ConnectionStatus, ConnectionTrait, Packet, RadioLinkStatistics};
use tokio::sync::{Mutex, mpsc, watch};

use super::Shared;
use super::wire::{Uplink, translate_uplink};
use crate::sim_vehicle::LinkFault;

/// See the module docs.
pub struct SitlLink {
    shared: Arc<Shared>,
    rx: Mutex<mpsc::UnboundedReceiver<Vec<u8>>>,
    lost: watch::Receiver<Option<String>>,
}

impl SitlLink {
    pub(super) fn new(
        shared: Arc<Shared>,
        rx: mpsc::UnboundedReceiver<Vec<u8>>,
        lost: watch::Receiver<Option<String>>,
    ) -> Self {
        Self {
            shared,
            rx: Mutex::new(rx),
            lost,
        }
    }

    fn lost_reason(&self) -> Option<String> {
        self.lost.borrow().clone()
    }
}

#[async_trait]
impl ConnectionTrait for SitlLink {
    async fn wait_close(&self) -> String {
        let mut w = self.lost.clone();
        match w.wait_for(Option::is_some).await {
            Ok(why) => why.clone().unwrap_or_default(),
            Err(_) => "the SITL was stopped".into(),
        }
    }

    async fn close(&self) {
        self.shared.mark_lost("closed by the client".into());
    }

    async fn status(&self) -> ConnectionStatus {
        match self.lost_reason() {
            Some(why) => ConnectionStatus::Disconnected(why),
            None => ConnectionStatus::Connected,
        }
    }

    async fn wait_disconnect(&self) {
        self.wait_close().await;
    }

    async fn send_packet(&self, packet: Packet) -> crazyflie_link::error::Result<()> {
        if self.lost_reason().is_some() {
            return Err(crazyflie_link::Error::Timeout);
        }
        let bytes: Vec<u8> = packet.into();
        let mut tel = self.shared.tel();
        if self.shared.switch.get() == LinkFault::Total {
            // Sent into the void: a radio retries, then gives up after the link timeout.
            tel.lost_to_cut += 1;
            return Ok(());
        }
        let out = match translate_uplink(&bytes) {
            Uplink::Forward(b) => b,
            Uplink::EmergencyStop(b) => {
                tel.emergency_stops += 1;
                b
            }
            Uplink::ArmRequest(_) => {
                tel.arm_requests += 1;
                return Ok(());
            }
            Uplink::SupervisorDropped => {
                tel.supervisor_dropped += 1;
                return Ok(());
            }
            Uplink::Malformed(_) => return Err(crazyflie_link::Error::InvalidData),
        };
        tel.to_firmware += 1;
        drop(tel);
        // A full socket buffer loses the packet, as a radio without acknowledgement would.
        let _ = self.shared.socket.send_to(&out, self.shared.firmware_addr);
        Ok(())
    }

    async fn recv_packet(&self) -> crazyflie_link::error::Result<Packet> {
        let mut rx = self.rx.lock().await;
        tokio::select! {
            p = rx.recv() => p.map(Packet::from).ok_or(crazyflie_link::Error::Timeout),
            _ = self.wait_close() => Err(crazyflie_link::Error::Timeout),
        }
    }

    async fn link_statistics(&self) -> Option<RadioLinkStatistics> {
        None
    }
}
