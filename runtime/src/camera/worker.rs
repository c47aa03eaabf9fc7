//! The one camera thread: pulls frames from any [`Camera`] as they come and runs a stage on
//! each (the CNN for `blimp sim` and `blimp fly`, nothing for `blimp record`), so a slow
//! source or a slow network never delays the control loop or the motion-capture endpoint.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{Receiver, TryRecvError, sync_channel};
use std::thread::JoinHandle;

use anyhow::Context;

use super::{Camera, Frame, GlitchStats};

/// What the worker sends.
#[derive(Debug)]
pub enum WorkerMsg<T> {
    /// A frame through the stage, with the source's glitch statistics so far.
    Frame {
        /// The stage's output for the frame.
        item: T,
        /// Glitches the source detected so far.
        glitches: GlitchStats,
    },
    /// The source ended: `None` when it ran out of frames (or was stopped), the error otherwise.
    Ended(Option<String>),
}

/// The camera thread and the channel of its results (bounded: when the consumer is late, the
/// worker waits instead of piling frames up).
pub struct CameraWorker<T> {
    results: Receiver<WorkerMsg<T>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<GlitchStats>>,
    // The `Ended` message was delivered.
    ended: bool,
}

impl<T: Send + 'static> CameraWorker<T> {
    /// Starts the thread: frames from `camera` (at most `max_frames`, `None`: until the source
    /// ends), each through `stage`; at most `capacity` results wait in the channel.
    pub fn start(
        mut camera: Box<dyn Camera>,
        mut stage: impl FnMut(Frame) -> T + Send + 'static,
        max_frames: Option<u64>,
        capacity: usize,
    ) -> anyhow::Result<Self> {
        let (tx, results) = sync_channel(capacity.max(1));
        let stop = Arc::new(AtomicBool::new(false));
        let stopped = stop.clone();
        let thread = std::thread::Builder::new()
            .name("camera".into())
            .spawn(move || {
                let mut n = 0u64;
                let ended = loop {
                    if stopped.load(Ordering::Relaxed) || max_frames.is_some_and(|m| n >= m) {
                        break None;
                    }
                    let frame = match camera.next_frame() {
                        Ok(Some(f)) => f,
                        Ok(None) => break None,
                        Err(e) => break Some(format!("{e:#}")),
                    };
                    n += 1;
                    let item = stage(frame);
                    let msg = WorkerMsg::Frame {
                        item,
                        glitches: camera.glitch_stats(),
                    };
                    if tx.send(msg).is_err() {
                        return camera.glitch_stats();
                    }
                };
                let _ = tx.send(WorkerMsg::Ended(ended));
                camera.glitch_stats()
            })
            .context("starting the camera thread")?;
        Ok(Self {
            results,
            stop,
            thread: Some(thread),
            ended: false,
        })
    }

    /// The next result if one is ready; `None` when none is, and after [`WorkerMsg::Ended`]
    /// (which comes exactly once, also when the thread died without sending it).
    pub fn try_recv(&mut self) -> Option<WorkerMsg<T>> {
        match self.results.try_recv() {
            Ok(m) => Some(self.seen(m)),
            Err(TryRecvError::Empty) => None,
            Err(TryRecvError::Disconnected) => self.died(),
        }
    }

    /// The next result, waiting for it; `None` after [`WorkerMsg::Ended`].
    pub fn recv(&mut self) -> Option<WorkerMsg<T>> {
        match self.results.recv() {
            Ok(m) => Some(self.seen(m)),
            Err(_) => self.died(),
        }
    }

    fn seen(&mut self, m: WorkerMsg<T>) -> WorkerMsg<T> {
        self.ended |= matches!(m, WorkerMsg::Ended(_));
        m
    }

    fn died(&mut self) -> Option<WorkerMsg<T>> {
        (!std::mem::replace(&mut self.ended, true))
            .then(|| WorkerMsg::Ended(Some("the camera thread stopped unexpectedly".into())))
    }

    /// Asks the thread to stop after the frame it is on.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    /// Stops the thread and returns the source's glitch statistics, if it has ended. A thread
    /// blocked in a camera read (a live device that stopped delivering) is left to end with
    /// its next frame or at exit rather than hang the caller.
    pub fn finish(mut self) -> Option<GlitchStats> {
        self.request_stop();
        let thread = self.thread.take()?;
        // Unblock a thread waiting for room in the channel.
        while self.results.try_recv().is_ok() {}
        for _ in 0..50 {
            if thread.is_finished() {
                return thread.join().ok();
            }
            while self.results.try_recv().is_ok() {}
            std::thread::sleep(std::time::Duration::from_millis(2));
        }
        None
    }
}

impl<T> Drop for CameraWorker<T> {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}
