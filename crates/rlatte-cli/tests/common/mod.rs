//! Helpers shared by the CLI's integration tests: reading back the
//! TensorBoard scalars of a run folder as TensorBoard shows them, and the
//! frames of a GIF that `rlatte eval --video` wrote.

use std::path::{Path, PathBuf};

/// The number of event files in `<run>/tensorboard/` and the `(step, value)`
/// points of `tag` that TensorBoard shows: a `SessionLog.START` at step `s`
/// drops the points from `s` on that earlier files logged.
pub fn tensorboard_scalars(run: &Path, tag: &str) -> (usize, Vec<(i64, f32)>) {
    use tfrecord::protobuf::{event::What, session_log::SessionStatus, summary};
    let mut files: Vec<PathBuf> = std::fs::read_dir(run.join("tensorboard"))
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .collect();
    files.sort();
    let mut shown: Vec<(i64, f32)> = Vec::new();
    for f in &files {
        let events = tfrecord::EventIter::open(f, Default::default()).unwrap();
        for ev in events {
            let ev = ev.unwrap();
            match ev.what {
                Some(What::SessionLog(s)) if s.status == SessionStatus::Start as i32 => {
                    shown.retain(|(step, _)| *step < ev.step)
                }
                Some(What::Summary(s)) => {
                    for v in s.value {
                        if let (true, Some(summary::value::Value::SimpleValue(x))) =
                            (v.tag == tag, v.value)
                        {
                            shown.push((ev.step, x));
                        }
                    }
                }
                _ => {}
            }
        }
    }
    (files.len(), shown)
}

/// The frames of the GIF at `path`, decoded.
pub fn gif_frames(path: &Path) -> Vec<image::Frame> {
    let file = std::io::BufReader::new(std::fs::File::open(path).unwrap());
    let gif = image::codecs::gif::GifDecoder::new(file).unwrap();
    image::AnimationDecoder::into_frames(gif)
        .collect_frames()
        .unwrap()
}
