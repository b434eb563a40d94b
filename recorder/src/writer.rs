//! The writer thread: what the bounded queue hands it goes into the recording, a chunk closed
//! every `flush_every`; a write failure ends it after closing the file.

use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use tracing::{error, info};
use urs_bus::Counters;
use urs_recording::{Dropped, RecordingError, RecordingSummary, SplitWriter};

use crate::counters;

/// One received sample, as queued for the writer thread.
pub struct Sample {
    /// The key it arrived on.
    pub key: String,
    /// Its payload.
    pub payload: Vec<u8>,
    /// Receive time, ns.
    pub log_time_ns: u64,
    /// Sender time, ns.
    pub publish_time_ns: u64,
}

/// The recorder's writer: a thread writing what the bounded queue hands it, closing a chunk
/// every `flush_every`; `try_send` on the queue never waits (what [`crate::run`] does with every
/// sample; public for the throughput bench). The thread ends when the sender is dropped, or at
/// the first write failure (after closing the file).
pub fn start_writer(
    writer: SplitWriter,
    queue: usize,
    counters: Counters,
    flush_every: Duration,
) -> (
    SyncSender<Sample>,
    JoinHandle<Result<RecordingSummary, RecordingError>>,
    tokio::sync::oneshot::Receiver<()>,
) {
    let (tx, rx) = sync_channel::<Sample>(queue.max(1));
    let (ended_tx, ended) = tokio::sync::oneshot::channel();
    let handle = writer_thread(writer, rx, counters, flush_every, ended_tx);
    (tx, handle, ended)
}

pub(crate) fn dropped_of(counters: &Counters) -> Dropped {
    Dropped {
        queue_full: counters.get(counters::DROPPED_QUEUE_FULL),
        oversized: counters.get(counters::DROPPED_OVERSIZED),
        write_error: counters.get(counters::DROPPED_WRITE_ERROR),
    }
}

pub(crate) fn drop_count(counters: &Counters, why: &'static str) {
    counters.incr(why);
    counters.incr(counters::DROPPED);
}

fn writer_thread(
    mut writer: SplitWriter,
    rx: Receiver<Sample>,
    counters: Counters,
    flush_every: Duration,
    ended: tokio::sync::oneshot::Sender<()>,
) -> JoinHandle<Result<RecordingSummary, RecordingError>> {
    std::thread::spawn(move || {
        let result = write_all(&mut writer, &rx, &counters, flush_every);
        // Whatever still waits is lost: counted before the file is closed.
        if result.is_err() {
            drop(rx);
        }
        writer.set_dropped(dropped_of(&counters));
        let finished = writer.finish();
        let _ = ended.send(());
        match (result, finished) {
            (Ok(()), finished) => finished,
            (Err(e), Ok(summary)) => {
                error!(file = %summary.files.last().map_or(String::new(), |f| f.display().to_string()), "recording stopped: {e}; the file is closed");
                Err(e)
            }
            (Err(e), Err(close)) => {
                error!("recording stopped: {e}; closing the file failed too: {close} (`urs record --recover` saves what it holds)");
                Err(e)
            }
        }
    })
}

fn write_all(
    writer: &mut SplitWriter,
    rx: &Receiver<Sample>,
    counters: &Counters,
    flush_every: Duration,
) -> Result<(), RecordingError> {
    let mut last_flush = Instant::now();
    loop {
        let wait = flush_every.saturating_sub(last_flush.elapsed());
        match rx.recv_timeout(wait) {
            Ok(s) => {
                let part = writer.part();
                let written = writer.write(&s.key, &s.payload, s.log_time_ns, s.publish_time_ns);
                if writer.part() != part {
                    info!(file = %writer.current_path().display(), "recording continues in a new file");
                }
                match written {
                    Ok(kind) => {
                        if kind.is_none() {
                            counters.incr(counters::UNPARSED);
                        }
                        counters.incr(counters::WRITTEN);
                    }
                    Err(e) => {
                        drop_count(counters, counters::DROPPED_WRITE_ERROR);
                        while rx.try_recv().is_ok() {
                            drop_count(counters, counters::DROPPED_WRITE_ERROR);
                        }
                        return Err(e);
                    }
                }
            }
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => return Ok(()),
        }
        if last_flush.elapsed() >= flush_every {
            writer.set_dropped(dropped_of(counters));
            writer.flush()?;
            last_flush = Instant::now();
        }
    }
}
