//! The record as a typed contract: every topic's payload written through the real
//! recorder, read back from the file and decoded into the same types; the schema in
//! the file is the one generated from the type; the run's end never comes before an
//! earlier message.

use std::collections::BTreeMap;

use rig::record::topics::*;
use rig::record::{Recorder, Topic};

/// Every message of a finished record: (topic, log time, JSON bytes), and its schemas
/// by topic (name, data).
fn read_back(path: &std::path::Path) -> (Vec<(String, u64, Vec<u8>)>, BTreeMap<String, (String, Vec<u8>)>) {
    let bytes = std::fs::read(path).unwrap();
    let mut messages = Vec::new();
    let mut schemas = BTreeMap::new();
    for m in mcap::MessageStream::new(&bytes).unwrap() {
        let m = m.unwrap();
        let schema = m.channel.schema.as_ref().expect("every channel has a schema");
        schemas.insert(m.channel.topic.clone(), (schema.name.clone(), schema.data.to_vec()));
        messages.push((m.channel.topic.clone(), m.log_time, m.data.to_vec()));
    }
    (messages, schemas)
}

fn stamp(ns: u64) -> Time {
    Time::from_ns(ns)
}

fn log(ns: u64, name: &str) -> Log {
    Log::line(ns, 2, name, format!("{name} says hello"))
}

#[test]
fn every_topic_round_trips_through_the_recorder_in_its_own_type() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("round-trip.mcap");
    let mut rec = Recorder::create(&path, BTreeMap::new()).unwrap();

    let mavlink = MavlinkMessage {
        source: Party::Px4,
        destination: Party::Simulator,
        system_id: 1,
        component_id: 1,
        sequence: 7,
        message_id: 0,
        name: "HEARTBEAT".into(),
        fields: serde_json::json!({ "type": "HEARTBEAT", "custom_mode": 0 }),
        raw: "/QkAAAcBAQAAAAAAAAACAwAAAw==".into(),
        fault: Some(LinkFate { outcome: LinkOutcome::Delivered, faults: vec![0, 2], delivered_time_s: vec![0.25, 0.25] }),
    };
    let fault = FaultEvent { time_s: 5.0, index: 1, event: FaultPhase::Start, kind: "loss".into(), target: "agent->vehicle".into(), params: serde_json::json!({ "probability": 0.3 }), reason: "at 5 s".into() };
    let image = CompressedImage { timestamp: stamp(1_000), frame_id: "camera".into(), data: "/9j/".into(), format: "jpeg".into() };
    let calibration = CameraCalibration {
        timestamp: stamp(2_000),
        frame_id: "camera".into(),
        width: 640,
        height: 480,
        distortion_model: "plumb_bob".into(),
        d: vec![0.1, -0.2, 0.0, 0.0, 0.05],
        k: [600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0],
        r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
        p: [600.0, 0.0, 320.0, 0.0, 0.0, 600.0, 240.0, 0.0, 0.0, 0.0, 1.0, 0.0],
    };
    let frame = CameraFrame { sequence: 3, capture_time_s: 0.1, delivered_time_s: 0.12, tags_in_view: vec![0, 5], answered: true, detected: true, dropped: false, blur_px: [0.5, 1.25], fault: Some(CameraFrameFault { faults: vec![3], dropped: false, frozen: true, image_crc32: Some(0xdead_beef) }) };
    let pose = Pose { position: Vector3 { x: 1.0, y: 2.0, z: -3.0 }, orientation: Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 } };
    let drone = PoseInFrame { timestamp: stamp(3_000), frame_id: "ned".into(), pose };
    let platform = PoseInFrame { timestamp: stamp(3_000), frame_id: "ned".into(), pose: Pose { position: Vector3 { x: 1.5, y: 0.4, z: -0.3 }, ..pose } };
    let tf = FrameTransforms {
        transforms: vec![FrameTransform { timestamp: stamp(3_000), parent_frame_id: "ned".into(), child_frame_id: "drone".into(), translation: pose.position, rotation: pose.orientation }],
    };
    let truth = TruthState {
        time_s: 0.02,
        drone_pos_ned: [1.0, 2.0, -3.0],
        drone_vel_ned: [0.1, 0.0, 0.2],
        drone_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
        platform_pos_ned: [1.5, 0.4, -0.3],
        platform_vel_ned: [0.0; 3],
        platform_heading: 0.3,
        feet_in_contact: 4,
        feet_on_pad: 2,
        armed: true,
        mode: "OFFBOARD".into(),
    };
    let wind = Wind { time_s: 0.1, air_vel_ned: [1.0, -0.5, 0.0] };
    let touchdown = Contact::Touchdown { time_s: 9.5, surface: Surface::Pad, pos_ned: [1.5, 0.4, -0.5], offset_in_pad_m: Some([0.03, -0.04]), impact_speed_mps: 0.4, slip_speed_mps: 0.1 };
    let off_pad = Contact::Touchdown { time_s: 9.6, surface: Surface::Ground, pos_ned: [3.0, 0.4, 0.0], offset_in_pad_m: None, impact_speed_mps: 0.4, slip_speed_mps: 0.1 };
    let crash = Contact::Crash { time_s: 9.7, cause: CrashCause::TippedOver };
    let end = RunEnd {
        time_s: 17.039,
        cause: EndCause::Px4Disconnected,
        detail: "PX4 closed the link".into(),
        agent_exit_code: Some(0),
        frames_sent: 850,
        frames_dropped: 1,
        lockstep_timeouts: 0,
        flight_wall_s: Some(4.5),
        wall_s: Some(5.25),
        backend: Some("px4-sitl".into()),
        landing_rule: Some(LandingRule::RestingOnPad),
        hil: Some(serde_json::json!({ "overruns": 0, "link_load": null })),
        flight_profile: Some(FlightProfile { vehicle_s: 3.1, agent_wait_s: 0.4, camera_wait_s: 0.2, paced_s: 0.0, loop_s: 0.8, rig_cpu_s: Some(2.5), agent_cpu_s: Some(1.2), vehicle_cpu_s: Some(2.0) }),
        links: vec![LinkCounts { source: Some(Party::Agent), destination: Some(Party::Px4), sent: 100, delivered: 69, dropped: 31, corrupted: 2, delayed: 69, duplicated: 0, before_peer: 0 }],
    };

    rec.write(Topic::Mavlink, 10, &mavlink).unwrap();
    rec.write(Topic::CameraImage, 20, &image).unwrap();
    rec.write(Topic::CameraCalibration, 30, &calibration).unwrap();
    rec.write(Topic::CameraFrames, 40, &frame).unwrap();
    rec.write(Topic::TruthDrone, 50, &drone).unwrap();
    rec.write(Topic::TruthPlatform, 50, &platform).unwrap();
    rec.write(Topic::Tf, 50, &tf).unwrap();
    rec.write(Topic::TruthState, 50, &truth).unwrap();
    rec.write(Topic::Wind, 60, &wind).unwrap();
    for c in [&touchdown, &off_pad, &crash] {
        rec.write(Topic::TruthContact, 70, c).unwrap();
    }
    rec.write(Topic::Events, 80, &log(80, "rig")).unwrap();
    rec.write(Topic::AgentLog, 80, &log(80, "agent")).unwrap();
    rec.write(Topic::Px4Log, 80, &log(80, "px4")).unwrap();
    rec.write(Topic::Faults, 85, &fault).unwrap();
    rec.write(Topic::RunEnd, 90, &end).unwrap();
    // A payload on a topic of another schema is refused, and nothing is written.
    let wrong = rec.write(Topic::TruthState, 95, &wind).unwrap_err().to_string();
    assert!(wrong.contains("rig.Wind") && wrong.contains("/truth/state"), "{wrong}");
    rec.finish().unwrap();

    let (messages, schemas) = read_back(&path);
    assert_eq!(messages.len(), 17, "{:?}", messages.iter().map(|m| &m.0).collect::<Vec<_>>());
    let mut seen = std::collections::HashSet::new();
    for (topic, _, data) in &messages {
        let t = Topic::from_name(topic).unwrap();
        seen.insert(t);
        let ok = match t {
            Topic::Mavlink => decode::<MavlinkMessage>(topic, data).unwrap() == mavlink,
            Topic::CameraImage => decode::<CompressedImage>(topic, data).unwrap() == image,
            Topic::CameraCalibration => decode::<CameraCalibration>(topic, data).unwrap() == calibration,
            Topic::CameraFrames => decode::<CameraFrame>(topic, data).unwrap() == frame,
            Topic::TruthDrone => decode::<PoseInFrame>(topic, data).unwrap() == drone,
            Topic::TruthPlatform => decode::<PoseInFrame>(topic, data).unwrap() == platform,
            Topic::Tf => decode::<FrameTransforms>(topic, data).unwrap() == tf,
            Topic::TruthState => decode::<TruthState>(topic, data).unwrap() == truth,
            Topic::Wind => decode::<Wind>(topic, data).unwrap() == wind,
            Topic::TruthContact => [&touchdown, &off_pad, &crash].contains(&&decode::<Contact>(topic, data).unwrap()),
            Topic::Events => decode::<Log>(topic, data).unwrap() == log(80, "rig"),
            Topic::AgentLog => decode::<Log>(topic, data).unwrap() == log(80, "agent"),
            Topic::Px4Log => decode::<Log>(topic, data).unwrap() == log(80, "px4"),
            Topic::Faults => decode::<FaultEvent>(topic, data).unwrap() == fault,
            Topic::RunEnd => decode::<RunEnd>(topic, data).unwrap() == end,
        };
        assert!(ok, "{topic} did not come back as written: {}", String::from_utf8_lossy(data));
    }
    assert_eq!(seen.len(), Topic::ALL.len(), "every topic was written and read");

    // The schema each channel carries is the one generated from its type.
    for t in Topic::ALL {
        let (name, data) = &schemas[t.name()];
        assert_eq!(name, t.schema_name());
        assert_eq!(serde_json::from_slice::<serde_json::Value>(data).unwrap(), t.schema(), "{}", t.name());
    }
}

/// The names the record has always used, on the wire.
#[test]
fn the_payloads_keep_the_record_field_names() {
    let parties: Vec<String> = [Party::Agent, Party::Gcs, Party::Vehicle, Party::Px4, Party::Simulator].iter().map(|p| serde_json::to_value(p).unwrap().as_str().unwrap().to_string()).collect();
    assert_eq!(parties, ["agent", "gcs", "vehicle", "px4", "simulator"]);
    // Every party a writer uses is in the schema (px4 and simulator were not).
    let schema = serde_json::to_string(&Topic::Mavlink.schema()).unwrap();
    for p in &parties {
        assert!(schema.contains(&format!("\"{p}\"")), "{p} missing from rig.MavlinkMessage: {schema}");
    }
    let crash = serde_json::to_value(Contact::Crash { time_s: 1.0, cause: CrashCause::HardImpact }).unwrap();
    assert_eq!(crash, serde_json::json!({ "kind": "crash", "time_s": 1.0, "cause": "HardImpact" }));
    let calibration = serde_json::to_value(CameraCalibration {
        timestamp: Time::from_ns(1_500_000_000),
        frame_id: "camera".into(),
        width: 1,
        height: 1,
        distortion_model: "plumb_bob".into(),
        d: vec![],
        k: [0.0; 9],
        r: [0.0; 9],
        p: [0.0; 12],
    })
    .unwrap();
    let keys: Vec<&String> = calibration.as_object().unwrap().keys().collect();
    assert_eq!(keys, ["D", "K", "P", "R", "distortion_model", "frame_id", "height", "timestamp", "width"]);
    assert_eq!(calibration["timestamp"], serde_json::json!({ "sec": 1, "nsec": 500_000_000 }));
    assert_eq!(EndCause::RigError.name(), "rig_error");
}

/// A run that ends at 17.039 s: its end is recorded at 17 039 000 000 ns, not below
/// the truth written at that moment (f64 seconds times 1e9 gave 17 038 999 999).
#[test]
fn the_run_end_never_comes_before_an_earlier_message() {
    use rig::run::end::{record_run_end, EndCause, FlightReport};
    use rig::world::{multicopter::Airframe, platform::PlatformConfig, wind::Wind as WorldWind, World};
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("end.mcap");
    let mut rec = Recorder::create(&path, BTreeMap::new()).unwrap();
    let world = World::new(Airframe::iris(), WorldWind::calm(), &PlatformConfig::default(), 1);
    let end_us = 17_039_000;
    rec.write(Topic::TruthState, end_us * 1000, &TruthState::of(&world, end_us * 1000, false, "MANUAL")).unwrap();
    let report = FlightReport::from_world(&world, &[], end_us, EndCause::DurationReached, "the duration was reached".into(), "builtin");
    record_run_end(&mut rec, &report).unwrap();
    rec.finish().unwrap();
    let (messages, _) = read_back(&path);
    let times: Vec<u64> = messages.iter().map(|m| m.1).collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "{times:?}");
    let (topic, time, _) = messages.last().unwrap();
    assert_eq!((topic.as_str(), *time), ("/run/end", 17_039_000_000));
}

/// An attached vehicle that touched down on the pad, disarmed there and was left behind
/// by the pad: the run's report and `rig eval` of its record both say it landed, by
/// `disarmed_on_pad`, and the record names the rule; the same truth judged by the
/// rig's own world's rule (`resting_on_pad`) did not land.
#[test]
fn the_report_and_eval_judge_a_landing_by_the_same_rule() {
    use rig::landing::{LandingRule, LandingSample};
    use rig::run::end::{record_run_end, EndCause, FlightReport};
    use rig::world::contact::{Surface as WorldSurface, Touchdown};
    use rig::world::{multicopter::Airframe, platform::PlatformConfig, wind::Wind as WorldWind, World};
    let dir = tempfile::tempdir().unwrap();
    let mut world = World::new(Airframe::iris(), WorldWind::calm(), &PlatformConfig::default(), 1);
    let touchdown = Touchdown { time_s: 10.0, surface: WorldSurface::Pad, pos_in_ned: [1.0, 0.0, 0.0], offset_in_pad_m: Some([0.03, 0.03]), impact_speed_mps: 0.3, slip_speed_mps: 0.1 };
    world.contact.touchdowns.push(touchdown);
    let judged = |backend: &'static str| {
        let path = dir.path().join(format!("{backend}.mcap"));
        let mut rec = Recorder::create(&path, BTreeMap::from([("backend".to_string(), backend.to_string())])).unwrap();
        let mut samples = Vec::new();
        // Armed until 11 s, feet on the pad from 10 s until the pad left at 13 s.
        for i in 0..=750u64 {
            let t_ns = i * 20_000_000;
            let t_s = t_ns as f64 * 1e-9;
            let mut state = TruthState::of(&world, t_ns, t_s < 11.0, "OFFBOARD");
            state.feet_on_pad = if (10.0..13.0).contains(&t_s) { 4 } else { 0 };
            rec.write(Topic::TruthState, t_ns, &state).unwrap();
            samples.push(LandingSample::from(&state));
            if i == 500 {
                rec.write(Topic::TruthContact, t_ns, &Contact::touchdown(&touchdown)).unwrap();
            }
        }
        let report = FlightReport::from_world(&world, &samples, 15_000_000, EndCause::AgentFinished, "landed".into(), backend);
        record_run_end(&mut rec, &report).unwrap();
        rec.finish().unwrap();
        let (metrics, _) = rig::eval::metrics(&path).unwrap();
        assert_eq!((metrics.landed_on_pad, metrics.landing_rule), (report.landed_on_pad, Some(report.landing_rule)), "{backend}");
        let (messages, _) = read_back(&path);
        let end: RunEnd = serde_json::from_slice(&messages.last().unwrap().2).unwrap();
        assert_eq!(end.landing_rule, Some(report.landing_rule));
        (report.landed_on_pad, report.landing_rule)
    };
    assert_eq!(judged("attach"), (true, LandingRule::DisarmedOnPad));
    assert_eq!(judged("builtin"), (false, LandingRule::RestingOnPad));
}

/// A record whose message lacks a field its type requires is refused, naming the
/// topic and the field, instead of the metric going quietly unmeasured.
#[test]
fn eval_refuses_a_message_that_does_not_fit_its_type() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("renamed.mcap");
    let mut writer = mcap::Writer::new(std::io::BufWriter::new(std::fs::File::create(&path).unwrap())).unwrap();
    let schema = serde_json::to_vec(&Topic::CameraFrames.schema()).unwrap();
    let schema_id = writer.add_schema("rig.CameraFrame", "jsonschema", &schema).unwrap();
    let channel = writer.add_channel(schema_id, "/camera/frames", "json", &BTreeMap::new()).unwrap();
    // `detected` renamed to `found`, as a writer's typo would.
    let data = br#"{"sequence":0,"capture_time_s":0.1,"delivered_time_s":0.12,"tags_in_view":[],"answered":true,"found":true}"#;
    writer.write_to_known_channel(&mcap::records::MessageHeader { channel_id: channel, sequence: 1, log_time: 1, publish_time: 1 }, data).unwrap();
    writer.finish().unwrap();
    drop(writer);
    let error = rig::eval::metrics(&path).unwrap_err().to_string();
    assert!(error.contains("renamed.mcap") && error.contains("/camera/frames") && error.contains("detected"), "{error}");
    let error = rig::review::data::read(&path).unwrap_err().to_string();
    assert!(error.contains("/camera/frames") && error.contains("detected"), "{error}");
}
