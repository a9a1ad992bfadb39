//! The UDP adapter: serves the built-in vehicle's links as PX4 SITL does. Each link has
//! its own socket, sends to a configured peer (PX4: 14540 for the API, 14550 for the
//! GCS) and to whoever has talked to it. Time is paced from the wall clock at `speed`
//! times real time; the vehicle itself only ever sees simulated time.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use super::codec::Encoder;
use crate::error::{Error, Result};
use crate::vehicle::autopilot::COMPONENT_ID;
use crate::vehicle::telemetry::LinkProfile;
use crate::vehicle::BuiltinVehicle;

/// How many remote addresses a link remembers and sends to.
const MAX_PEERS: usize = 8;
/// Frames are packed into datagrams up to this size, as PX4 sends its buffer once per
/// cycle: a receiver's socket buffer then holds seconds of telemetry, not a fraction.
const DATAGRAM_BYTES: usize = 1400;
/// Largest lag the pacer catches up at once, so a stalled process does not spin.
const MAX_CATCH_UP_US: u64 = 200_000;

#[derive(Debug, Clone)]
pub struct UdpLinkConfig {
    pub name: String,
    pub bind: SocketAddr,
    pub peer: Option<SocketAddr>,
    pub profile: LinkProfile,
}

#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Simulated seconds per wall-clock second.
    pub speed: f64,
    /// Stop after this much simulated time.
    pub duration_s: Option<f64>,
}

#[derive(Debug, Clone, Default)]
pub struct ServeSummary {
    pub sim_time_s: f64,
    pub frames_received: u64,
    pub frames_unparsed: u64,
    pub datagrams_sent: u64,
    pub send_errors: u64,
}

struct Link {
    socket: UdpSocket,
    peers: Vec<SocketAddr>,
    encoder: Encoder,
    pending: Vec<u8>,
}

impl Link {
    fn flush(&mut self, summary: &mut ServeSummary) {
        if self.pending.is_empty() {
            return;
        }
        for peer in &self.peers {
            match self.socket.try_send_to(&self.pending, *peer) {
                Ok(_) => summary.datagrams_sent += 1,
                Err(_) => summary.send_errors += 1,
            }
        }
        self.pending.clear();
    }
}

/// Binds every link's socket; returns the bound addresses (port 0 resolved).
pub async fn bind_links(configs: &[UdpLinkConfig]) -> Result<Vec<(UdpSocket, SocketAddr)>> {
    let mut out = Vec::new();
    for c in configs {
        let socket = UdpSocket::bind(c.bind)
            .await
            .map_err(|e| Error::Address { address: c.bind.to_string(), message: format!("cannot bind the {} link: {e}", c.name) })?;
        let local = socket.local_addr().map_err(|e| Error::Address { address: c.bind.to_string(), message: e.to_string() })?;
        out.push((socket, local));
    }
    Ok(out)
}

/// Runs the vehicle until `cancel` fires or the duration is over.
pub async fn serve(
    mut vehicle: BuiltinVehicle,
    configs: &[UdpLinkConfig],
    sockets: Vec<(UdpSocket, SocketAddr)>,
    options: &ServeOptions,
    cancel: CancellationToken,
) -> Result<ServeSummary> {
    let system = vehicle.autopilot.system_id();
    let mut links: Vec<Link> = sockets
        .into_iter()
        .zip(configs)
        .map(|((socket, _), c)| Link {
            socket,
            peers: c.peer.into_iter().collect(),
            encoder: Encoder::new(system, COMPONENT_ID),
            pending: Vec::with_capacity(DATAGRAM_BYTES + 300),
        })
        .collect();
    let mut summary = ServeSummary::default();
    let mut buf = vec![0u8; 65_536];
    let mut frame = Vec::with_capacity(300);
    let start_wall = Instant::now();
    let start_sim = vehicle.time_us();
    let end_us = options.duration_s.map(|d| start_sim + (d * 1e6) as u64);
    let mut tick = tokio::time::interval(Duration::from_millis(1));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
    loop {
        tokio::select! {
            _ = cancel.cancelled() => break,
            _ = tick.tick() => {}
        }
        // Everything that arrived since the last tick, at the current simulated time.
        for (index, link) in links.iter_mut().enumerate() {
            loop {
                match link.socket.try_recv_from(&mut buf) {
                    Ok((n, from)) => {
                        if !link.peers.contains(&from) {
                            if link.peers.len() >= MAX_PEERS {
                                link.peers.remove(0);
                            }
                            tracing::info!(target: "link", "{} link: new peer {from}", configs[index].name);
                            link.peers.push(from);
                        }
                        vehicle.receive_bytes(index, &buf[..n]);
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                    // ICMP port-unreachable from a peer that went away: keep serving.
                    Err(_) => break,
                }
            }
        }
        let target_us = start_sim + (start_wall.elapsed().as_secs_f64() * options.speed * 1e6) as u64;
        let target_us = target_us.min(vehicle.time_us() + MAX_CATCH_UP_US);
        let target_us = end_us.map_or(target_us, |e| target_us.min(e));
        while vehicle.time_us() < target_us {
            vehicle.step();
            for out in vehicle.drain_outbox() {
                let targets = match out.link {
                    Some(i) => i..i + 1,
                    None => 0..links.len(),
                };
                for i in targets {
                    let link = &mut links[i];
                    frame.clear();
                    link.encoder.encode(&out, &mut frame);
                    if link.pending.len() + frame.len() > DATAGRAM_BYTES {
                        link.flush(&mut summary);
                    }
                    link.pending.extend_from_slice(&frame);
                }
            }
        }
        for link in &mut links {
            link.flush(&mut summary);
        }
        if end_us.is_some_and(|e| vehicle.time_us() >= e) {
            break;
        }
    }
    summary.sim_time_s = vehicle.time_us() as f64 * 1e-6;
    summary.frames_received = vehicle.decode_stats.frames;
    summary.frames_unparsed = vehicle.decode_stats.unparsed;
    Ok(summary)
}
