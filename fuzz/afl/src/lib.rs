//! The AFL++ harnesses' bodies, also run as plain functions by `rig-fuzz`'s inputs:
//! the same input format as `rig-fuzz` (a flag byte, then pieces `[kind][u16 len][bytes]`).

use std::path::Path;

use vision_contract::stream::Decoder;

/// The pieces of an input, read leniently (a cut piece takes what is left).
fn pieces(mut input: &[u8]) -> impl Iterator<Item = &[u8]> {
    std::iter::from_fn(move || {
        let (_, rest) = input.split_first()?;
        let len = match rest {
            [a, b, ..] => u16::from_le_bytes([*a, *b]) as usize,
            _ => rest.len(),
        };
        let rest = rest.get(2..).unwrap_or(&[]);
        let (piece, tail) = rest.split_at(len.min(rest.len()));
        input = tail;
        Some(piece)
    })
}

/// The frame stream decoder fed the input's pieces, as both peers feed it.
pub fn frame_stream(input: &[u8]) {
    let Some((_, input)) = input.split_first() else { return };
    let mut decoder = Decoder::new();
    for piece in pieces(input) {
        decoder.push(piece);
        loop {
            assert!(decoder.wanted() >= 1);
            match decoder.next() {
                Ok(Some(_)) => {}
                Ok(None) => break,
                Err(_) => return,
            }
        }
    }
    let _ = decoder.finish();
}

/// A pad layout as `PadLayout::load` reads it (the first byte is rig-fuzz's fixture index).
pub fn pad(input: &[u8]) {
    let Some((_, text)) = input.split_first() else { return };
    let Ok(text) = std::str::from_utf8(text) else { return };
    if let Ok(layout) = toml::from_str::<vision_contract::pad::PadLayout>(text) {
        if layout.validate(Path::new("case.toml")).is_ok() {
            let _ = layout.tags().count();
        }
    }
}

/// A camera model as `CameraModel::load` reads it, and a projection through it.
pub fn camera(input: &[u8]) {
    let Some((_, text)) = input.split_first() else { return };
    let Ok(text) = std::str::from_utf8(text) else { return };
    if let Ok(model) = toml::from_str::<vision_contract::camera::CameraModel>(text) {
        if model.validate(Path::new("case.toml")).is_ok() {
            let (x, y) = model.distort(0.1, -0.2);
            let _ = model.undistort(x, y);
            let _ = model.project(&nalgebra::Vector3::new(0.1, 0.2, 2.0));
        }
    }
}
