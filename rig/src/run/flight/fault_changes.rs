//! Faults starting and ending mid-flight: what their triggers look at, and what a
//! change does to the vehicle side and the record.

use super::super::backend::VehicleSide;
use super::super::faults::camera::CameraFaults;
use super::super::faults::vehicle::{inject_failure_params, VehicleFaults};
use super::super::faults::{Change, Conditions, FaultKind, Part, Schedule};
use super::super::log::Log;
use super::super::router::Router;
use crate::error::Result;
use crate::record::topics::{FaultEvent, FaultPhase};
use crate::record::Topic;

use super::Flight;

impl<V: VehicleSide> Flight<'_, V> {
    /// The faults due at `before_us` start and end: each change reaches the router (link
    /// faults), the camera (with an agent flying), the record and the vehicle side (a
    /// bench test's sensor and vehicle faults act as an agent's flight's do).
    pub(super) fn start_and_end_faults(&mut self, before_us: u64, mut camera_faults: Option<&mut CameraFaults>) -> Result<()> {
        for change in self.schedule.update(before_us, &conditions(&*self.side, &self.router)) {
            let (index, active) = match change {
                Change::Started(i) => (i, true),
                Change::Ended(i) => (i, false),
            };
            self.router.set_fault_active(index, active);
            if let Some(camera) = camera_faults.as_deref_mut() {
                camera.set_active(index, active);
            }
            record_fault(&mut self.log, before_us * 1000, &self.schedule, index, active)?;
            apply_vehicle_fault(&mut *self.side, &self.schedule, index, active, before_us * 1000, &mut self.log)?;
        }
        Ok(())
    }
}

/// What the faults' triggers look at now.
fn conditions<'a>(side: &impl VehicleSide, router: &Router) -> Conditions<'a> {
    let world = side.world();
    let drone = &world.vehicle.state.pos_in_ned;
    let pad = &world.platform.state.pad_centre_in_ned;
    Conditions {
        armed: side.armed(),
        altitude_m: -drone.z,
        agent_stage: router.agent_stage().map(vision_contract::telemetry::stage_name),
        platform_distance_m: (drone.xy() - pad.xy()).norm(),
    }
}

/// A sensor or vehicle fault starting or ending: the side gets what all the active
/// ones add up to now, and PX4's own injection its command.
fn apply_vehicle_fault(side: &mut impl VehicleSide, schedule: &Schedule, index: usize, active: bool, t_ns: u64, log: &mut Log) -> Result<()> {
    let spec = &schedule.specs()[index];
    if spec.kind.part().is_none_or(|p| p == Part::Camera) {
        return Ok(());
    }
    if spec.kind == FaultKind::Px4Failure {
        if let Some(params) = inject_failure_params(spec, active) {
            side.inject_px4_failure(params, t_ns, log)?;
        }
        return Ok(());
    }
    let specs = schedule.specs();
    side.set_vehicle_faults(&VehicleFaults::of((0..specs.len()).filter(|&i| schedule.is_active(i)).map(|i| &specs[i])));
    Ok(())
}

/// A fault starting or ending, on `/faults` and `/events`.
fn record_fault(log: &mut Log, t_ns: u64, schedule: &Schedule, index: usize, started: bool) -> Result<()> {
    let spec = &schedule.specs()[index];
    let params = serde_json::to_value(&spec.params).unwrap_or_default();
    let reason = if started { schedule.reason(index).to_string() } else { format!("after {} s", spec.duration_s.unwrap_or(0.0)) };
    let event = FaultEvent { time_s: t_ns as f64 * 1e-9, index, event: if started { FaultPhase::Start } else { FaultPhase::End }, kind: spec.kind.name(), target: spec.target.clone(), params: params.clone(), reason: reason.clone() };
    log.rec.write(Topic::Faults, t_ns, &event)?;
    let what = if started { "starts" } else { "ends" };
    log.event(t_ns, 3, &format!("fault {index} ({} on {}) {what}: {reason}; {params}", event.kind, event.target))
}
