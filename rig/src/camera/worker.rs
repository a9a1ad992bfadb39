//! The camera on a thread of its own: an exposure is handed over the moment it ends,
//! and its frame is taken when the frame is delivered (`latency_s` later in simulated
//! time), so rendering, the tags' truth and the JPEG for the record run while the
//! flight loop steps the vehicle. The renderer is built on the thread too, while the
//! agent starts.
//!
//! Frames come back in the order their exposures went in, and the renderer's noise is
//! drawn in that order, so a run renders the same frames however the threads are
//! scheduled; taking a frame that is not ready waits for it.

use std::sync::mpsc as std_mpsc;
use std::thread::JoinHandle;

use nalgebra::Vector2;
use tokio::sync::{mpsc, oneshot};
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

use super::capture::{Exposure, blur_reference};
use super::render::{RenderSettings, Renderer};
use crate::error::{Error, Result};

/// What the flight loop asks for an exposure.
pub struct FrameJob {
    pub exposure: Exposure,
    /// Encode the frame as JPEG too (the frames that go into the record as images).
    pub with_jpeg: bool,
}

/// A rendered exposure.
pub struct RenderedFrame {
    pub exposure: Exposure,
    /// The image, row-major, `width * channels` bytes a row.
    pub pixels: Vec<u8>,
    /// The tags whose four corners are all in the image.
    pub tags_in_view: Vec<u32>,
    pub blur_px: Vector2<f64>,
    pub jpeg: Option<Vec<u8>>,
}

/// The camera thread and its two queues.
pub struct CameraWorker {
    jobs: Option<std_mpsc::Sender<FrameJob>>,
    frames: mpsc::UnboundedReceiver<Result<RenderedFrame>>,
    /// Whether the renderer could be built (taken by `ready`).
    built: Option<oneshot::Receiver<Result<()>>>,
    thread: Option<JoinHandle<()>>,
    /// Jobs handed over and not yet taken.
    outstanding: usize,
}

impl CameraWorker {
    /// Starts the thread, which builds the renderer; `ready` says whether it could.
    pub fn start(
        camera: &CameraModel,
        layout: &PadLayout,
        settings: RenderSettings,
    ) -> Result<Self> {
        let (jobs_tx, jobs_rx) = std_mpsc::channel::<FrameJob>();
        let (frames_tx, frames_rx) = mpsc::unbounded_channel();
        let (built_tx, built_rx) = oneshot::channel();
        let (camera, layout) = (camera.clone(), layout.clone());
        let thread = std::thread::Builder::new()
            .name("camera".into())
            .spawn(move || {
                // One thread for OpenCV's own loops as well: its pool would spin against
                // the vehicle and the agent on a small machine.
                let _ = opencv::core::set_num_threads(1);
                let mut renderer = match Renderer::new(&camera, &layout, settings) {
                    Ok(r) => {
                        let _ = built_tx.send(Ok(()));
                        r
                    }
                    Err(e) => {
                        let _ = built_tx.send(Err(e));
                        return;
                    }
                };
                while let Ok(job) = jobs_rx.recv() {
                    let frame = render_job(&mut renderer, &layout, job);
                    if frames_tx.send(frame).is_err() {
                        return;
                    }
                }
            })
            .map_err(|e| Error::Render(format!("cannot start the camera thread: {e}")))?;
        Ok(Self {
            jobs: Some(jobs_tx),
            frames: frames_rx,
            built: Some(built_rx),
            thread: Some(thread),
            outstanding: 0,
        })
    }

    /// Waits until the renderer is built (its textures, rays and noise).
    pub async fn ready(&mut self) -> Result<()> {
        match self.built.take() {
            Some(built) => built.await.unwrap_or_else(|_| {
                Err(Error::Render(
                    "the camera thread ended before its renderer was built".into(),
                ))
            }),
            None => Ok(()),
        }
    }

    /// Hands an exposure over.
    pub fn submit(&mut self, job: FrameJob) -> Result<()> {
        let jobs = self
            .jobs
            .as_ref()
            .ok_or_else(|| Error::Render("the camera thread is stopped".into()))?;
        jobs.send(job)
            .map_err(|_| Error::Render("the camera thread ended".into()))?;
        self.outstanding += 1;
        Ok(())
    }

    /// The oldest exposure's frame, waiting for it if it is still being rendered.
    pub async fn take(&mut self) -> Result<RenderedFrame> {
        if self.outstanding == 0 {
            return Err(Error::Render("no frame was asked for".into()));
        }
        self.outstanding -= 1;
        match self.frames.recv().await {
            Some(frame) => frame,
            None => Err(Error::Render("the camera thread ended".into())),
        }
    }
}

impl Drop for CameraWorker {
    /// Ends the thread and waits for it: at most the frame (or the renderer) it is
    /// building; frames not taken are dropped.
    fn drop(&mut self) {
        self.jobs = None;
        self.frames.close();
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn render_job(renderer: &mut Renderer, layout: &PadLayout, job: FrameJob) -> Result<RenderedFrame> {
    let exposure = job.exposure;
    let (reference_at_start, reference_at_end) = blur_reference(&exposure);
    let blur_px = renderer.motion_blur_px(
        &exposure.ned_from_camera_start,
        &exposure.ned_from_camera_end,
        &reference_at_start,
        &reference_at_end,
    );
    let tags_in_view = renderer
        .tags_in_view(layout, &exposure.ned_from_camera_mid, &exposure.pad_mid)
        .into_iter()
        .filter(|t| t.in_view)
        .map(|t| t.id)
        .collect();
    let frame = renderer.render(&exposure.ned_from_camera_mid, &exposure.pad_mid, blur_px)?;
    let jpeg = if job.with_jpeg {
        Some(super::render::jpeg(frame)?)
    } else {
        None
    };
    let pixels = {
        use opencv::prelude::*;
        frame
            .data_bytes()
            .map_err(|e| Error::Render(e.to_string()))?
            .to_vec()
    };
    Ok(RenderedFrame {
        exposure,
        pixels,
        tags_in_view,
        blur_px,
        jpeg,
    })
}
