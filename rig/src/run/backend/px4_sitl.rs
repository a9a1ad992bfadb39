//! The `px4-sitl` backend: a real PX4 SITL process started by the rig, flying the
//! rig's world through the simulator API (`hil::HilSide`).

use std::path::Path;

use tokio::net::{TcpListener, TcpStream, UdpSocket};
use tokio_util::sync::CancellationToken;

use super::hil::{hil_options, never_flown, HilSide};
use super::Start;
use crate::error::{Error, Result};
use crate::hil::px4::{localhost, Started, GCS_LOCAL_PORT, OFFBOARD_LOCAL_PORT, OFFBOARD_PEER_PORT, SIMULATOR_PORT};
use crate::hil::stream::record_console;
use crate::hil::HilSimulator;
use crate::record::Recorder;
use crate::run::end::EndCause;
use crate::run::log::Log;
use crate::run::setup::FlightSetup;
use crate::sensors::SensorConfig;

/// Instances tried when the scenario names none.
const INSTANCES: u16 = 100;

/// The rig's ends of PX4 SITL's links for one instance, bound before PX4 starts so
/// that two runs cannot take the same instance.
pub struct Px4Ports {
    pub instance: u16,
    pub simulator: TcpListener,
    pub offboard: UdpSocket,
}

/// Binds the rig's ports for `instance`, or for the first instance whose ports (PX4's
/// own included) are all free.
pub async fn bind_px4_ports(instance: Option<u16>) -> Result<Px4Ports> {
    let candidates: Vec<u16> = match instance {
        Some(i) => vec![i],
        None => (0..INSTANCES).collect(),
    };
    let mut last_error = String::new();
    for i in candidates {
        // PX4's own ports must be free too; it binds them once started.
        let px4_free = [OFFBOARD_LOCAL_PORT, GCS_LOCAL_PORT].iter().all(|p| std::net::UdpSocket::bind(localhost(p + i)).is_ok());
        if !px4_free {
            last_error = format!("PX4's UDP ports {} and {} are taken", OFFBOARD_LOCAL_PORT + i, GCS_LOCAL_PORT + i);
            continue;
        }
        let simulator = match TcpListener::bind(localhost(SIMULATOR_PORT + i)).await {
            Ok(l) => l,
            Err(e) => {
                last_error = format!("{}: {e}", localhost(SIMULATOR_PORT + i));
                continue;
            }
        };
        match UdpSocket::bind(localhost(OFFBOARD_PEER_PORT + i)).await {
            Ok(offboard) => return Ok(Px4Ports { instance: i, simulator, offboard }),
            Err(e) => last_error = format!("{}: {e}", localhost(OFFBOARD_PEER_PORT + i)),
        }
    }
    Err(Error::Address { address: format!("PX4 instance {}", instance.map_or("0-99".into(), |i| i.to_string())), message: last_error })
}

/// PX4 SITL's MAVLink system id: its rcS sets MAV_SYS_ID to instance + 1 at every
/// start, over saved parameters and PX4_PARAM_ overrides.
pub fn px4_system_id(instance: u16) -> u8 {
    u8::try_from(instance + 1).unwrap_or(u8::MAX)
}

/// The `px4-sitl` backend: starts PX4 SITL (`bin`) on the first free instance (or the
/// one given) with its working folder beside the record, waits for it to connect to
/// the simulator port; the side stops it when the flight is over.
#[allow(clippy::too_many_arguments)]
pub(crate) async fn start(setup: &FlightSetup, bin: &Path, instance: Option<u16>, connect_timeout_s: f64, reply_timeout_s: f64, record: &Path, rec: &mut Recorder, cancel: &CancellationToken) -> Result<Start<HilSide<TcpStream>>> {
    let ports = bind_px4_ports(instance).await?;
    let working_dir = crate::hil::px4::working_dir(record);
    let (console_tx, mut console) = tokio::sync::mpsc::unbounded_channel::<String>();
    Log { rec }.event(0, 2, &format!("starting PX4 SITL {} as instance {} in {}", bin.display(), ports.instance, working_dir.display()))?;
    let timeout = std::time::Duration::from_secs_f64(connect_timeout_s);
    let (px4, stream) = match crate::hil::px4::start_connected(bin, ports.instance, &working_dir, &ports.simulator, timeout, console_tx, cancel).await {
        Started::Connected { process, stream } => (process, stream),
        Started::Failed { detail, interrupted } => {
            while let Ok(line) = console.try_recv() {
                record_console(rec, 0, &line)?;
            }
            let cause = if interrupted { EndCause::Interrupted } else { EndCause::Px4NeverConnected };
            return Ok(Start::Ended(never_flown(&setup.sim, &setup.wind_series, rec, "px4-sitl", cause, detail)?));
        }
    };
    Log { rec }.event(0, 2, "PX4 connected to the simulator port")?;
    let sim = HilSimulator::with_wind_series(&setup.sim, setup.wind_series.clone(), &SensorConfig::default())?;
    let options = hil_options(reply_timeout_s, setup.realtime, 0, false);
    Ok(Start::Ready(HilSide::sitl(sim, stream, &options, ports.offboard, ports.instance, Some(px4), console)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_sitl_instance_n_is_system_n_plus_1() {
        assert_eq!(px4_system_id(0), 1);
        assert_eq!(px4_system_id(1), 2);
        assert_eq!(px4_system_id(99), 100);
    }
}
