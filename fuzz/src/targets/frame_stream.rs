//! The frame stream decoder (vision_contract::stream), in both directions: the agent
//! reads frames and the end from the rig, the rig reads answers and the end from the
//! agent. Streams are encoded with the project's encoder, then damaged at field
//! offsets or anywhere, then pushed in pieces of any size.
//!
//! Input: a flag byte (0: the stream is as encoded, undamaged), then operations, each
//! a piece of the stream.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use vision_contract::stream::{self, Answer, Decoder, End, EndReason, FrameHeader, Message, PixelFormat, ENVELOPE_LEN};

use super::{interesting_u64, mutate_bytes, ops, push_op, Target};

pub struct FrameStreamTarget;

fn frame_header(rng: &mut ChaCha8Rng) -> FrameHeader {
    let pixel_format = [PixelFormat::None, PixelFormat::Mono8, PixelFormat::Bgr8][rng.random_range(0..3)];
    let (width, height) = if pixel_format == PixelFormat::None { (0, 0) } else { (rng.random_range(1..24), rng.random_range(1..24)) };
    let row = width * pixel_format.channels();
    let stride = if pixel_format == PixelFormat::None { 0 } else { row + rng.random_range(0..4) };
    FrameHeader {
        sequence: interesting_u64(rng),
        capture_time_us: interesting_u64(rng),
        mavlink_barrier: rng.random_bool(0.8).then(|| rng.random()),
        pixel_format,
        width,
        height,
        stride,
        dropped_frames: rng.random(),
    }
}

fn end(rng: &mut ChaCha8Rng) -> End {
    let message = match rng.random_range(0..4) {
        0 => String::new(),
        1 => "agent: mission over".into(),
        2 => String::from_utf8_lossy(&(0..rng.random_range(0..64)).map(|_| rng.random::<u8>()).collect::<Vec<_>>()).into_owned(),
        _ => "x".repeat(rng.random_range(4000..4200)),
    };
    End { reason: if rng.random_bool(0.5) { EndReason::Finished } else { EndReason::Failed }, message }
}

/// Offsets of fields worth hitting: the envelope's kind, version, length, and the
/// frame header's format, sizes and stride.
const FIELD_OFFSETS: &[usize] = &[4, 5, 6, 8, 9, 10, 11, 12 + 16, 12 + 18, 12 + 20, 12 + 24, 12 + 28];

impl Target for FrameStreamTarget {
    fn generate(&mut self, rng: &mut ChaCha8Rng) -> Vec<u8> {
        let rig_to_agent = rng.random_bool(0.5);
        let mut stream = Vec::new();
        let mut starts = Vec::new();
        for _ in 0..rng.random_range(0..6) {
            starts.push(stream.len());
            if rig_to_agent {
                let header = frame_header(rng);
                let len = header.validate().unwrap_or(0);
                let pixels: Vec<u8> = (0..len).map(|_| rng.random()).collect();
                stream::encode_frame(&header, &pixels, &mut stream).expect("a header made valid");
            } else {
                let answer = Answer { sequence: interesting_u64(rng), last_mavlink_sequence: rng.random_bool(0.8).then(|| rng.random()), detected: rng.random(), last: rng.random(), processing_us: rng.random() };
                stream::encode_answer(&answer, &mut stream);
            }
        }
        if rng.random_bool(0.6) {
            starts.push(stream.len());
            stream::encode_end(&end(rng), &mut stream);
        }
        let pristine = rng.random_bool(0.25);
        if !pristine {
            for _ in 0..rng.random_range(1..4) {
                if !starts.is_empty() && rng.random_bool(0.6) {
                    let at = starts[rng.random_range(0..starts.len())] + FIELD_OFFSETS[rng.random_range(0..FIELD_OFFSETS.len())];
                    if at < stream.len() {
                        let value = if rng.random_bool(0.5) { rng.random() } else { interesting_u64(rng) as u8 };
                        stream[at] = value;
                        if at % 4 == 0 && at + 4 <= stream.len() && rng.random_bool(0.5) {
                            let v = interesting_u64(rng) as u32;
                            stream[at..at + 4].copy_from_slice(&v.to_le_bytes());
                        }
                    }
                } else {
                    mutate_bytes(rng, &mut stream, 1);
                }
            }
        }
        let mut input = vec![u8::from(!pristine)];
        let mut rest = &stream[..];
        while !rest.is_empty() {
            let cut = match rng.random_range(0..4) {
                0 => 1,
                1 => rest.len(),
                _ => rng.random_range(1..=rest.len()),
            };
            push_op(&mut input, 0, &rest[..cut]);
            rest = &rest[cut..];
        }
        input
    }

    fn run(&mut self, input: &[u8]) {
        let Some((&flag, input)) = input.split_first() else { return };
        let pristine = flag == 0;
        let mut decoder = Decoder::new();
        let mut pushed = Vec::new();
        let mut consumed = 0usize;
        let mut failed = None;
        'pieces: for (_, piece) in ops(input) {
            decoder.push(piece);
            pushed.extend_from_slice(piece);
            loop {
                let wanted = decoder.wanted();
                assert!(wanted >= 1, "wanted() is at least 1");
                match decoder.next() {
                    Ok(Some(message)) => {
                        let now = pushed.len() - decoder.buffered();
                        let raw = &pushed[consumed..now];
                        assert!(raw.len() >= ENVELOPE_LEN, "a message of {} bytes", raw.len());
                        check_reencodes(&message, raw, pristine);
                        consumed = now;
                    }
                    Ok(None) => break,
                    Err(e) => {
                        // After an error the stream is unusable: stop, as both peers do.
                        let _ = e.to_string();
                        failed = Some(e);
                        break 'pieces;
                    }
                }
            }
        }
        if failed.is_none() {
            let _ = decoder.finish();
        }
        assert!(!(pristine && failed.is_some()), "an undamaged stream failed to decode: {failed:?}");
        if pristine {
            assert_eq!(consumed, pushed.len(), "an undamaged stream left bytes over");
        }
    }
}

/// A decoded message encodes back to a message that decodes the same; an undamaged
/// one encodes back to its very bytes.
fn check_reencodes(message: &Message, raw: &[u8], pristine: bool) {
    let mut again = Vec::new();
    match message {
        Message::Frame(f) => stream::encode_frame(&f.header, &f.pixels, &mut again).expect("a decoded frame encodes"),
        Message::Answer(a) => stream::encode_answer(a, &mut again),
        Message::End(e) => {
            if e.message.len() > 4096 {
                return;
            }
            stream::encode_end(e, &mut again)
        }
    }
    let mut decoder = Decoder::new();
    decoder.push(&again);
    let back = decoder.next().expect("a re-encoded message decodes").expect("whole");
    assert_eq!(&back, message, "decode(encode(m)) != m");
    if pristine {
        assert_eq!(again, raw, "an undamaged message did not encode back to its bytes");
    }
}
