//! The frame stream, without I/O: encoding and an incremental decoder fed bytes.
//! The wire format is specified in `schemas/frame-stream.md`; this is its reference.

/// "LRFS": landing-rig frame stream.
pub const MAGIC: [u8; 4] = *b"LRFS";
pub const VERSION: u8 = 1;
pub const ENVELOPE_LEN: usize = 12;
pub const FRAME_HEADER_LEN: usize = 40;
pub const ANSWER_LEN: usize = 16;
/// Largest body a peer accepts: a 8192 x 8192 bgr8 frame fits; nothing larger is sent.
pub const MAX_BODY_LEN: usize = 8192 * 8192 * 3 + FRAME_HEADER_LEN;
pub const MAX_DIMENSION: u32 = 8192;
const NO_SEQUENCE: u16 = 0xFFFF;

const KIND_FRAME: u8 = 1;
const KIND_ANSWER: u8 = 2;
const KIND_END: u8 = 3;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    /// An image-less tick: a frame the camera dropped still keeps the agent's clock.
    None,
    Mono8,
    Bgr8,
}

impl PixelFormat {
    pub fn channels(self) -> u32 {
        match self {
            PixelFormat::None => 0,
            PixelFormat::Mono8 => 1,
            PixelFormat::Bgr8 => 3,
        }
    }

    fn code(self) -> u8 {
        match self {
            PixelFormat::None => 0,
            PixelFormat::Mono8 => 1,
            PixelFormat::Bgr8 => 2,
        }
    }

    fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            0 => PixelFormat::None,
            1 => PixelFormat::Mono8,
            2 => PixelFormat::Bgr8,
            _ => return None,
        })
    }
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FrameHeader {
    /// Counts every frame of the run, image-less ticks included, from 0.
    pub sequence: u64,
    /// Simulated time of the middle of the exposure, microseconds.
    pub capture_time_us: u64,
    /// The MAVLink sequence number of the last message the rig forwarded to the agent
    /// before this frame (the lockstep barrier), if any.
    pub mavlink_barrier: Option<u8>,
    pub pixel_format: PixelFormat,
    pub width: u32,
    pub height: u32,
    /// Bytes per row, at least width * channels.
    pub stride: u32,
    /// Frames the rig has dropped for this receiver so far.
    pub dropped_frames: u32,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frame {
    pub header: FrameHeader,
    pub pixels: Vec<u8>,
}

/// The agent's answer to a frame, sent once its reaction has gone out.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Answer {
    pub sequence: u64,
    /// The sequence number of the last MAVLink message the agent sent while reacting.
    pub last_mavlink_sequence: Option<u8>,
    pub detected: bool,
    /// The agent's last answer: its mission is over and it is about to exit. The rig
    /// ends the run right after it, so that the end is the same in every run.
    pub last: bool,
    pub processing_us: u32,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndReason {
    /// The run is over.
    Finished,
    /// The sender failed.
    Failed,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub struct End {
    pub reason: EndReason,
    pub message: String,
}

#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Message {
    Frame(Frame),
    Answer(Answer),
    End(End),
}

#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ProtocolError {
    #[error("bad magic {0:02x?}: expected \"LRFS\" (is this a landing-rig frame stream?)")]
    BadMagic([u8; 4]),
    #[error("protocol version {found}: this side speaks version {VERSION}")]
    WrongVersion { found: u8 },
    #[error("unknown message kind {0}")]
    UnknownKind(u8),
    #[error("body of {len} bytes is over the limit of {MAX_BODY_LEN}")]
    Oversized { len: usize },
    #[error("{kind} body of {len} bytes: expected {expected}")]
    BadLength { kind: &'static str, len: usize, expected: String },
    #[error("frame header: {0}")]
    BadFrameHeader(String),
    #[error("stream ended inside a message ({have} of {need} bytes)")]
    Truncated { have: usize, need: usize },
}

impl FrameHeader {
    /// Checks the header against itself; `body_len` is the envelope's.
    pub fn validate(&self) -> Result<usize, ProtocolError> {
        let bad = |m: String| Err(ProtocolError::BadFrameHeader(m));
        if self.pixel_format == PixelFormat::None {
            if self.width != 0 || self.height != 0 || self.stride != 0 {
                return bad("an image-less tick must have width, height and stride 0".into());
            }
            return Ok(0);
        }
        if self.width == 0 || self.height == 0 || self.width > MAX_DIMENSION || self.height > MAX_DIMENSION {
            return bad(format!("{}x{}: expected 1 to {MAX_DIMENSION} pixels each way", self.width, self.height));
        }
        let row = self.width as u64 * self.pixel_format.channels() as u64;
        if (self.stride as u64) < row || self.stride as u64 > row + 64 {
            return bad(format!("stride {} for a {}-byte row: expected the row plus at most 64 bytes of padding", self.stride, row));
        }
        Ok(self.stride as usize * self.height as usize)
    }
}

fn envelope(kind: u8, body_len: usize, out: &mut Vec<u8>) {
    out.extend_from_slice(&MAGIC);
    out.push(VERSION);
    out.push(kind);
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&(body_len as u32).to_le_bytes());
}

fn seq_to_wire(s: Option<u8>) -> u16 {
    s.map_or(NO_SEQUENCE, u16::from)
}

fn seq_from_wire(v: u16) -> Option<u8> {
    (v <= 255).then_some(v as u8)
}

/// Appends an encoded frame; the pixels must match the header.
pub fn encode_frame(header: &FrameHeader, pixels: &[u8], out: &mut Vec<u8>) -> Result<(), ProtocolError> {
    let image_len = header.validate()?;
    if pixels.len() != image_len {
        return Err(ProtocolError::BadFrameHeader(format!("{} pixel bytes for a header that says {image_len}", pixels.len())));
    }
    envelope(KIND_FRAME, FRAME_HEADER_LEN + image_len, out);
    out.extend_from_slice(&header.sequence.to_le_bytes());
    out.extend_from_slice(&header.capture_time_us.to_le_bytes());
    out.extend_from_slice(&seq_to_wire(header.mavlink_barrier).to_le_bytes());
    out.push(header.pixel_format.code());
    out.push(0);
    out.extend_from_slice(&header.width.to_le_bytes());
    out.extend_from_slice(&header.height.to_le_bytes());
    out.extend_from_slice(&header.stride.to_le_bytes());
    out.extend_from_slice(&header.dropped_frames.to_le_bytes());
    out.extend_from_slice(&[0u8; 4]);
    out.extend_from_slice(pixels);
    Ok(())
}

pub fn encode_answer(answer: &Answer, out: &mut Vec<u8>) {
    envelope(KIND_ANSWER, ANSWER_LEN, out);
    out.extend_from_slice(&answer.sequence.to_le_bytes());
    out.extend_from_slice(&seq_to_wire(answer.last_mavlink_sequence).to_le_bytes());
    out.extend_from_slice(&(answer.detected as u16 | (answer.last as u16) << 1).to_le_bytes());
    out.extend_from_slice(&answer.processing_us.to_le_bytes());
}

pub fn encode_end(end: &End, out: &mut Vec<u8>) {
    let text = end.message.as_bytes();
    let text = &text[..text.len().min(4096)];
    envelope(KIND_END, 1 + text.len(), out);
    out.push(match end.reason {
        EndReason::Finished => 0,
        EndReason::Failed => 1,
    });
    out.extend_from_slice(text);
}

fn u16_at(b: &[u8], i: usize) -> u16 {
    u16::from_le_bytes([b[i], b[i + 1]])
}
fn u32_at(b: &[u8], i: usize) -> u32 {
    u32::from_le_bytes(b[i..i + 4].try_into().unwrap_or_default())
}
fn u64_at(b: &[u8], i: usize) -> u64 {
    u64::from_le_bytes(b[i..i + 8].try_into().unwrap_or_default())
}

/// Decodes messages from a byte stream fed in pieces of any size. After an error the
/// stream is unusable: the peer broke the protocol.
///
/// A frame's pixels go into a vector of their own as soon as its header has been
/// checked, and that vector becomes `Frame::pixels`: a reader that fills
/// `append_target` in place (as `stream_io` does) copies each pixel once, from the
/// kernel, instead of three times (read buffer, message buffer, frame).
#[derive(Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    start: usize,
    /// The frame whose pixels are arriving; its envelope and header have left `buf`.
    pending: Option<PendingFrame>,
}

#[derive(Debug)]
struct PendingFrame {
    header: FrameHeader,
    pixels: Vec<u8>,
    image_len: usize,
}

impl Decoder {
    pub fn new() -> Self {
        Self::default()
    }

    pub fn push(&mut self, mut bytes: &[u8]) {
        if let Some(p) = &mut self.pending {
            let take = (p.image_len - p.pixels.len()).min(bytes.len());
            p.pixels.extend_from_slice(&bytes[..take]);
            bytes = &bytes[take..];
        }
        self.compact();
        self.buf.extend_from_slice(bytes);
    }

    /// Where the next bytes of the stream go, to be appended in place, and how many at
    /// most: the rest of a frame's pixels while they arrive (none beyond), else up to
    /// `read_size` more. Append only; `next` then sees them.
    pub fn append_target(&mut self, read_size: usize) -> (&mut Vec<u8>, usize) {
        if self.pending.is_none() {
            self.compact();
            return (&mut self.buf, read_size.max(1));
        }
        let p = self.pending.as_mut().expect("checked just above");
        let most = p.image_len - p.pixels.len();
        (&mut p.pixels, most)
    }

    fn compact(&mut self) {
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        }
    }

    /// Bytes received but not yet part of a whole message.
    pub fn buffered(&self) -> usize {
        let pending = self.pending.as_ref().map_or(0, |p| ENVELOPE_LEN + FRAME_HEADER_LEN + p.pixels.len());
        self.buf.len() - self.start + pending
    }

    /// Bytes still needed to finish the message in progress (at least 1 when empty).
    pub fn wanted(&self) -> usize {
        if let Some(p) = &self.pending {
            return (p.image_len - p.pixels.len()).max(1);
        }
        let have = self.buffered();
        if have < ENVELOPE_LEN {
            return ENVELOPE_LEN - have;
        }
        let b = &self.buf[self.start..];
        let body = u32_at(b, 8) as usize;
        (ENVELOPE_LEN + body.min(MAX_BODY_LEN)).saturating_sub(have).max(1)
    }

    /// The next whole message, if the bytes so far hold one.
    pub fn next(&mut self) -> Result<Option<Message>, ProtocolError> {
        if let Some(p) = &self.pending {
            if p.pixels.len() < p.image_len {
                return Ok(None);
            }
            let PendingFrame { header, pixels, .. } = self.pending.take().expect("pending");
            return Ok(Some(Message::Frame(Frame { header, pixels })));
        }
        let b = &self.buf[self.start..];
        if b.len() < ENVELOPE_LEN {
            // Check what we have of the magic early, to fail fast on garbage.
            let n = b.len().min(4);
            if b[..n] != MAGIC[..n] {
                let mut m = [0u8; 4];
                m[..n].copy_from_slice(&b[..n]);
                return Err(ProtocolError::BadMagic(m));
            }
            return Ok(None);
        }
        let magic: [u8; 4] = b[0..4].try_into().unwrap_or_default();
        if magic != MAGIC {
            return Err(ProtocolError::BadMagic(magic));
        }
        if b[4] != VERSION {
            return Err(ProtocolError::WrongVersion { found: b[4] });
        }
        let kind = b[5];
        let body_len = u32_at(b, 8) as usize;
        if body_len > MAX_BODY_LEN {
            return Err(ProtocolError::Oversized { len: body_len });
        }
        if !matches!(kind, KIND_FRAME | KIND_ANSWER | KIND_END) {
            return Err(ProtocolError::UnknownKind(kind));
        }
        // Check a frame's header before waiting for its pixels.
        if kind == KIND_FRAME && b.len() >= ENVELOPE_LEN + FRAME_HEADER_LEN {
            let header = parse_frame_header(&b[ENVELOPE_LEN..])?;
            let image_len = header.validate()?;
            if body_len != FRAME_HEADER_LEN + image_len {
                return Err(ProtocolError::BadLength { kind: "frame", len: body_len, expected: format!("{} (header + stride * height)", FRAME_HEADER_LEN + image_len) });
            }
            if b.len() < ENVELOPE_LEN + body_len {
                // The pixels so far move to the frame's own vector (everything after
                // `start` is this frame's), and the rest arrive there.
                let mut pixels = Vec::with_capacity(image_len);
                pixels.extend_from_slice(&b[ENVELOPE_LEN + FRAME_HEADER_LEN..]);
                self.buf.truncate(self.start);
                self.pending = Some(PendingFrame { header, pixels, image_len });
                return Ok(None);
            }
        } else if kind == KIND_FRAME && body_len < FRAME_HEADER_LEN {
            return Err(ProtocolError::BadLength { kind: "frame", len: body_len, expected: format!("at least {FRAME_HEADER_LEN}") });
        }
        if kind == KIND_ANSWER && body_len != ANSWER_LEN {
            return Err(ProtocolError::BadLength { kind: "answer", len: body_len, expected: ANSWER_LEN.to_string() });
        }
        if kind == KIND_END && body_len < 1 {
            return Err(ProtocolError::BadLength { kind: "end", len: body_len, expected: "at least 1".into() });
        }
        if b.len() < ENVELOPE_LEN + body_len {
            return Ok(None);
        }
        let body = &b[ENVELOPE_LEN..ENVELOPE_LEN + body_len];
        let message = match kind {
            KIND_FRAME => {
                let header = parse_frame_header(body)?;
                Message::Frame(Frame { header, pixels: body[FRAME_HEADER_LEN..].to_vec() })
            }
            KIND_ANSWER => Message::Answer(Answer {
                sequence: u64_at(body, 0),
                last_mavlink_sequence: seq_from_wire(u16_at(body, 8)),
                detected: u16_at(body, 10) & 1 != 0,
                last: u16_at(body, 10) & 2 != 0,
                processing_us: u32_at(body, 12),
            }),
            _ => Message::End(End {
                reason: if body[0] == 0 { EndReason::Finished } else { EndReason::Failed },
                message: String::from_utf8_lossy(&body[1..]).into_owned(),
            }),
        };
        self.start += ENVELOPE_LEN + body_len;
        if self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start > (1 << 20) {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        Ok(Some(message))
    }

    /// Call at the end of the stream: an unfinished message is an error.
    pub fn finish(&self) -> Result<(), ProtocolError> {
        match self.buffered() {
            0 => Ok(()),
            have => Err(ProtocolError::Truncated { have, need: have + self.wanted() }),
        }
    }
}

fn parse_frame_header(b: &[u8]) -> Result<FrameHeader, ProtocolError> {
    let pixel_format = PixelFormat::from_code(b[18])
        .ok_or_else(|| ProtocolError::BadFrameHeader(format!("pixel format {}: expected 0 (none), 1 (mono8) or 2 (bgr8)", b[18])))?;
    Ok(FrameHeader {
        sequence: u64_at(b, 0),
        capture_time_us: u64_at(b, 8),
        mavlink_barrier: seq_from_wire(u16_at(b, 16)),
        pixel_format,
        width: u32_at(b, 20),
        height: u32_at(b, 24),
        stride: u32_at(b, 28),
        dropped_frames: u32_at(b, 32),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(format: PixelFormat, w: u32, h: u32, pad: u32) -> Frame {
        let stride = if format == PixelFormat::None { 0 } else { w * format.channels() + pad };
        let header = FrameHeader {
            sequence: 42,
            capture_time_us: 1_234_567,
            mavlink_barrier: Some(200),
            pixel_format: format,
            width: w,
            height: h,
            stride,
            dropped_frames: 3,
        };
        let pixels = (0..stride as usize * h as usize).map(|i| (i * 7 % 251) as u8).collect();
        Frame { header, pixels }
    }

    #[test]
    fn round_trip_every_format_in_pieces() {
        for f in [frame(PixelFormat::Mono8, 64, 48, 0), frame(PixelFormat::Bgr8, 33, 7, 5), frame(PixelFormat::None, 0, 0, 0)] {
            let mut bytes = Vec::new();
            encode_frame(&f.header, &f.pixels, &mut bytes).unwrap();
            encode_answer(&Answer { sequence: 42, last_mavlink_sequence: None, detected: true, last: false, processing_us: 9 }, &mut bytes);
            let mut d = Decoder::new();
            let mut got = Vec::new();
            for chunk in bytes.chunks(13) {
                d.push(chunk);
                while let Some(m) = d.next().unwrap() {
                    got.push(m);
                }
            }
            d.finish().unwrap();
            assert_eq!(got[0], Message::Frame(f.clone()));
            assert!(matches!(got[1], Message::Answer(Answer { sequence: 42, detected: true, last_mavlink_sequence: None, .. })));
        }
    }

    /// Bytes appended in place (as `stream_io` reads them) decode as pushed ones do,
    /// never past the frame's pixels, and the frame keeps the vector they went into.
    #[test]
    fn bytes_appended_in_place_decode_the_same() {
        let (a, b) = (frame(PixelFormat::Mono8, 64, 48, 0), frame(PixelFormat::Bgr8, 33, 7, 5));
        let mut bytes = Vec::new();
        encode_frame(&a.header, &a.pixels, &mut bytes).unwrap();
        encode_end(&End { reason: EndReason::Finished, message: "bye".into() }, &mut bytes);
        encode_frame(&b.header, &b.pixels, &mut bytes).unwrap();
        for read_size in [1, 7, 100, 5000] {
            let mut d = Decoder::new();
            let (mut got, mut fed, mut pointers) = (Vec::new(), 0, Vec::new());
            while fed < bytes.len() {
                let (target, most) = d.append_target(read_size);
                assert!(most >= 1);
                let n = most.min(bytes.len() - fed);
                target.extend_from_slice(&bytes[fed..fed + n]);
                pointers.push(target.as_ptr());
                fed += n;
                while let Some(m) = d.next().unwrap() {
                    got.push(m);
                }
            }
            d.finish().unwrap();
            assert_eq!(got.len(), 3, "read size {read_size}");
            assert_eq!(got[0], Message::Frame(a.clone()));
            assert!(matches!(&got[1], Message::End(End { reason: EndReason::Finished, message }) if message == "bye"));
            assert_eq!(got[2], Message::Frame(b.clone()));
            // The first frame's pixels were filled in place: its vector is one a read went into.
            let Message::Frame(first) = &got[0] else { unreachable!() };
            assert!(read_size == 5000 || pointers.contains(&first.pixels.as_ptr()), "read size {read_size}: the pixels were copied");
        }
    }

    #[test]
    fn refuses_what_breaks_the_rules() {
        let good = frame(PixelFormat::Mono8, 16, 16, 0);
        let mut bytes = Vec::new();
        encode_frame(&good.header, &good.pixels, &mut bytes).unwrap();

        let mut bad = bytes.clone();
        bad[0] = b'X';
        let mut d = Decoder::new();
        d.push(&bad);
        assert!(matches!(d.next(), Err(ProtocolError::BadMagic(_))));

        let mut bad = bytes.clone();
        bad[4] = 9;
        let mut d = Decoder::new();
        d.push(&bad);
        assert_eq!(d.next(), Err(ProtocolError::WrongVersion { found: 9 }));

        let mut bad = bytes.clone();
        bad[8..12].copy_from_slice(&(u32::MAX).to_le_bytes());
        let mut d = Decoder::new();
        d.push(&bad);
        assert!(matches!(d.next(), Err(ProtocolError::Oversized { .. })));

        // Header says 16x17 but the body holds 16x16.
        let mut bad = bytes.clone();
        bad[ENVELOPE_LEN + 24..ENVELOPE_LEN + 28].copy_from_slice(&17u32.to_le_bytes());
        let mut d = Decoder::new();
        d.push(&bad);
        assert!(matches!(d.next(), Err(ProtocolError::BadLength { .. })));

        let mut bad = bytes.clone();
        bad[ENVELOPE_LEN + 18] = 7;
        let mut d = Decoder::new();
        d.push(&bad);
        assert!(matches!(d.next(), Err(ProtocolError::BadFrameHeader(_))));

        // Truncated: the end of the stream inside a frame.
        let mut d = Decoder::new();
        d.push(&bytes[..bytes.len() - 3]);
        assert_eq!(d.next(), Ok(None));
        assert!(matches!(d.finish(), Err(ProtocolError::Truncated { .. })));
    }
}
