//! MAVLink 2 bytes to messages and back, without I/O. Datagrams and stream chunks may
//! hold several frames, garbage between them, or a frame cut short.

use mavlink::dialects::common::MavMessage;
use mavlink::{MavHeader, MavlinkVersion, Message as _};

use crate::vehicle::autopilot::Outgoing;

/// COMMAND_ACK's CRC extra, for acks whose command number the encoder writes itself.
const COMMAND_ACK_CRC_EXTRA: u8 = 143;
const COMMAND_ACK_ID: u32 = 77;

#[derive(Debug, Clone)]
pub enum Decoded {
    Message(MavHeader, MavMessage),
    /// A COMMAND_LONG or COMMAND_INT with a command number outside the dialect.
    UnknownCommand { header: MavHeader, command_id: u16, target_system: u8, target_component: u8 },
}

impl Decoded {
    pub fn header(&self) -> &MavHeader {
        match self {
            Decoded::Message(h, _) => h,
            Decoded::UnknownCommand { header, .. } => header,
        }
    }
}

/// What a decode pass found, besides the messages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DecodeStats {
    pub frames: u64,
    /// Frames whose CRC held but whose payload the dialect refused (bad enum value).
    /// Frames of messages the dialect does not know fail their CRC check (the CRC
    /// extra is per message) and are skipped like garbage.
    pub unparsed: u64,
}

/// Length of the frame that would start at `bytes[0]`, from its header alone.
fn candidate_frame_len(bytes: &[u8]) -> Option<usize> {
    match bytes.first()? {
        &mavlink::MAV_STX_V2 => {
            let len = *bytes.get(1)? as usize;
            let signed = bytes.get(2)? & 0x01 != 0;
            Some(12 + len + if signed { 13 } else { 0 })
        }
        &mavlink::MAV_STX => Some(8 + *bytes.get(1)? as usize),
        _ => None,
    }
}

fn raw_frame_len(raw: &mavlink::MAVLinkMessageRaw) -> usize {
    match raw {
        mavlink::MAVLinkMessageRaw::V1(m) => m.raw_bytes().len(),
        mavlink::MAVLinkMessageRaw::V2(m) => m.raw_bytes().len(),
    }
}

/// Decodes every CRC-valid frame in `bytes`, skipping anything else. Each candidate
/// frame is checked on its own, so a stray start byte cannot swallow the frames after
/// it.
pub fn decode(bytes: &[u8], out: &mut Vec<Decoded>) -> DecodeStats {
    decode_with_ranges(bytes, out, &mut Vec::new())
}

/// As `decode`, also giving each decoded message's byte range in `bytes`.
pub fn decode_with_ranges(bytes: &[u8], out: &mut Vec<Decoded>, ranges: &mut Vec<std::ops::Range<usize>>) -> DecodeStats {
    let mut stats = DecodeStats::default();
    let mut i = 0;
    while i < bytes.len() {
        let Some(len) = candidate_frame_len(&bytes[i..]) else {
            i += 1;
            continue;
        };
        if i + len > bytes.len() {
            i += 1;
            continue;
        }
        let mut reader = mavlink::MavlinkReader::new(&bytes[i..i + len]);
        // The reader resynchronises by itself; only a frame that fills the whole
        // window is the one that starts at `i`.
        let raw = match reader.read_any_raw_message::<MavMessage>() {
            Ok(raw) if raw_frame_len(&raw) == len => raw,
            _ => {
                i += 1;
                continue;
            }
        };
        let range = i..i + len;
        i += len;
        stats.frames += 1;
        let header = MavHeader { system_id: raw.system_id(), component_id: raw.component_id(), sequence: raw.sequence() };
        let id = raw.message_id();
        match MavMessage::parse(raw.version(), id, raw.payload()) {
            Ok(message) => {
                out.push(Decoded::Message(header, message));
                ranges.push(range);
            }
            Err(_) if id == 76 || id == 75 => {
                // COMMAND_LONG / COMMAND_INT: command at byte 28, targets at 30 and 31
                // (MAVLink 2 trims trailing zeros, so pad).
                let mut payload = [0u8; 64];
                let p = raw.payload();
                payload[..p.len().min(64)].copy_from_slice(&p[..p.len().min(64)]);
                out.push(Decoded::UnknownCommand {
                    header,
                    command_id: u16::from_le_bytes([payload[28], payload[29]]),
                    target_system: payload[30],
                    target_component: payload[31],
                });
                ranges.push(range);
            }
            Err(_) => stats.unparsed += 1,
        }
    }
    stats
}

/// Frames from a byte stream (TCP, serial) that may split a frame across reads: the
/// tail of a frame cut short waits for the next bytes.
#[derive(Debug, Default)]
pub struct StreamDecoder {
    buf: Vec<u8>,
    consumed: usize,
    decoded: Vec<Decoded>,
    ranges: Vec<std::ops::Range<usize>>,
}

/// A tail longer than any MAVLink frame without one in it is garbage.
const MAX_PENDING_BYTES: usize = 512;

impl StreamDecoder {
    /// Adds what arrived; returns every frame now complete, with its raw bytes.
    pub fn push(&mut self, bytes: &[u8]) -> impl Iterator<Item = (&Decoded, &[u8])> {
        self.buf.drain(..self.consumed);
        self.buf.extend_from_slice(bytes);
        self.decoded.clear();
        self.ranges.clear();
        decode_with_ranges(&self.buf, &mut self.decoded, &mut self.ranges);
        self.consumed = self.ranges.last().map_or(0, |r| r.end);
        if self.buf.len() - self.consumed > MAX_PENDING_BYTES {
            self.consumed = self.buf.len();
        }
        let buf = &self.buf;
        self.decoded.iter().zip(self.ranges.iter()).map(move |(d, r)| (d, &buf[r.clone()]))
    }
}

/// Encodes outgoing messages of one link, numbering them in sequence.
#[derive(Debug, Clone)]
pub struct Encoder {
    system_id: u8,
    component_id: u8,
    sequence: u8,
}

impl Encoder {
    pub fn new(system_id: u8, component_id: u8) -> Self {
        Self { system_id, component_id, sequence: 0 }
    }

    /// The sequence number the next message will carry.
    pub fn next_sequence(&self) -> u8 {
        self.sequence
    }

    /// Appends one MAVLink 2 frame to `buf`; returns its sequence number.
    pub fn encode(&mut self, outgoing: &Outgoing, buf: &mut Vec<u8>) -> u8 {
        let sequence = self.sequence;
        self.sequence = self.sequence.wrapping_add(1);
        let header = MavHeader { system_id: self.system_id as u32, component_id: self.component_id, sequence };
        let start = buf.len();
        // Writing to a Vec cannot fail.
        let _ = mavlink::write_versioned_msg(buf, MavlinkVersion::V2, header, &outgoing.message);
        if let Some(command_id) = outgoing.command_id_override {
            patch_command_ack(&mut buf[start..], command_id);
        }
        sequence
    }
}

/// Writes `command_id` into an encoded COMMAND_ACK frame and mends its CRC.
fn patch_command_ack(frame: &mut [u8], command_id: u16) {
    // MAVLink 2: STX, len, incompat, compat, seq, sysid, compid, msgid[3], payload, crc[2].
    if frame.len() < 12 || frame[0] != mavlink::MAV_STX_V2 {
        return;
    }
    let len = frame[1] as usize;
    let id = u32::from_le_bytes([frame[7], frame[8], frame[9], 0]);
    if id != COMMAND_ACK_ID || len < 2 || frame.len() < 10 + len + 2 {
        return;
    }
    frame[10..12].copy_from_slice(&command_id.to_le_bytes());
    let crc = mavlink::calculate_crc(&frame[1..10 + len], COMMAND_ACK_CRC_EXTRA);
    frame[10 + len..12 + len].copy_from_slice(&crc.to_le_bytes());
}

#[cfg(test)]
mod stream_tests {
    use super::*;

    #[test]
    fn a_frame_split_across_reads_comes_out_once_whole() {
        let mut enc = Encoder::new(1, 1);
        let mut bytes = Vec::new();
        for _ in 0..2 {
            enc.encode(&Outgoing { link: None, message: MavMessage::HEARTBEAT(Default::default()), command_id_override: None }, &mut bytes);
        }
        let cut = bytes.len() / 2 + 3;
        let mut s = StreamDecoder::default();
        assert_eq!(s.push(&bytes[..cut]).count(), 1);
        let rest: Vec<usize> = s.push(&bytes[cut..]).map(|(_, raw)| raw.len()).collect();
        assert_eq!(rest, vec![bytes.len() / 2]);
        assert_eq!(s.push(&[0u8; 600]).count(), 0);
        assert_eq!(s.push(&bytes).count(), 2, "garbage is dropped, not kept in front of frames");
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::*;
    use rand::{Rng, SeedableRng};

    fn heartbeat() -> Outgoing {
        Outgoing { link: None, message: MavMessage::HEARTBEAT(HEARTBEAT_DATA::DEFAULT), command_id_override: None }
    }

    #[test]
    fn round_trip_several_frames_with_garbage_between() {
        let mut enc = Encoder::new(1, 1);
        let mut buf = vec![0x00, 0xFD, 0x13];
        enc.encode(&heartbeat(), &mut buf);
        buf.extend_from_slice(&[0xFE, 0xFD, 1, 2, 3]);
        enc.encode(&heartbeat(), &mut buf);
        let mut out = Vec::new();
        let stats = decode(&buf, &mut out);
        assert_eq!(out.len(), 2, "{stats:?}");
        match &out[1] {
            Decoded::Message(h, MavMessage::HEARTBEAT(_)) => assert_eq!(h.sequence, 1),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn random_bytes_never_panic() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut out = Vec::new();
        for _ in 0..2000 {
            let len = rng.random_range(0..600);
            let mut bytes: Vec<u8> = (0..len).map(|_| rng.random()).collect();
            // Sprinkle start markers so the parser tries hard.
            for i in (0..bytes.len()).step_by(37) {
                bytes[i] = 0xFD;
            }
            decode(&bytes, &mut out);
        }
    }

    #[test]
    fn unknown_command_ack_carries_its_number() {
        let mut enc = Encoder::new(1, 1);
        let header = MavHeader { system_id: 255, component_id: 190, sequence: 0 };
        let mut ack = super::super::super::vehicle::autopilot::tests_support::unsupported_ack_for(31337, &header);
        ack.link = Some(0);
        let mut buf = Vec::new();
        enc.encode(&ack, &mut buf);
        // A generic MAVLink parser (CRC checked) reads the frame back; the dialect
        // cannot name command 31337, so check the raw payload.
        let mut reader = mavlink::MavlinkReader::new(&buf[..]);
        let raw = reader.read_any_raw_message::<MavMessage>().expect("valid CRC");
        assert_eq!(raw.message_id(), 77);
        assert_eq!(u16::from_le_bytes([raw.payload()[0], raw.payload()[1]]), 31337);
        assert_eq!(raw.payload()[2], MavResult::MAV_RESULT_UNSUPPORTED as u8);
    }
}
