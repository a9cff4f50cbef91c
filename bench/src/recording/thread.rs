//! A [`SessionRecorder`] on a thread of its own, fed batches of frames.
//!
//! The lockstep loop (plant, diag node, scorer) and the recording (JSON of every frame, MCAP
//! framing, zstd, CRC, write) cost about the same per simulated hour, so running them on two
//! threads halves the wall time of `bench run` on a machine with two cores or more. The loop
//! only copies each frame (16 bytes and its time) into a batch; a full batch goes to the
//! recording thread over a bounded channel, and the emptied batches come back for reuse, so
//! memory stays bounded (at most [`BATCHES_IN_FLIGHT`] batches of [`BATCH_FRAMES`] frames)
//! whatever the session's length. The file is the same, byte for byte, as the one an inline
//! [`SessionRecorder`] writes from the same frames (a test below checks it).
//!
//! Errors: the first error of the recording thread ends it (after it finalized what it had
//! written, as [`SessionRecorder::finish`] does); the next [`RecorderThread::record`] or
//! [`RecorderThread::finish`] returns it.

use std::path::PathBuf;
use std::sync::mpsc::{Receiver, SyncSender, TryRecvError};
use std::thread::JoinHandle;

use tankbench_dbc::CanFrame;

use super::{RecordError, RecordStats, SessionRecorder};

/// Frames per batch handed to the recording thread (about 20 simulated s of the bundled
/// bus): large enough that the channel costs nothing per frame, small enough to stay in cache.
pub const BATCH_FRAMES: usize = 1024;
/// Batches queued to the recording thread at most; the loop waits when it is that far ahead.
pub const BATCHES_IN_FLIGHT: usize = 8;

type Batch = Vec<(u64, CanFrame)>;

/// A recorder running on its own thread (see the module docs).
pub struct RecorderThread {
    path: PathBuf,
    batch: Batch,
    to_thread: Option<SyncSender<Batch>>,
    /// Emptied batches coming back for reuse.
    returned: Receiver<Batch>,
    handle: Option<JoinHandle<Result<RecordStats, RecordError>>>,
}

impl RecorderThread {
    /// Moves `recorder` to a new thread. When no thread can be started, the recorder comes
    /// back with the error, untouched, so that the caller can record inline instead (nothing
    /// recorded is lost, and the file still gets its footer).
    pub fn spawn(
        recorder: SessionRecorder,
    ) -> Result<RecorderThread, (std::io::Error, Box<SessionRecorder>)> {
        Self::spawn_with(std::thread::Builder::new(), recorder)
    }

    fn spawn_with(
        builder: std::thread::Builder,
        recorder: SessionRecorder,
    ) -> Result<RecorderThread, (std::io::Error, Box<SessionRecorder>)> {
        let path = recorder.path().to_owned();
        let (to_thread, from_loop) = std::sync::mpsc::sync_channel::<Batch>(BATCHES_IN_FLIGHT);
        let (give_back, returned) = std::sync::mpsc::sync_channel::<Batch>(BATCHES_IN_FLIGHT + 2);
        // The recorder goes over once the thread runs: a failed spawn drops only the closure,
        // and the recorder is still ours to hand back.
        let (hand_over, take_over) = std::sync::mpsc::sync_channel::<Box<SessionRecorder>>(1);
        let thread_path = path.clone();
        let spawned = builder.name("recorder".into()).spawn(move || {
            let recorder = take_over.recv().map_err(|_| RecordError::Write {
                path: thread_path,
                source: super::McapWriteError::Finished,
            })?;
            record_batches(*recorder, &from_loop, &give_back)
        });
        let handle = match spawned {
            Ok(h) => h,
            Err(e) => return Err((e, Box::new(recorder))),
        };
        // The thread is alive and waiting on this channel of capacity 1: the send cannot fail.
        if let Err(back) = hand_over.send(Box::new(recorder)) {
            return Err((
                std::io::Error::other("the recorder thread ended before it started"),
                back.0,
            ));
        }
        Ok(RecorderThread {
            path,
            batch: Vec::with_capacity(BATCH_FRAMES),
            to_thread: Some(to_thread),
            returned,
            handle: Some(handle),
        })
    }

    /// Queues one frame that crossed the bus at `t_ns` (as [`SessionRecorder::record`]).
    #[inline]
    pub fn record(&mut self, t_ns: u64, frame: &CanFrame) -> Result<(), RecordError> {
        self.batch.push((t_ns, *frame));
        if self.batch.len() >= BATCH_FRAMES {
            self.send()?;
        }
        Ok(())
    }

    fn send(&mut self) -> Result<(), RecordError> {
        let next = match self.returned.try_recv() {
            Ok(b) => b,
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => {
                Vec::with_capacity(BATCH_FRAMES)
            }
        };
        let full = std::mem::replace(&mut self.batch, next);
        let Some(tx) = &self.to_thread else {
            return Err(self.gone());
        };
        if tx.send(full).is_err() {
            // The thread stopped on an error: report it.
            self.to_thread = None;
            return Err(self.join().err().unwrap_or_else(|| self.gone()));
        }
        Ok(())
    }

    fn gone(&self) -> RecordError {
        RecordError::Write {
            path: self.path.clone(),
            source: super::McapWriteError::Finished,
        }
    }

    fn join(&mut self) -> Result<RecordStats, RecordError> {
        match self.handle.take() {
            Some(h) => match h.join() {
                Ok(r) => r,
                Err(panic) => std::panic::resume_unwind(panic),
            },
            None => Err(self.gone()),
        }
    }

    /// Hands over the last frames, waits for the thread to write them, the summary section and
    /// the footer, and returns what was recorded (as [`SessionRecorder::finish`]).
    pub fn finish(mut self) -> Result<RecordStats, RecordError> {
        // Dropping the sender closes the channel: the thread then finishes the file.
        if let Some(tx) = self.to_thread.take()
            && !self.batch.is_empty()
        {
            // A failed send means the thread already stopped on an error: `join` returns it.
            let _ = tx.send(std::mem::take(&mut self.batch));
        }
        self.join()
    }
}

/// The recording thread: every batch through the recorder, then the file finalized (also
/// after an error, so what was written stays readable); the first error wins.
fn record_batches(
    mut recorder: SessionRecorder,
    from_loop: &Receiver<Batch>,
    give_back: &SyncSender<Batch>,
) -> Result<RecordStats, RecordError> {
    let mut failed = None;
    'batches: for mut batch in from_loop {
        for (t_ns, frame) in &batch {
            if let Err(e) = recorder.record(*t_ns, frame) {
                failed = Some(e);
                break 'batches;
            }
        }
        batch.clear();
        // The loop may have enough batches already: then this one is dropped.
        let _ = give_back.try_send(batch);
    }
    let finished = recorder.finish();
    match failed {
        Some(e) => Err(e),
        None => finished,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::recording::{RecorderOptions, RecordingMode};

    fn frames(n: usize) -> Vec<(u64, CanFrame)> {
        (0..n)
            .map(|i| {
                let mut data = [0u8; 8];
                data[..4].copy_from_slice(&(i as u32).to_le_bytes());
                // Known IDs of tank.dbc (PlantLevels, PumpCmd) and one unknown ID.
                let id = [0x100, 0x200, 0x7ff][i % 3];
                (i as u64 * 1_000_000, CanFrame::new(id, &data))
            })
            .collect()
    }

    fn options() -> RecorderOptions {
        let mut o = RecorderOptions::new(
            RecordingMode::Lockstep,
            "lockstep",
            tankbench_dbc::generic::Database::bundled(),
        );
        o.chunk_size = 16 * 1024;
        o
    }

    #[test]
    fn the_recorder_thread_writes_the_same_bytes_and_stats_as_an_inline_recorder() {
        let dir = std::env::temp_dir();
        let tag = std::process::id();
        let frames = frames(BATCH_FRAMES * 3 + 17);
        let inline_path = dir.join(format!("tankbench-thread-{tag}-inline.mcap"));
        let mut inline = SessionRecorder::create(&inline_path, options()).unwrap();
        for (t, f) in &frames {
            inline.record(*t, f).unwrap();
        }
        let inline_stats = inline.finish().unwrap();
        let thread_path = dir.join(format!("tankbench-thread-{tag}-thread.mcap"));
        let mut threaded =
            RecorderThread::spawn(SessionRecorder::create(&thread_path, options()).unwrap())
                .map_err(|(e, _)| e)
                .unwrap();
        for (t, f) in &frames {
            threaded.record(*t, f).unwrap();
        }
        let thread_stats = threaded.finish().unwrap();
        assert_eq!(thread_stats, inline_stats);
        assert_eq!(thread_stats.raw_frames, frames.len() as u64);
        assert_eq!(thread_stats.unknown_id, frames.len().div_ceil(3) as u64 - 1);
        assert_eq!(
            std::fs::read(&thread_path).unwrap(),
            std::fs::read(&inline_path).unwrap()
        );
        let _ = std::fs::remove_file(&inline_path);
        let _ = std::fs::remove_file(&thread_path);
    }

    #[test]
    fn a_write_error_on_the_recorder_thread_reaches_the_loop() {
        // /dev/full accepts the header into the buffer and fails on the first flush.
        let full = std::path::Path::new("/dev/full");
        let mut threaded = RecorderThread::spawn(SessionRecorder::create(full, options()).unwrap())
            .map_err(|(e, _)| e)
            .unwrap();
        let mut err = None;
        for (t, f) in frames(BATCH_FRAMES * 40) {
            if let Err(e) = threaded.record(t, &f) {
                err = Some(e);
                break;
            }
        }
        let err = match err {
            Some(e) => e,
            None => threaded.finish().unwrap_err(),
        };
        let text = err.to_string();
        assert!(text.contains("/dev/full"), "{text}");
    }

    /// A thread that cannot start (here: a stack larger than the address space) hands the
    /// recorder back untouched: recorded inline, the file is whole (header to footer).
    #[test]
    fn a_recorder_thread_that_cannot_start_hands_the_recorder_back_whole() {
        let path = std::env::temp_dir().join(format!(
            "tankbench-thread-{}-nospawn.mcap",
            std::process::id()
        ));
        let rec = SessionRecorder::create(&path, options()).unwrap();
        let huge = std::thread::Builder::new().stack_size(1 << 47);
        let Err((e, mut rec)) = RecorderThread::spawn_with(huge, rec) else {
            panic!("a 128 TiB stack started");
        };
        assert!(!e.to_string().is_empty());
        let frames = frames(100);
        for (t, f) in &frames {
            rec.record(*t, f).unwrap();
        }
        let stats = rec.finish().unwrap();
        assert_eq!(stats.raw_frames, 100);
        let bytes = std::fs::read(&path).unwrap();
        assert!(bytes.starts_with(b"\x89MCAP0\r\n") && bytes.ends_with(b"\x89MCAP0\r\n"));
        let _ = std::fs::remove_file(&path);
    }
}
