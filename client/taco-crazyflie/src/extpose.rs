//! External pose input for `--extpose-udp`: a motion-capture bridge sends one UDP datagram per
//! measurement, little-endian f32: `x y z` (position, 12 bytes) or `x y z qx qy qz qw`
//! (pose, 28 bytes), world frame, metres, quaternion `world_from_body`. The newest
//! measurement is forwarded to the vehicle by the control loop (at most one per step).

use std::net::SocketAddr;

use taco_core::FieldError;

use crate::error::BridgeError;
use crate::mission::PoseSlot;
use crate::vehicle::ExternalPose;

/// Parses one datagram: [`BridgeError::DatagramLength`] for a wrong size,
/// [`BridgeError::Invalid`] for a quaternion that is not unit (`quat_xyzw`) or a position that
/// is not finite (`pos_world_m`).
pub fn parse_datagram(b: &[u8]) -> Result<ExternalPose, BridgeError> {
    let f = |i: usize| {
        f64::from(f32::from_le_bytes([
            b[4 * i],
            b[4 * i + 1],
            b[4 * i + 2],
            b[4 * i + 3],
        ]))
    };
    let pose = match b.len() {
        12 => ExternalPose {
            pos_world_m: [f(0), f(1), f(2)],
            quat_xyzw: None,
        },
        28 => {
            let q = [f(3), f(4), f(5), f(6)];
            let n = q.iter().map(|c| c * c).sum::<f64>().sqrt();
            if !(n.is_finite() && (n - 1.0).abs() < 0.01) {
                return Err(FieldError::new(
                    "quat_xyzw",
                    format!("quaternion {q:?} is not unit (norm {n})"),
                )
                .into());
            }
            ExternalPose {
                pos_world_m: [f(0), f(1), f(2)],
                quat_xyzw: Some(q.map(|c| c / n)),
            }
        }
        len => return Err(BridgeError::DatagramLength { len }),
    };
    if !pose.pos_world_m.iter().all(|v| v.is_finite()) {
        return Err(FieldError::new("pos_world_m", "position is not finite").into());
    }
    Ok(pose)
}

/// Binds `addr` and keeps the newest valid pose in `slot` (bad datagrams are logged and
/// dropped). Returns once bound.
pub async fn listen(addr: SocketAddr, slot: PoseSlot) -> std::io::Result<()> {
    let sock = tokio::net::UdpSocket::bind(addr).await?;
    tracing::info!("external poses on udp://{}", sock.local_addr()?);
    tokio::spawn(async move {
        let mut buf = [0u8; 64];
        loop {
            match sock.recv_from(&mut buf).await {
                Ok((n, from)) => match parse_datagram(&buf[..n]) {
                    Ok(p) => *slot.lock().expect("pose slot") = Some(p),
                    Err(e) => tracing::warn!(%from, "bad external pose datagram: {e}"),
                },
                Err(e) => {
                    tracing::error!("external pose socket: {e}");
                    return;
                }
            }
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bytes(v: &[f32]) -> Vec<u8> {
        v.iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    #[test]
    fn datagrams() {
        let p = parse_datagram(&bytes(&[1.0, 2.0, 0.5])).unwrap();
        assert_eq!(p.pos_world_m, [1.0, 2.0, 0.5]);
        assert_eq!(p.quat_xyzw, None);
        let p = parse_datagram(&bytes(&[1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 1.0])).unwrap();
        assert_eq!(p.quat_xyzw, Some([0.0, 0.0, 0.0, 1.0]));
        let e = parse_datagram(&bytes(&[1.0, 2.0])).unwrap_err();
        assert!(matches!(e, BridgeError::DatagramLength { len: 8 }), "{e:?}");
        assert!(e.to_string().contains("12 or 28"), "{e}");
        let field = |b: &[f32]| {
            parse_datagram(&bytes(b))
                .unwrap_err()
                .field_error()
                .cloned()
        };
        assert_eq!(field(&[f32::NAN, 2.0, 0.5]).unwrap().field, "pos_world_m");
        let e = field(&[1.0, 2.0, 0.5, 0.0, 0.0, 0.0, 2.0]).unwrap();
        assert_eq!(e.field, "quat_xyzw");
        assert!(e.msg.contains("unit"), "{e}");
    }

    #[tokio::test]
    async fn listens_and_keeps_the_newest() {
        let slot = PoseSlot::default();
        let sock = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        let addr = sock.local_addr().unwrap();
        drop(sock);
        listen(addr, slot.clone()).await.unwrap();
        let tx = tokio::net::UdpSocket::bind("127.0.0.1:0").await.unwrap();
        tx.send_to(&bytes(&[0.1, 0.2, 0.3]), addr).await.unwrap();
        for _ in 0..100 {
            if slot.lock().unwrap().is_some() {
                break;
            }
            tokio::time::sleep(std::time::Duration::from_millis(5)).await;
        }
        let p = slot.lock().unwrap().take().unwrap();
        assert!((p.pos_world_m[2] - 0.3).abs() < 1e-6);
    }
}
