//! TensorBoard event files: the run's curves, for `tensorboard --logdir OUT/tensorboard`.
//!
//! An event file is a TFRecord stream of `tensorflow.Event` protocol buffers. Each record is
//! its length (u64, little-endian), the masked CRC-32C of those 8 bytes, the bytes, and their
//! masked CRC-32C (`tensorflow/core/lib/io/record_writer.cc`). The first event names the file
//! format; each later one carries a summary of scalars, or of PNG pictures, at a step. Only the fields written
//! here are declared, with TensorFlow's field numbers (`event.proto`, `summary.proto`).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;
use std::time::{SystemTime, UNIX_EPOCH};

use prost::Message;
use proto::Picture;

/// `tensorflow.Event`.
#[derive(Clone, PartialEq, Message)]
struct Event {
    #[prost(double, tag = "1")]
    wall_time: f64,
    #[prost(int64, tag = "2")]
    step: i64,
    #[prost(oneof = "What", tags = "3, 5, 7")]
    what: Option<What>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum What {
    /// The format of the file, in its first event.
    #[prost(string, tag = "3")]
    FileVersion(String),
    #[prost(message, tag = "5")]
    Summary(Summary),
    #[prost(message, tag = "7")]
    SessionLog(SessionLog),
}

/// `tensorflow.SessionLog`: here only its START, which tells TensorBoard that the run starts
/// again at the event's step, so that it drops what earlier files hold from that step on.
#[derive(Clone, PartialEq, Message)]
struct SessionLog {
    /// `SessionLog.SessionStatus`: 1 is START.
    #[prost(int32, tag = "1")]
    status: i32,
}

/// `tensorflow.Summary`.
#[derive(Clone, PartialEq, Message)]
struct Summary {
    #[prost(message, repeated, tag = "1")]
    value: Vec<SummaryValue>,
}

/// `tensorflow.Summary.Value`: a tag and a scalar or a picture. A `oneof`, as TensorFlow
/// declares it, so that a scalar of 0 is written too (proto3 leaves out a plain field's
/// default, and TensorBoard would find a value of no kind).
#[derive(Clone, PartialEq, Message)]
struct SummaryValue {
    #[prost(string, tag = "1")]
    tag: String,
    #[prost(oneof = "Value", tags = "2, 4")]
    value: Option<Value>,
}

#[derive(Clone, PartialEq, prost::Oneof)]
enum Value {
    #[prost(float, tag = "2")]
    SimpleValue(f32),
    #[prost(message, tag = "4")]
    Image(Image),
}

/// `tensorflow.Summary.Image`: an encoded picture.
#[derive(Clone, PartialEq, Message)]
struct Image {
    #[prost(int32, tag = "1")]
    height: i32,
    #[prost(int32, tag = "2")]
    width: i32,
    /// 1 grey, 3 RGB, 4 RGBA; TensorBoard reads the PNG's own.
    #[prost(int32, tag = "3")]
    colorspace: i32,
    #[prost(bytes = "vec", tag = "4")]
    encoded_image_string: Vec<u8>,
}

/// Appends scalar summaries to one new event file in a folder.
pub struct EventWriter {
    file: BufWriter<File>,
}

impl EventWriter {
    /// Creates `dir` and a new event file in it, named as TensorFlow names them so that
    /// TensorBoard finds it (a resumed run adds a file; TensorBoard reads them in order).
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let seconds = wall_time() as u64;
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "localhost".to_string());
        let path = dir.join(format!(
            "events.out.tfevents.{seconds}.{host}.{}",
            std::process::id()
        ));
        let mut writer = EventWriter {
            file: BufWriter::new(File::create(&path)?),
        };
        writer.write(&Event {
            wall_time: wall_time(),
            step: 0,
            what: Some(What::FileVersion("brain.Event:2".to_string())),
        })?;
        Ok(writer)
    }

    /// Says that the run starts again at `step` (a resumed run: the steps a stopped run
    /// recorded past its checkpoint are then hidden, as `metrics.jsonl` drops them).
    pub fn restart_at(&mut self, step: u64) -> std::io::Result<()> {
        self.write(&Event {
            wall_time: wall_time(),
            step: step as i64,
            what: Some(What::SessionLog(SessionLog { status: 1 })),
        })
    }

    /// Scalars `(tag, value)` at `step`, as one event.
    pub fn scalars<Tag: Into<String>>(
        &mut self,
        step: u64,
        values: impl IntoIterator<Item = (Tag, f64)>,
    ) -> std::io::Result<()> {
        let value = values
            .into_iter()
            .map(|(tag, v)| SummaryValue {
                tag: tag.into(),
                value: Some(Value::SimpleValue(v as f32)),
            })
            .collect();
        self.summary(step, value)
    }

    /// PNG pictures under their tags at `step`, as one event; nothing for none.
    pub fn pictures(&mut self, step: u64, pictures: &[Picture]) -> std::io::Result<()> {
        if pictures.is_empty() {
            return Ok(());
        }
        let value = pictures
            .iter()
            .map(|p| SummaryValue {
                tag: p.tag.clone(),
                value: Some(Value::Image(Image {
                    height: p.height as i32,
                    width: p.width as i32,
                    colorspace: 3,
                    encoded_image_string: p.png.to_vec(),
                })),
            })
            .collect();
        self.summary(step, value)
    }

    fn summary(&mut self, step: u64, value: Vec<SummaryValue>) -> std::io::Result<()> {
        self.write(&Event {
            wall_time: wall_time(),
            step: step as i64,
            what: Some(What::Summary(Summary { value })),
        })
    }

    /// Pushes what is buffered to the file, so a running TensorBoard sees it.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.file.flush()
    }

    fn write(&mut self, event: &Event) -> std::io::Result<()> {
        let data = event.encode_to_vec();
        let length = (data.len() as u64).to_le_bytes();
        self.file.write_all(&length)?;
        self.file.write_all(&masked_crc(&length).to_le_bytes())?;
        self.file.write_all(&data)?;
        self.file.write_all(&masked_crc(&data).to_le_bytes())
    }
}

/// TFRecord's checksum: CRC-32C, rotated and offset so that a CRC of data holding CRCs is
/// not trivially related to them.
fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

fn wall_time() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Splits a TFRecord stream into its records, checking both checksums of each.
    fn records(bytes: &[u8]) -> Vec<Vec<u8>> {
        let mut rest = bytes;
        let mut out = Vec::new();
        while !rest.is_empty() {
            let (length, tail) = rest.split_at(8);
            let (length_crc, tail) = tail.split_at(4);
            assert_eq!(masked_crc(length).to_le_bytes(), length_crc);
            let n = u64::from_le_bytes(length.try_into().unwrap()) as usize;
            let (data, tail) = tail.split_at(n);
            let (data_crc, tail) = tail.split_at(4);
            assert_eq!(masked_crc(data).to_le_bytes(), data_crc);
            out.push(data.to_vec());
            rest = tail;
        }
        out
    }

    #[test]
    fn the_masked_crc_is_tensorflows() {
        // CRC-32C of "123456789" is 0xe3069283 (the standard check value); masked as
        // TensorFlow's `crc32c::Mask`.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(
            masked_crc(b"123456789"),
            0xe306_9283u32.rotate_right(15).wrapping_add(0xa282_ead8)
        );
    }

    #[test]
    fn events_are_framed_records_of_scalars_after_the_version() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::create(dir.path()).unwrap();
        writer
            .scalars(3, [("loss/total", 0.25), ("lr", 1e-4)])
            .unwrap();
        writer.flush().unwrap();
        let files: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        assert_eq!(files.len(), 1);
        let name = files[0].file_name().unwrap().to_string_lossy().to_string();
        assert!(name.starts_with("events.out.tfevents."), "{name}");
        let records = records(&std::fs::read(&files[0]).unwrap());
        assert_eq!(records.len(), 2);
        let first = Event::decode(&records[0][..]).unwrap();
        assert_eq!(first.what, Some(What::FileVersion("brain.Event:2".into())));
        let second = Event::decode(&records[1][..]).unwrap();
        assert_eq!(second.step, 3);
        let Some(What::Summary(summary)) = second.what else {
            panic!("a summary")
        };
        let tags: Vec<(&str, Option<Value>)> = summary
            .value
            .iter()
            .map(|v| (v.tag.as_str(), v.value.clone()))
            .collect();
        let scalar = |v: f32| Some(Value::SimpleValue(v));
        assert_eq!(tags, [("loss/total", scalar(0.25)), ("lr", scalar(1e-4))]);
    }

    /// What TensorBoard's own reader finds in `dir`: each tag's scalars as `[step, value]`
    /// and pictures as `[step, width, height, bytes]`.
    fn tensorboard_reads(dir: &Path) -> serde_json::Value {
        let read = r#"
import json, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(sys.argv[1])
acc.Reload()
scalars = {tag: [[e.step, e.value] for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
images = {tag: [[e.step, e.width, e.height, len(e.encoded_image_string)] for e in acc.Images(tag)]
          for tag in acc.Tags()["images"]}
print(json.dumps({"scalars": scalars, "images": images}))
"#;
        let out = std::process::Command::new("python3")
            .args(["-c", read])
            .arg(dir)
            .output()
            .expect("python3");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        serde_json::from_slice(&out.stdout).unwrap()
    }

    #[test]
    #[ignore = "needs python3 with the tensorboard package (.ci/run installs it)"]
    fn tensorboard_drops_the_steps_a_resumed_run_records_again() {
        let dir = tempfile::tempdir().unwrap();
        let mut stopped = EventWriter::create(dir.path()).unwrap();
        for step in 1..=5u32 {
            stopped
                .scalars(u64::from(step), [("loss", f64::from(step))])
                .unwrap();
        }
        drop(stopped);
        // A new file: event files are named by the second they were created in.
        std::thread::sleep(std::time::Duration::from_millis(1100));
        let mut resumed = EventWriter::create(dir.path()).unwrap();
        resumed.restart_at(4).unwrap();
        for step in 4..=6u32 {
            resumed
                .scalars(u64::from(step), [("loss", f64::from(10 * step))])
                .unwrap();
        }
        drop(resumed);
        let read = tensorboard_reads(dir.path());
        assert_eq!(
            read["scalars"]["loss"],
            serde_json::json!([
                [1, 1.0],
                [2, 2.0],
                [3, 3.0],
                [4, 40.0],
                [5, 50.0],
                [6, 60.0]
            ])
        );
    }

    #[test]
    #[ignore = "needs python3 with the tensorboard package (.ci/run installs it)"]
    fn tensorboard_itself_reads_the_scalars_and_pictures_back() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::create(dir.path()).unwrap();
        for step in 1..=3u32 {
            let loss = 1.0 / f64::from(step);
            writer
                .scalars(
                    u64::from(step),
                    [("loss/total", loss), ("lr", 1e-4), ("zero", 0.0)],
                )
                .unwrap();
        }
        // A 1 x 1 PNG (TensorBoard keeps the bytes; its web page decodes them).
        let png = b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR\0\0\0\x01\0\0\0\x01\x08\x02\0\0\0\x90wS\xde\0\0\0\x0cIDATx\x9cc\xf8\xcf\xc0\0\0\x03\x01\x01\0\xc9\xfe\x92\xef\0\0\0\0IEND\xaeB`\x82";
        let picture = Picture {
            tag: "val/0/disparity".into(),
            height: 1,
            width: 1,
            png: png.to_vec().into(),
        };
        writer.pictures(2, &[picture]).unwrap();
        writer.flush().unwrap();
        let read = tensorboard_reads(dir.path());
        let scalars = &read["scalars"];
        assert_eq!(
            scalars["zero"][2][1], 0.0,
            "a scalar of 0 is written: {scalars}"
        );
        let images = &read["images"]["val/0/disparity"];
        assert_eq!(images, &serde_json::json!([[2, 1, 1, png.len()]]));
        let loss: Vec<(u64, f64)> = scalars["loss/total"]
            .as_array()
            .unwrap()
            .iter()
            .map(|e| (e[0].as_u64().unwrap(), e[1].as_f64().unwrap()))
            .collect();
        assert_eq!(loss.len(), 3);
        for (step, value) in loss {
            assert_eq!(value, f64::from((1.0 / step as f64) as f32), "step {step}");
        }
        assert_eq!(scalars["lr"].as_array().unwrap().len(), 3);
    }
}
