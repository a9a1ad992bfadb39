//! `agent-camera`: the agent's OpenCV camera, a process of its own.
//!
//!     agent-camera URI
//!
//! Opens URI with OpenCV's videoio (`v4l2:///dev/videoN`, `gst:PIPELINE`, a network
//! stream or a video file) and writes its frames to standard output in the frame stream
//! (`schemas/frame-stream.md`): mono8, no MAVLink barrier, capture times from the file's
//! position or, for a live camera, from when each frame came. It ends with END: reason
//! 0 at the end of the video, 1 with the reason when the camera will not open or gives
//! a frame it cannot convert. The agent starts it for such a URI (it is installed
//! beside the agent) and reads nothing else from it; it does not answer frames.
//!
//! It is a process of its own so that the agent does not link OpenCV's videoio (and
//! GStreamer, FFmpeg and the rest behind it), which cost every start of the agent about
//! 130 ms of CPU (the README's "Performance"). URIs are checked by the agent before it
//! starts this.
//!
//! Exit status: 0 the video ended, 1 the standard output closed (the agent is gone),
//! 2 usage, 5 the camera would not open or broke.

use std::io::Write;
use std::process::ExitCode;

use opencv::prelude::*;
use opencv::videoio;
use vision_contract::stream::{self, End, EndReason, FrameHeader, PixelFormat};

fn main() -> ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [uri] = args.as_slice() else {
        eprintln!("usage: agent-camera URI (v4l2:///dev/videoN, gst:PIPELINE, a network stream or a video file); the agent starts it");
        return ExitCode::from(2);
    };
    let mut out = std::io::stdout().lock();
    let mut bytes = Vec::new();
    let (reason, message) = match stream_frames(uri, &mut out, &mut bytes) {
        Ok(()) => (EndReason::Finished, "end of video".to_string()),
        Err(Failure::Camera(why)) => (EndReason::Failed, why),
        Err(Failure::Output) => return ExitCode::from(1),
    };
    bytes.clear();
    stream::encode_end(&End { reason, message }, &mut bytes);
    if out.write_all(&bytes).and_then(|()| out.flush()).is_err() {
        return ExitCode::from(1);
    }
    ExitCode::from(if reason == EndReason::Finished { 0 } else { 5 })
}

enum Failure {
    /// The camera would not open or gave a frame that cannot be sent; said in END.
    Camera(String),
    /// Standard output is gone: nobody reads the frames.
    Output,
}

fn open(uri: &str) -> opencv::Result<videoio::VideoCapture> {
    if let Some(dev) = uri.strip_prefix("v4l2://") {
        // The agent let only /dev/videoN through.
        let index = dev.trim_start_matches("/dev/video").parse::<i32>().unwrap_or(0);
        videoio::VideoCapture::new(index, videoio::CAP_V4L2)
    } else if let Some(pipeline) = uri.strip_prefix("gst:") {
        videoio::VideoCapture::from_file(pipeline, videoio::CAP_GSTREAMER)
    } else {
        videoio::VideoCapture::from_file(uri, videoio::CAP_ANY)
    }
}

/// Every frame of the camera to `out` until the video ends.
fn stream_frames(uri: &str, out: &mut impl Write, bytes: &mut Vec<u8>) -> Result<(), Failure> {
    let camera = |e: String| Failure::Camera(e);
    let mut cap = match open(uri) {
        Ok(c) if c.is_opened().unwrap_or(false) => c,
        Ok(_) => return Err(camera(format!("{uri}: OpenCV could not open this camera"))),
        Err(e) => return Err(camera(format!("{uri}: {e}"))),
    };
    let started = std::time::Instant::now();
    let mut frame = opencv::core::Mat::default();
    let mut grey = opencv::core::Mat::default();
    for sequence in 0u64.. {
        match cap.read(&mut frame) {
            Ok(true) if !frame.empty() => {}
            // A file's end, or a camera that stops giving frames: the end of the video.
            _ => return Ok(()),
        }
        // A file says where it is; a live camera's time is when the frame came.
        let pos_ms = cap.get(videoio::CAP_PROP_POS_MSEC).unwrap_or(0.0);
        let capture_time_us = if pos_ms > 0.0 { (pos_ms * 1000.0) as u64 } else { started.elapsed().as_micros() as u64 };
        let converted = match frame.channels() {
            3 => opencv::imgproc::cvt_color(&frame, &mut grey, opencv::imgproc::COLOR_BGR2GRAY, 0).map(|_| &grey),
            _ => Ok(&frame),
        };
        let mono = converted.and_then(|m| m.data_bytes().map(|b| (b, m.cols() as u32, m.rows() as u32))).map_err(|e| camera(e.to_string()))?;
        let (pixels, width, height) = mono;
        let header = FrameHeader { sequence, capture_time_us, mavlink_barrier: None, pixel_format: PixelFormat::Mono8, width, height, stride: width, dropped_frames: 0 };
        bytes.clear();
        stream::encode_frame(&header, pixels, bytes).map_err(|e| camera(format!("{uri}: a frame of {width}x{height} with {} bytes: {e}", pixels.len())))?;
        out.write_all(bytes).and_then(|()| out.flush()).map_err(|_| Failure::Output)?;
    }
    Ok(())
}
