//! Frames out: what the camera thread rendered, as the agent gets it.

use crate::error::{Error, Result};

/// The image of a frame a camera fault changed, as JPEG (the record's images show
/// what the agent got).
pub(super) fn jpeg_of(pixels: &[u8], height: u32, channels: u32) -> Result<Vec<u8>> {
    use opencv::core::{Mat, MatTraitConst};
    let cv = |e: opencv::Error| Error::Render(e.to_string());
    let flat = Mat::from_slice(pixels).map_err(cv)?;
    let image = flat.reshape(channels as i32, height as i32).map_err(cv)?.try_clone().map_err(cv)?;
    crate::camera::render::jpeg(&image)
}
