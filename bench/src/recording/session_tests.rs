//! Session-level tests: round trip through the `mcap` crate, python's `mcap`, our own
//! streaming reader, truncation, determinism and bounded memory.

use std::collections::BTreeMap;
use std::path::PathBuf;

use base64::Engine as _;
use tankbench_dbc::msg;
use tankbench_dbc::{CanFrame, TimedFrame};

use super::*;
use crate::testing::synthetic_bus as frames;

fn tmp_path(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("tankbench-rec-{}-{name}.mcap", std::process::id()))
}

fn options(chunk_size: usize) -> RecorderOptions {
    let mut scenario = BTreeMap::new();
    scenario.insert("name".to_owned(), "leak_step".to_owned());
    scenario.insert("toml".to_owned(), "[plant]\narea_cm2 = 154\n".to_owned());
    let mut o = RecorderOptions::for_rig(
        &tankbench_rig::RigProfile::bundled(),
        RecordingMode::Lockstep,
        "lockstep",
    );
    o.metadata.push(("scenario".to_owned(), scenario));
    o.chunk_size = chunk_size;
    o
}

fn record_file(name: &str, input: &[TimedFrame], chunk_size: usize) -> (PathBuf, RecordStats) {
    let path = tmp_path(name);
    let mut rec = SessionRecorder::create(&path, options(chunk_size)).unwrap();
    for tf in input {
        rec.record(tf.t_ns, &tf.frame).unwrap();
    }
    let stats = rec.finish().unwrap();
    (path, stats)
}

/// Physical values of a frame from the DBC metadata (independent of the generated code).
fn expected_values(frame: &CanFrame) -> (&'static str, BTreeMap<String, f64>) {
    let meta = msg::meta_by_id(frame.id, frame.extended).unwrap();
    let le = u64::from_le_bytes(frame.data);
    let mut out = BTreeMap::new();
    for s in meta.signals {
        assert!(
            s.little_endian,
            "test decoder handles Intel signals only ({})",
            s.name
        );
        let mask = if s.size == 64 {
            u64::MAX
        } else {
            (1u64 << s.size) - 1
        };
        let raw = (le >> s.start_bit) & mask;
        let raw = if s.signed && s.size < 64 && raw >> (s.size - 1) == 1 {
            raw as i64 - (1i64 << s.size)
        } else {
            raw as i64
        };
        out.insert(s.name.to_owned(), raw as f64 * s.factor + s.offset);
    }
    (meta.name, out)
}

fn is_decodable(f: &CanFrame) -> bool {
    !f.error && !f.rtr && msg::meta_by_id(f.id, f.extended).is_some_and(|m| m.dlc == f.dlc)
}

#[test]
fn recording_reads_back_through_mcap_crate_with_same_frames_values_and_counts() {
    let input = frames(20_000, 7);
    let (path, stats) = record_file("roundtrip", &input, 64 * 1024);
    let bytes = std::fs::read(&path).unwrap();
    let _ = std::fs::remove_file(&path);

    let mut raw_seen = 0usize;
    let mut decoded_seen = 0u64;
    let mut last_raw: Option<TimedFrame> = None;
    let mut decoded_after_raw = false;
    for m in
        mcap::MessageStream::new_with_options(&bytes, mcap::read::Options::ValidateChunkCrcs.into())
            .unwrap()
    {
        let m = m.unwrap();
        assert_eq!(m.log_time, m.publish_time);
        assert_eq!(m.channel.message_encoding, "json");
        let schema = m.channel.schema.as_ref().unwrap();
        assert_eq!(schema.encoding, "jsonschema");
        let v: serde_json::Value = serde_json::from_slice(&m.data).unwrap();
        if m.channel.topic == RAW_TOPIC {
            assert_eq!(schema.name, "tankbench.CanFrame");
            if let Some(prev) = last_raw {
                assert!(
                    !is_decodable(&prev.frame) || decoded_after_raw,
                    "decoded message missing for {prev:?}"
                );
            }
            let want = input[raw_seen];
            assert_eq!(m.log_time, want.t_ns);
            assert_eq!(v["id"].as_u64().unwrap(), u64::from(want.frame.id));
            // A flag is there (true) only when set.
            let flag = |k: &str| v[k].as_bool().unwrap_or(false);
            assert_eq!(flag("extended"), want.frame.extended);
            assert_eq!(flag("rtr"), want.frame.rtr);
            assert_eq!(flag("error"), want.frame.error);
            for k in ["extended", "rtr", "error"] {
                assert_ne!(v[k], serde_json::json!(false), "{k} written as false");
            }
            assert_eq!(v["dlc"].as_u64().unwrap(), u64::from(want.frame.dlc));
            assert!(
                v.get("interface").is_none(),
                "the interface is the channel's"
            );
            let data = base64::engine::general_purpose::STANDARD
                .decode(v["data"].as_str().unwrap())
                .unwrap();
            assert_eq!(data, want.frame.payload());
            last_raw = Some(want);
            decoded_after_raw = false;
            raw_seen += 1;
        } else {
            let prev = last_raw.expect("a decoded message follows its raw frame");
            assert!(!decoded_after_raw, "two decoded messages for one frame");
            assert!(
                is_decodable(&prev.frame),
                "undecodable frame {prev:?} was decoded"
            );
            assert_eq!(m.log_time, prev.t_ns);
            let (name, want) = expected_values(&prev.frame);
            assert_eq!(m.channel.topic, format!("/can/{name}"));
            assert_eq!(schema.name, format!("tankbench.{name}"));
            let obj = v.as_object().unwrap();
            // Value-table labels ride beside their numbers: `<Signal>_label`.
            let meta = msg::meta_by_id(prev.frame.id, prev.frame.extended).unwrap();
            for (k, label) in obj.iter().filter(|(k, _)| k.ends_with("_label")) {
                let sig = meta.signal(&k[..k.len() - 6]).expect("a label of a signal");
                let raw = want[sig.name].round() as i64;
                let expected = sig.values.iter().find(|(r, _)| *r == raw).map(|(_, l)| *l);
                assert_eq!(label.as_str(), expected, "{name}.{k}");
            }
            let numbers = obj.keys().filter(|k| !k.ends_with("_label")).count();
            assert_eq!(numbers, want.len());
            for (k, x) in &want {
                let got = obj[k].as_f64().unwrap();
                assert!(
                    (got - x).abs() <= 1e-9 * x.abs().max(1.0),
                    "{name}.{k}: {got} vs {x}"
                );
            }
            decoded_after_raw = true;
            decoded_seen += 1;
        }
    }
    assert_eq!(raw_seen, input.len());
    let decodable = input.iter().filter(|tf| is_decodable(&tf.frame)).count() as u64;
    assert_eq!(decoded_seen, decodable);

    assert_eq!(stats.raw_frames, input.len() as u64);
    assert_eq!(
        stats.per_message.iter().map(|m| m.count).sum::<u64>(),
        decodable
    );
    assert_eq!(stats.undecodable(), input.len() as u64 - decodable);
    assert!(stats.unknown_id > 0 && stats.bad_dlc > 0 && stats.rtr > 0 && stats.error_frames > 0);
    assert!(
        stats.chunks > 5,
        "64 KiB chunks must give several chunks, got {}",
        stats.chunks
    );

    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let st = summary.stats.clone().unwrap();
    assert_eq!(st.message_count, input.len() as u64 + decodable);
    assert_eq!(st.chunk_count, stats.chunks);
    assert_eq!(st.message_start_time, input[0].t_ns);
    assert_eq!(st.message_end_time, input.last().unwrap().t_ns);
    for (id, n) in &st.channel_message_counts {
        let topic = &summary.channels[id].topic;
        let want = if topic == RAW_TOPIC {
            stats.raw_frames
        } else {
            stats.count(topic.trim_start_matches("/can/"))
        };
        assert_eq!(*n, want, "{topic}");
    }
    assert_eq!(summary.attachment_indexes.len(), 1);
    let att = mcap::read::attachment(&bytes, &summary.attachment_indexes[0]).unwrap();
    assert_eq!(att.name, "tank.dbc");
    assert_eq!(att.media_type, "text/x-dbc");
    assert_eq!(att.data.as_ref(), tankbench_dbc::TANK_DBC.as_bytes());
    let md: BTreeMap<String, BTreeMap<String, String>> = summary
        .metadata_indexes
        .iter()
        .map(|i| {
            let m = mcap::read::metadata(&bytes, i).unwrap();
            (m.name, m.metadata)
        })
        .collect();
    assert_eq!(md["tankbench"]["mode"], "lockstep");
    assert_eq!(md["tankbench"]["interface"], "lockstep");
    assert_eq!(md["tankbench"]["version"], env!("CARGO_PKG_VERSION"));
    assert_eq!(md["scenario"]["name"], "leak_step");
}

#[test]
fn session_reader_returns_frames_metadata_attachment_and_statistics() {
    let input = frames(5_000, 11);
    let (path, stats) = record_file("session", &input, 32 * 1024);
    let session = read_session(&path).unwrap();
    let mut stream = session.frames();
    let back: Vec<TimedFrame> = stream.by_ref().collect::<Result<_, _>>().unwrap();
    assert!(stream.is_complete());
    assert_eq!(back, input);
    assert!(session.has_summary());
    let st = session.statistics().unwrap();
    assert_eq!(st.per_topic[RAW_TOPIC], 5_000);
    for m in &stats.per_message {
        assert_eq!(st.per_topic[&format!("/can/{}", m.name)], m.count);
    }
    assert_eq!(st.chunk_count, stats.chunks);
    assert_eq!(
        session.metadata_record("scenario").unwrap()["toml"],
        "[plant]\narea_cm2 = 154\n"
    );
    assert_eq!(
        session.metadata_record("tankbench").unwrap()["mode"],
        "lockstep"
    );
    assert_eq!(
        session.attachments()[0].data,
        tankbench_dbc::TANK_DBC.as_bytes()
    );
    assert_eq!(stats.file_bytes, std::fs::metadata(&path).unwrap().len());
    let _ = std::fs::remove_file(&path);
}

#[test]
fn truncated_file_streams_exactly_the_frames_of_complete_chunks() {
    let input = frames(6_000, 5);
    let (path, _) = record_file("truncate-src", &input, 16 * 1024);
    let bytes = std::fs::read(&path).unwrap();
    let _ = std::fs::remove_file(&path);
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let raw_id = summary
        .channels
        .values()
        .find(|c| c.topic == RAW_TOPIC)
        .unwrap()
        .id;
    // Raw frames in each chunk, from the message indexes.
    let per_chunk: Vec<usize> = summary
        .chunk_indexes
        .iter()
        .map(|ci| {
            let idx = summary.read_message_indexes(&bytes, ci).unwrap();
            idx.iter()
                .filter(|(c, _)| c.id == raw_id)
                .map(|(_, e)| e.len())
                .sum()
        })
        .collect();
    assert!(per_chunk.len() >= 6);
    let cut_path = tmp_path("truncate-cut");
    for k in [0usize, 1, 3, per_chunk.len() - 1] {
        let ci = &summary.chunk_indexes[k];
        let complete: usize = per_chunk[..k].iter().sum();
        // 70 % into chunk k, and inside its message indexes.
        for cut in [
            ci.chunk_start_offset + ci.chunk_length * 7 / 10,
            ci.chunk_start_offset + ci.chunk_length + ci.message_index_length / 2,
        ] {
            let keep =
                if cut == ci.chunk_start_offset + ci.chunk_length + ci.message_index_length / 2 {
                    complete + per_chunk[k]
                } else {
                    complete
                };
            std::fs::write(&cut_path, &bytes[..cut as usize]).unwrap();
            let items: Vec<_> = read_frames_streaming(&cut_path).collect();
            let (last, ok) = items.split_last().unwrap();
            let ok: Vec<TimedFrame> = ok.iter().map(|r| *r.as_ref().unwrap()).collect();
            assert_eq!(ok.len(), keep, "cut at byte {cut} in chunk {k}");
            assert_eq!(ok[..], input[..keep]);
            assert!(
                matches!(last, Err(RecordError::Truncated { .. })),
                "{last:?}"
            );
            let session = read_session(&cut_path).unwrap();
            assert!(!session.has_summary());
            assert_eq!(
                session.metadata_record("scenario").unwrap()["name"],
                "leak_step"
            );
            assert_eq!(session.attachments().len(), 1);
        }
    }
    let _ = std::fs::remove_file(&cut_path);
}

#[test]
fn killed_recorder_leaves_every_flushed_chunk_readable() {
    let input = frames(6_000, 9);
    let path = tmp_path("killed");
    let mut opts = options(16 * 1024);
    opts.background_compression = false;
    let mut rec = SessionRecorder::create(&path, opts).unwrap();
    let mut flushed_through = None;
    for (i, tf) in input.iter().enumerate() {
        let before = rec.writer.summary().chunk_count;
        rec.record(tf.t_ns, &tf.frame).unwrap();
        if rec.writer.summary().chunk_count > before {
            flushed_through = Some(i);
        }
    }
    // Simulate a kill: no finish, no Drop, no flush of the open chunk.
    std::mem::forget(rec);
    let items: Vec<_> = read_frames_streaming(&path).collect();
    let (last, ok) = items.split_last().unwrap();
    let ok: Vec<TimedFrame> = ok.iter().map(|r| *r.as_ref().unwrap()).collect();
    let keep = flushed_through.unwrap() + 1;
    assert_eq!(ok[..], input[..keep]);
    assert!(matches!(last, Err(RecordError::Truncated { .. })));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn killed_background_recorder_leaves_a_chunk_aligned_prefix() {
    let input = frames(6_000, 19);
    // Where each chunk ends, in raw frames (same bytes as the inline writer).
    let (ref_path, _) = record_file("killed-bg-ref", &input, 16 * 1024);
    let bytes = std::fs::read(&ref_path).unwrap();
    let _ = std::fs::remove_file(&ref_path);
    let summary = mcap::Summary::read(&bytes).unwrap().unwrap();
    let raw_id = summary
        .channels
        .values()
        .find(|c| c.topic == RAW_TOPIC)
        .unwrap()
        .id;
    let mut boundaries = vec![0usize];
    for ci in &summary.chunk_indexes {
        let idx = summary.read_message_indexes(&bytes, ci).unwrap();
        let n: usize = idx
            .iter()
            .filter(|(c, _)| c.id == raw_id)
            .map(|(_, e)| e.len())
            .sum();
        boundaries.push(boundaries.last().unwrap() + n);
    }
    let path = tmp_path("killed-bg");
    let mut rec = SessionRecorder::create(&path, options(16 * 1024)).unwrap();
    for tf in &input {
        rec.record(tf.t_ns, &tf.frame).unwrap();
    }
    std::mem::forget(rec);
    std::thread::sleep(std::time::Duration::from_millis(200));
    let items: Vec<_> = read_frames_streaming(&path).collect();
    let (last, ok) = items.split_last().unwrap();
    let ok: Vec<TimedFrame> = ok.iter().map(|r| *r.as_ref().unwrap()).collect();
    assert!(
        boundaries.contains(&ok.len()),
        "{} frames is not a chunk boundary",
        ok.len()
    );
    assert!(
        ok.len() >= boundaries[boundaries.len().saturating_sub(4)],
        "too few frames: {}",
        ok.len()
    );
    assert_eq!(ok[..], input[..ok.len()]);
    assert!(matches!(last, Err(RecordError::Truncated { .. })));
    let _ = std::fs::remove_file(&path);
}

#[test]
fn dropping_recorder_without_finish_still_writes_the_summary() {
    let input = frames(3_000, 13);
    let path = tmp_path("dropped");
    {
        let mut rec = SessionRecorder::create(&path, options(16 * 1024)).unwrap();
        for tf in &input {
            rec.record(tf.t_ns, &tf.frame).unwrap();
        }
    }
    let session = read_session(&path).unwrap();
    assert!(session.has_summary());
    let back: Vec<TimedFrame> = session.frames().collect::<Result<_, _>>().unwrap();
    assert_eq!(back, input);
    let _ = std::fs::remove_file(&path);
}

#[test]
fn two_recordings_of_the_same_frames_are_byte_identical() {
    let input = frames(10_000, 21);
    let (a, _) = record_file("det-a", &input, 64 * 1024);
    let (b, _) = record_file("det-b", &input, 64 * 1024);
    let (ba, bb) = (std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap());
    let _ = (std::fs::remove_file(&a), std::fs::remove_file(&b));
    assert!(ba.len() > 10_000);
    assert!(ba == bb, "recordings differ");
}

fn record_two_million_frames(background: bool, bound: usize) {
    const CHUNK: usize = 1 << 20;
    let input = frames(4096, 17);
    let mut opts = options(CHUNK);
    opts.background_compression = background;
    let mut rec = SessionRecorder::create(Path::new("/dev/null"), opts).unwrap();
    let mut max_cap = 0;
    let mut t_ns = 0u64;
    for i in 0..2_000_000usize {
        let tf = &input[i % input.len()];
        t_ns += 1_000;
        rec.record(t_ns, &tf.frame).unwrap();
        if i % 4096 == 0 {
            max_cap = max_cap.max(rec.buffer_capacity());
            assert!(
                rec.buffer_capacity() < bound,
                "buffers {} B at frame {i}",
                rec.buffer_capacity()
            );
        }
    }
    let stats = rec.finish().unwrap();
    assert_eq!(stats.raw_frames, 2_000_000);
    assert!(stats.chunks > 100, "{} chunks", stats.chunks);
    assert!(max_cap < bound);
}

#[test]
fn two_million_frames_record_with_bounded_buffers_inline() {
    // One chunk buffer (chunk + one message) with its message index (16 B per message of
    // >= 60 B) + compressor output (compress bound) + scratch, with slack.
    const CHUNK: usize = 1 << 20;
    record_two_million_frames(
        false,
        CHUNK + CHUNK / 2 + zstd::compress_bound(CHUNK + 4096) + 256 * 1024,
    );
}

#[test]
fn two_million_frames_record_with_bounded_buffers_in_background() {
    // Three chunk buffers (open + two in flight) + the worker's compressor output.
    const CHUNK: usize = 1 << 20;
    record_two_million_frames(
        true,
        3 * (CHUNK + CHUNK / 2) + zstd::compress_bound(CHUNK + 4096) + 256 * 1024,
    );
}

#[test]
fn create_error_names_the_path() {
    let p = Path::new("/nonexistent-dir-tankbench/x.mcap");
    let e = SessionRecorder::create(p, options(1 << 20)).err().unwrap();
    assert!(
        e.to_string().contains("/nonexistent-dir-tankbench/x.mcap"),
        "{e}"
    );
}

#[test]
fn non_mcap_file_is_refused_with_its_path() {
    let p = tmp_path("notmcap");
    std::fs::write(&p, b"hello world, not an mcap").unwrap();
    let e = read_session(&p).err().unwrap();
    assert!(matches!(e, RecordError::NotMcap { .. }), "{e}");
    assert!(e.to_string().contains(p.to_str().unwrap()));
    let mut s = read_frames_streaming(&p);
    assert!(matches!(s.next(), Some(Err(RecordError::NotMcap { .. }))));
    assert!(s.next().is_none());
    let _ = std::fs::remove_file(&p);
}

/// Issue 9: a bit flip in the summary section refused a file whose chunks were intact. The
/// summary is now passed over with a warning and the data section read: every frame, the
/// metadata, and the end of the data section.
#[test]
fn a_bit_flip_in_the_summary_reads_the_intact_chunks_with_a_warning() {
    let input = frames(3_000, 5);
    let (path, _) = record_file("summary-flip", &input, 16 * 1024);
    let mut bytes = std::fs::read(&path).unwrap();
    let footer = bytes.len() - (9 + 20 + 8);
    let summary_start = u64::from_le_bytes(bytes[footer + 9..footer + 17].try_into().unwrap());
    let flip = (summary_start as usize + footer) / 2;
    bytes[flip] ^= 0x10;
    std::fs::write(&path, &bytes).unwrap();
    let r = read_session(&path).unwrap();
    let why = r.summary_damage().expect("the damage is reported");
    assert!(why.contains("summary"), "{why}");
    assert!(r.statistics().is_none());
    assert!(
        r.metadata_record("scenario").is_some(),
        "metadata from the data section"
    );
    let mut s = r.frames();
    let got: Vec<TimedFrame> = s.by_ref().map(|f| f.unwrap()).collect();
    assert_eq!(got, input);
    assert!(s.is_complete());
    let _ = std::fs::remove_file(&path);
}

/// A FIFO (or a directory) given as a recording is refused before it is opened: opening a
/// FIFO blocks until a writer comes.
#[test]
fn a_fifo_or_directory_is_refused_as_a_recording_without_blocking() {
    let p = tmp_path("fifo");
    let _ = std::fs::remove_file(&p);
    let made = std::process::Command::new("mkfifo").arg(&p).status();
    assert!(made.is_ok_and(|s| s.success()), "mkfifo");
    let e = read_session(&p).unwrap_err();
    assert!(matches!(e, RecordError::NotAFile { .. }), "{e}");
    assert!(e.is_input());
    assert!(matches!(
        read_frames_streaming(&p).next(),
        Some(Err(RecordError::NotAFile { .. }))
    ));
    let _ = std::fs::remove_file(&p);
    let e = read_session(&std::env::temp_dir()).unwrap_err();
    assert!(matches!(e, RecordError::NotAFile { .. }), "{e}");
}
