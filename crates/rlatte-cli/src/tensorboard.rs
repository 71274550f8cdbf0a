//! TensorBoard event files of a run: `<run>/tensorboard/events.out.tfevents.*`,
//! written and read through the `tfrecord` crate (TFRecord framing with
//! CRCs, TensorFlow's `Event` protobuf). `tensorboard --logdir runs/` then
//! shows every run, with scalars against env steps.
//!
//! Each start or resume opens a new event file. A resumed run's file begins
//! with a `SessionLog.START` event at the resume step, which tells
//! TensorBoard to drop what earlier files logged from that step on, the
//! same rows the CSV files drop, so the curves have no duplicates either
//! (the `purge_step` of PyTorch's and tensorboardX's `SummaryWriter`).

use anyhow::{anyhow, Context, Result};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use tfrecord::protobuf::{event::What, session_log::SessionStatus, Event, SessionLog};
use tfrecord::{EventWriter, EventWriterConfig};

/// The folder of event files inside a run folder.
pub const DIR: &str = "tensorboard";

/// An event file being written.
pub struct TensorBoard {
    writer: EventWriter<BufWriter<File>>,
    path: PathBuf,
}

impl std::fmt::Debug for TensorBoard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TensorBoard")
            .field("path", &self.path)
            .finish()
    }
}

fn wall_time() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

impl TensorBoard {
    /// Open a new event file in `<run>/tensorboard/`; `resumed_at` is the env
    /// step a resumed run continues from (events from there on in earlier
    /// files are superseded).
    pub fn create(run: &Path, resumed_at: Option<u64>) -> Result<Self> {
        let dir = run.join(DIR);
        std::fs::create_dir_all(&dir)
            .with_context(|| format!("cannot create {}", dir.display()))?;
        let name = format!(
            "events.out.tfevents.{:010}.{}.{}",
            wall_time() as u64,
            crate::run_lock::host_name(),
            std::process::id()
        );
        let path = dir.join(name);
        let config = EventWriterConfig { auto_flush: false };
        let writer = EventWriter::create(&path, config)
            .map_err(|e| anyhow!("cannot create {}: {e}", path.display()))?;
        let mut tb = Self { writer, path };
        let step = resumed_at.map_or(0, |s| s as i64);
        tb.event(step, What::FileVersion("brain.Event:2".into()))?;
        if resumed_at.is_some() {
            let start = SessionLog {
                status: SessionStatus::Start as i32,
                ..SessionLog::default()
            };
            tb.event(step, What::SessionLog(start))?;
        }
        tb.flush()?;
        Ok(tb)
    }

    fn event(&mut self, step: i64, what: What) -> Result<()> {
        let event = Event {
            wall_time: wall_time(),
            step,
            what: Some(what),
            ..Event::default()
        };
        self.writer
            .write_event(event)
            .map_err(|e| anyhow!("cannot write {}: {e}", self.path.display()))
    }

    /// Log `value` under `tag` at env step `step`.
    pub fn scalar(&mut self, tag: &str, step: u64, value: f64) -> Result<()> {
        self.writer
            .write_scalar(tag, step as i64, value as f32)
            .map_err(|e| anyhow!("cannot write {}: {e}", self.path.display()))
    }

    /// Push buffered events to the file (TensorBoard reads files as they grow).
    pub fn flush(&mut self) -> Result<()> {
        self.writer
            .flush()
            .map_err(|e| anyhow!("cannot write {}: {e}", self.path.display()))
    }

    /// The event file.
    #[cfg(test)]
    fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tfrecord::protobuf::summary;
    use tfrecord::{EventIter, RecordReaderConfig};

    /// One scalar read back from an event file.
    #[derive(Debug, Clone, PartialEq)]
    struct Scalar {
        /// Tag, e.g. `eval/mean_return`.
        tag: String,
        /// Env step.
        step: i64,
        /// Value.
        value: f32,
    }

    /// What an event file holds: the scalars in order, and the steps of the
    /// `SessionLog.START` events (resumes).
    #[derive(Debug, Clone, Default, PartialEq)]
    struct EventFile {
        /// `brain.Event:2` when the file declares its version.
        file_version: Option<String>,
        /// Steps at which a resumed run restarted.
        starts: Vec<i64>,
        /// Every scalar summary value.
        scalars: Vec<Scalar>,
    }

    /// Read an event file back (checking every record's CRCs).
    fn read(path: &Path) -> Result<EventFile> {
        let events = EventIter::open(
            path,
            RecordReaderConfig {
                check_integrity: true,
            },
        )
        .map_err(|e| anyhow!("cannot read {}: {e}", path.display()))?;
        let mut out = EventFile::default();
        for ev in events {
            let ev = ev.map_err(|e| anyhow!("{}: not a valid event file: {e}", path.display()))?;
            match ev.what {
                Some(What::FileVersion(v)) => out.file_version = Some(v),
                Some(What::SessionLog(s)) if s.status == SessionStatus::Start as i32 => {
                    out.starts.push(ev.step)
                }
                Some(What::Summary(s)) => {
                    for v in s.value {
                        if let Some(summary::value::Value::SimpleValue(x)) = v.value {
                            out.scalars.push(Scalar {
                                tag: v.tag,
                                step: ev.step,
                                value: x,
                            });
                        }
                    }
                }
                _ => {}
            }
        }
        Ok(out)
    }

    /// The event files of a run folder, oldest first.
    fn event_files(run: &Path) -> Vec<PathBuf> {
        let mut files: Vec<PathBuf> = std::fs::read_dir(run.join(DIR))
            .into_iter()
            .flatten()
            .flatten()
            .map(|e| e.path())
            .filter(|p| {
                p.file_name()
                    .is_some_and(|n| n.to_string_lossy().starts_with("events.out.tfevents."))
            })
            .collect();
        files.sort();
        files
    }

    #[test]
    fn scalars_and_restarts_read_back() {
        let dir = tempfile::tempdir().unwrap();
        let mut tb = TensorBoard::create(dir.path(), None).unwrap();
        tb.scalar("eval/mean_return", 0, 12.5).unwrap();
        tb.scalar("train/alpha", 1000, 0.1).unwrap();
        tb.flush().unwrap();
        let first = tb.path().to_path_buf();
        drop(tb);
        let f = read(&first).unwrap();
        assert_eq!(f.file_version.as_deref(), Some("brain.Event:2"));
        assert!(f.starts.is_empty());
        assert_eq!(
            f.scalars,
            vec![
                Scalar {
                    tag: "eval/mean_return".into(),
                    step: 0,
                    value: 12.5
                },
                Scalar {
                    tag: "train/alpha".into(),
                    step: 1000,
                    value: 0.1
                },
            ]
        );
        // a corrupted byte is an error, not a wrong value
        let mut bytes = std::fs::read(&first).unwrap();
        let last = bytes.len() - 6;
        bytes[last] ^= 0x40;
        let bad = dir.path().join("bad");
        std::fs::write(&bad, bytes).unwrap();
        assert!(read(&bad)
            .unwrap_err()
            .to_string()
            .contains("not a valid event file"));
    }

    #[test]
    fn a_resumed_run_marks_its_restart_step() {
        let dir = tempfile::tempdir().unwrap();
        let mut tb = TensorBoard::create(dir.path(), Some(5000)).unwrap();
        tb.scalar("eval/mean_return", 5000, 1.0).unwrap();
        tb.flush().unwrap();
        let files = event_files(dir.path());
        assert_eq!(files, vec![tb.path().to_path_buf()]);
        let f = read(&files[0]).unwrap();
        assert_eq!(f.starts, vec![5000]);
        assert_eq!(f.scalars.len(), 1);
    }
}
