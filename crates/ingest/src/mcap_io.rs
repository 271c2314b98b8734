use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use mcap::records::{MessageHeader, Metadata, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use mcap::{Compression, McapError, WriteOptions};
use ope_core::Dataset;
use ope_proto::v1::Step;
use prost::Message;

use crate::builder::{dataset_steps, StepsBuilder};
use crate::error::IngestError;
use crate::schema::check_step_descriptor;

/// Schema name of Step channels.
pub const STEP_SCHEMA: &str = "ope.v1.Step";
/// Topic that [`write_mcap`] writes steps to.
pub const STEP_TOPIC: &str = "/ope/steps";
/// Name of the metadata record holding the dataset's description.
pub const DATASET_METADATA: &str = "ope.dataset";
const PROTOBUF: &str = "protobuf";

/// Bounds on what [`read_mcap`] accepts, so hostile files cannot exhaust memory.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct McapLimits {
    /// Maximum number of steps ([`ope_core::DatasetError::TooLarge`] past that).
    pub max_steps: usize,
    /// Maximum size in bytes of one record (a message, a schema), after decompression.
    pub max_record_bytes: usize,
    /// Maximum size in bytes of the decoded dataset's columns
    /// ([`ope_core::DatasetError::DecodedTooLarge`] past that; see
    /// [`StepsBuilder::with_max_bytes`]), which compressed chunks can make far larger than the file.
    pub max_dataset_bytes: usize,
}

impl Default for McapLimits {
    /// Ten million steps, 64 MiB records, 4 GiB of decoded columns.
    fn default() -> Self {
        McapLimits { max_steps: 10_000_000, max_record_bytes: 64 << 20, max_dataset_bytes: 4 << 30 }
    }
}

/// A dataset read from an MCAP file, with the keys of its `ope.dataset` metadata record.
#[derive(Debug, Clone, PartialEq)]
pub struct IngestedMcap {
    /// The validated steps.
    pub dataset: Dataset,
    /// The `ope.dataset` metadata record's keys and values (empty when the file has none).
    pub metadata: BTreeMap<String, String>,
}

/// Feeds `bytes` to a streaming reader and hands each record to `on_record` with the number of
/// bytes consumed so far, which locates errors.
fn for_each_record(
    bytes: &[u8],
    options: LinearReaderOptions,
    mut on_record: impl FnMut(Record<'_>, usize) -> Result<(), IngestError>,
) -> Result<(), IngestError> {
    let corrupt =
        |offset: usize, e: McapError| IngestError::Corrupt { offset, len: bytes.len(), reason: e.to_string() };
    let mut reader = LinearReader::new_with_options(options);
    let mut fed = 0;
    while let Some(event) = reader.next_event() {
        match event.map_err(|e| corrupt(fed, e))? {
            LinearReadEvent::ReadRequest(need) => {
                let n = need.min(bytes.len() - fed);
                reader.insert(n).copy_from_slice(&bytes[fed..fed + n]);
                reader.notify_read(n);
                fed += n;
            }
            LinearReadEvent::Record { data, opcode } => {
                check_record_fields(opcode, data).map_err(|reason| IngestError::Corrupt {
                    offset: fed,
                    len: bytes.len(),
                    reason,
                })?;
                let record = mcap::parse_record(opcode, data).map_err(|e| corrupt(fed, e))?;
                on_record(record, fed)?;
            }
        }
    }
    Ok(())
}

/// Walks the fields of a record body that the mcap parser trusts: it reserves the length a
/// string claims (up to 4 GiB) before reading it, and slices an attachment's CRC without checking
/// that it is there (a panic). Fixed-size fields that are missing are left to the parser, which
/// reports them without allocating.
struct RecordFields<'a> {
    body: &'a [u8],
    at: usize,
}

impl RecordFields<'_> {
    fn remaining(&self) -> usize {
        self.body.len().saturating_sub(self.at)
    }

    /// Skips `n` fixed bytes; `false` when the body ends first.
    fn skip(&mut self, n: usize) -> bool {
        self.at = self.at.saturating_add(n);
        self.at <= self.body.len()
    }

    /// The next little-endian u32, if the body holds one.
    fn u32(&mut self) -> Option<u32> {
        let value = self.body.get(self.at..self.at + 4)?;
        self.at += 4;
        Some(u32::from_le_bytes(value.try_into().ok()?))
    }

    /// A string (u32 length, bytes): its length must fit in what is left of the body.
    /// `Ok(false)` when the body ends before the length.
    fn string(&mut self, opcode: u8) -> Result<bool, String> {
        let Some(len) = self.u32() else { return Ok(false) };
        if len as usize > self.remaining() {
            return Err(format!(
                "a string in record 0x{opcode:02x} claims {len} bytes, but only {} remain in the record",
                self.remaining()
            ));
        }
        Ok(self.skip(len as usize))
    }

    /// A map of strings (u32 byte length, then key and value strings).
    fn string_map(&mut self, opcode: u8) -> Result<(), String> {
        let Some(byte_len) = self.u32() else { return Ok(()) };
        let end = self.at.saturating_add(byte_len as usize);
        while self.at < end {
            if !(self.string(opcode)? && self.string(opcode)?) {
                break;
            }
        }
        Ok(())
    }
}

/// What follows a record's leading fixed fields and strings that the parser trusts.
enum FieldsTail {
    Unchecked,
    StringMap,
    AttachmentCrc,
}

/// Refuses a record whose strings claim more bytes than the record holds, or an attachment
/// without room for its CRC, before the mcap parser sees it (see [`RecordFields`]).
fn check_record_fields(opcode: u8, body: &[u8]) -> Result<(), String> {
    use mcap::records::op;
    // Bytes of fixed fields before the first string, number of strings, what follows them.
    let (fixed, strings, tail) = match opcode {
        op::HEADER => (0, 2, FieldsTail::Unchecked),
        op::SCHEMA => (2, 2, FieldsTail::Unchecked),
        op::CHANNEL => (4, 2, FieldsTail::StringMap),
        op::CHUNK => (28, 1, FieldsTail::Unchecked),
        op::CHUNK_INDEX => {
            // Four u64s, a map of u16 → u64 (its byte length, then whole 10-byte entries until
            // the parser has passed that length), a u64, then the compression string.
            let map_len = body.get(32..36).map_or(0, |b| u32::from_le_bytes(b.try_into().unwrap_or_default()));
            (32 + 4 + (map_len as usize).div_ceil(10) * 10 + 8, 1, FieldsTail::Unchecked)
        }
        op::ATTACHMENT => (16, 2, FieldsTail::AttachmentCrc),
        op::ATTACHMENT_INDEX => (40, 2, FieldsTail::Unchecked),
        op::METADATA => (0, 1, FieldsTail::StringMap),
        op::METADATA_INDEX => (16, 1, FieldsTail::Unchecked),
        _ => return Ok(()),
    };
    let mut fields = RecordFields { body, at: 0 };
    if !fields.skip(fixed) {
        return Ok(());
    }
    for _ in 0..strings {
        if !fields.string(opcode)? {
            return Ok(());
        }
    }
    match tail {
        FieldsTail::Unchecked => Ok(()),
        FieldsTail::StringMap => fields.string_map(opcode),
        // The data's u64 length, then the data, then the CRC closes the record.
        FieldsTail::AttachmentCrc if fields.skip(8) && fields.remaining() < 4 => {
            Err(format!("attachment record of {} bytes ends before its CRC", body.len()))
        }
        FieldsTail::AttachmentCrc => Ok(()),
    }
}

/// The records of an uncompressed chunk must tile it exactly. The mcap reader assumes so and
/// panics (in debug builds) on a record that overruns the chunk, so hostile files are caught here.
fn check_uncompressed_chunks(bytes: &[u8]) -> Result<(), IngestError> {
    let options = LinearReaderOptions::default().with_emit_chunks(true).with_record_length_limit(bytes.len());
    let mut chunk = 0usize;
    for_each_record(bytes, options, |record, fed| {
        if let Record::Chunk { header, data } = record {
            if header.compression.is_empty() {
                let mut rest: &[u8] = &data;
                while !rest.is_empty() {
                    let len = rest.get(1..9).and_then(|b| b.try_into().ok()).map(u64::from_le_bytes);
                    match len.and_then(|l| usize::try_from(l).ok()).and_then(|l| l.checked_add(9)) {
                        Some(end) if end <= rest.len() => rest = &rest[end..],
                        _ => {
                            return Err(IngestError::Corrupt {
                                offset: fed,
                                len: bytes.len(),
                                reason: format!("a record overruns uncompressed chunk {chunk}"),
                            })
                        }
                    }
                }
            }
            chunk += 1;
        }
        Ok(())
    })
}

/// What the reader knows of a channel.
struct ChannelInfo {
    topic: String,
    schema_name: String,
    schema_encoding: String,
    message_encoding: String,
    carries_steps: bool,
}

impl ChannelInfo {
    fn describe(&self) -> String {
        format!(
            "`{}` (schema `{}`, schema encoding `{}`, message encoding `{}`)",
            self.topic, self.schema_name, self.schema_encoding, self.message_encoding
        )
    }
}

/// Reads an MCAP file of `ope.v1.Step` messages into a validated dataset.
///
/// Steps come from every channel whose schema is `ope.v1.Step` (schema encoding `protobuf`, its
/// data a `FileDescriptorSet`) with message encoding `protobuf`, in file order; messages on other
/// channels are skipped. Chunks may be uncompressed, zstd or lz4; chunk, data and summary CRCs
/// are checked. Returns an error, never panics, on any malformed input.
pub fn read_mcap(bytes: &[u8], limits: McapLimits) -> Result<IngestedMcap, IngestError> {
    check_uncompressed_chunks(bytes)?;
    let options = LinearReaderOptions::default()
        .with_validate_chunk_crcs(true)
        .with_validate_data_section_crc(true)
        .with_validate_summary_section_crc(true)
        .with_check_finishes_after_end_magic(true)
        .with_record_length_limit(limits.max_record_bytes);
    let corrupt = |offset: usize, reason: String| IngestError::Corrupt { offset, len: bytes.len(), reason };
    let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
    let mut channels: BTreeMap<u16, ChannelInfo> = BTreeMap::new();
    let mut metadata = BTreeMap::new();
    let mut builder = StepsBuilder::new(limits.max_steps).with_max_bytes(limits.max_dataset_bytes);
    let mut message_index = 0usize;
    // The summary section repeats schemas and channels; only the data section counts.
    let mut in_summary = false;
    for_each_record(bytes, options, |record, fed| {
        match record {
            _ if in_summary => {}
            Record::DataEnd(_) => in_summary = true,
            Record::Schema { header, data } => {
                schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(ch) => {
                let (schema_name, schema_encoding, schema_data) = match ch.schema_id {
                    0 => ("", "", &[][..]),
                    id => match schemas.get(&id) {
                        Some((name, encoding, data)) => (name.as_str(), encoding.as_str(), data.as_slice()),
                        None => return Err(corrupt(fed, format!("channel {} references unknown schema {id}", ch.id))),
                    },
                };
                let is_step_schema = schema_name == STEP_SCHEMA;
                let encodings_ok = schema_encoding == PROTOBUF && ch.message_encoding == PROTOBUF;
                if (is_step_schema && !encodings_ok) || (!is_step_schema && ch.topic == STEP_TOPIC) {
                    return Err(IngestError::WrongSchema {
                        channel_id: ch.id,
                        topic: ch.topic,
                        schema_name: schema_name.into(),
                        schema_encoding: schema_encoding.into(),
                        message_encoding: ch.message_encoding,
                    });
                }
                if is_step_schema {
                    check_step_descriptor(schema_data).map_err(|reason| IngestError::IncompatibleSchema {
                        channel_id: ch.id,
                        topic: ch.topic.clone(),
                        reason,
                    })?;
                }
                let info = ChannelInfo {
                    schema_name: schema_name.into(),
                    schema_encoding: schema_encoding.into(),
                    topic: ch.topic,
                    message_encoding: ch.message_encoding,
                    carries_steps: is_step_schema,
                };
                channels.insert(ch.id, info);
            }
            Record::Message { header, data } => {
                let index = message_index;
                message_index += 1;
                let channel = channels.get(&header.channel_id).ok_or_else(|| {
                    corrupt(fed, format!("message {index} references unknown channel {}", header.channel_id))
                })?;
                if channel.carries_steps {
                    let step = Step::decode(&*data).map_err(|e| IngestError::Decode {
                        index,
                        channel_id: header.channel_id,
                        topic: channel.topic.clone(),
                        reason: e.to_string(),
                    })?;
                    builder.push(step)?;
                }
            }
            Record::Metadata(m) if m.name == DATASET_METADATA => metadata.extend(m.metadata),
            _ => {}
        }
        Ok(())
    })?;
    if !channels.values().any(|c| c.carries_steps) {
        let found: Vec<String> = channels.values().map(ChannelInfo::describe).collect();
        let found = if found.is_empty() { "none".to_string() } else { found.join(", ") };
        return Err(IngestError::NoStepChannel { found });
    }
    Ok(IngestedMcap { dataset: builder.finish()?, metadata })
}

/// Checks that the columns of `d` have the lengths its dimensions and episodes imply.
fn check_columns(d: &Dataset) -> Result<(), IngestError> {
    let n = d.len();
    let columns = [
        ("observations", d.observations.len(), n * d.observation_dim),
        ("actions", d.actions.len(), n * d.action_dim),
        ("next_observations", d.next_observations.len(), n * d.observation_dim),
        ("terminals", d.terminals.len(), n),
        ("truncations", d.truncations.len(), n),
        ("behavior_log_probs", d.behavior_log_probs.as_ref().map_or(n, Vec::len), n),
        ("episode_offsets", d.episode_offsets.len(), d.episode_ids.len() + 1),
    ];
    for (name, got, expected) in columns {
        if got != expected {
            return Err(IngestError::MalformedDataset(format!("`{name}` has {got} values, expected {expected}")));
        }
    }
    let offsets_ok = d.episode_offsets.first() == Some(&0)
        && d.episode_offsets.last() == Some(&n)
        && d.episode_offsets.windows(2).all(|w| w[0] < w[1]);
    if !offsets_ok {
        return Err(IngestError::MalformedDataset(
            "`episode_offsets` must rise strictly from 0 to the number of steps".into(),
        ));
    }
    Ok(())
}

/// Writes `dataset` as an MCAP file by the convention of `docs/data-format.md#dataset-file`: one channel
/// `/ope/steps` of protobuf `ope.v1.Step` messages (schema data: the `FileDescriptorSet` of
/// `step.proto`), one message per step by episode then `t`, `log_time = publish_time =
/// sequence =` message index, zstd chunks, a summary, and `metadata` as the `ope.dataset`
/// metadata record.
pub fn write_mcap(
    dataset: &Dataset,
    metadata: &BTreeMap<String, String>,
    out: impl Write + Seek,
) -> Result<(), IngestError> {
    check_columns(dataset)?;
    if u32::try_from(dataset.len()).is_err() {
        return Err(IngestError::MalformedDataset("more steps than MCAP message sequence numbers (2³²)".into()));
    }
    let failed = |e: McapError| IngestError::Write(e.to_string());
    let mut writer = WriteOptions::new().compression(Some(Compression::Zstd)).create(out).map_err(failed)?;
    let schema = writer.add_schema(STEP_SCHEMA, PROTOBUF, ope_proto::STEP_FILE_DESCRIPTOR_SET).map_err(failed)?;
    let channel_id = writer.add_channel(schema, STEP_TOPIC, PROTOBUF, &BTreeMap::new()).map_err(failed)?;
    writer.write_metadata(&Metadata { name: DATASET_METADATA.into(), metadata: metadata.clone() }).map_err(failed)?;
    let mut buf = Vec::new();
    for (i, step) in dataset_steps(dataset).enumerate() {
        buf.clear();
        step.encode(&mut buf).map_err(|e| IngestError::Write(e.to_string()))?;
        // Checked above: the index fits a u32.
        let index = i as u32;
        let header = MessageHeader { channel_id, sequence: index, log_time: index.into(), publish_time: index.into() };
        writer.write_to_known_channel(&header, &buf).map_err(failed)?;
    }
    writer.finish().map_err(failed)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use ope_core::DatasetError;
    use ope_envs::{generate_dataset, LinearGaussian};
    use std::io::Cursor;

    fn demo_dataset(episodes: usize) -> Dataset {
        let mut behavior = LinearGaussian::demo_policies().behavior.to_mlp().unwrap();
        generate_dataset(&LinearGaussian::demo(), &mut behavior, episodes, 3).unwrap()
    }

    fn written(d: &Dataset) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        let meta = BTreeMap::from([
            ("name".to_string(), "demo".to_string()),
            ("episodes".to_string(), d.episode_count().to_string()),
        ]);
        write_mcap(d, &meta, &mut out).unwrap();
        out.into_inner()
    }

    /// A file with one channel of the given schema and encodings, carrying `messages`.
    fn custom(
        compression: Option<Compression>,
        schema: (&str, &str, &[u8]),
        message_encoding: &str,
        topic: &str,
        messages: &[Vec<u8>],
    ) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        let mut w = WriteOptions::new().compression(compression).chunk_size(Some(512)).create(&mut out).unwrap();
        let sid = w.add_schema(schema.0, schema.1, schema.2).unwrap();
        let ch = w.add_channel(sid, topic, message_encoding, &BTreeMap::new()).unwrap();
        for (i, m) in messages.iter().enumerate() {
            let header =
                MessageHeader { channel_id: ch, sequence: i as u32, log_time: i as u64, publish_time: i as u64 };
            w.write_to_known_channel(&header, m).unwrap();
        }
        w.finish().unwrap();
        drop(w);
        out.into_inner()
    }

    fn step_schema() -> (&'static str, &'static str, &'static [u8]) {
        (STEP_SCHEMA, PROTOBUF, ope_proto::STEP_FILE_DESCRIPTOR_SET)
    }

    fn encoded_steps(d: &Dataset) -> Vec<Vec<u8>> {
        dataset_steps(d).map(|s| s.encode_to_vec()).collect()
    }

    #[test]
    fn round_trip_is_identical() {
        let d = demo_dataset(4);
        let bytes = written(&d);
        let read = read_mcap(&bytes, McapLimits::default()).unwrap();
        assert_eq!(read.dataset, d);
        assert_eq!(read.metadata["name"], "demo");
        assert_eq!(read.metadata["episodes"], "4");
    }

    #[test]
    fn follows_the_file_convention() {
        let d = demo_dataset(2);
        let bytes = written(&d);
        let summary = mcap::Summary::read(&bytes).unwrap().expect("the file has a summary");
        assert!(summary.chunk_indexes.iter().all(|c| c.compression == "zstd"));
        let [channel] = summary.channels.values().collect::<Vec<_>>()[..] else { panic!("one channel expected") };
        assert_eq!((channel.topic.as_str(), channel.message_encoding.as_str()), (STEP_TOPIC, PROTOBUF));
        let schema = channel.schema.as_ref().unwrap();
        assert_eq!((schema.name.as_str(), schema.encoding.as_str()), (STEP_SCHEMA, PROTOBUF));
        assert_eq!(&*schema.data, ope_proto::STEP_FILE_DESCRIPTOR_SET);
        for (i, m) in mcap::MessageStream::new(&bytes).unwrap().enumerate() {
            let m = m.unwrap();
            assert_eq!((m.sequence as usize, m.log_time as usize, m.publish_time as usize), (i, i, i));
        }
        assert_eq!(summary.metadata_indexes[0].name, DATASET_METADATA);
    }

    #[test]
    fn reads_lz4_and_uncompressed_chunks() {
        let d = demo_dataset(2);
        for compression in [Some(Compression::Lz4), None] {
            let bytes = custom(compression, step_schema(), PROTOBUF, "/any/topic", &encoded_steps(&d));
            let read = read_mcap(&bytes, McapLimits::default()).unwrap();
            assert_eq!(read.dataset, d);
            assert!(read.metadata.is_empty());
        }
    }

    #[test]
    fn names_the_channels_when_none_carries_steps() {
        let bytes = custom(None, ("foo.Bar", PROTOBUF, b""), "json", "/other", &[b"{}".to_vec()]);
        let err = read_mcap(&bytes, McapLimits::default()).unwrap_err();
        assert!(
            matches!(&err, IngestError::NoStepChannel { found } if found.contains("`/other` (schema `foo.Bar`")),
            "{err}"
        );
    }

    #[test]
    fn rejects_wrong_encodings_and_schemas() {
        let bytes = custom(None, (STEP_SCHEMA, "jsonschema", b"{}"), PROTOBUF, "/x", &[]);
        let err = read_mcap(&bytes, McapLimits::default()).unwrap_err();
        assert!(
            matches!(&err, IngestError::WrongSchema { schema_encoding, .. } if schema_encoding == "jsonschema"),
            "{err}"
        );
        let bytes = custom(None, step_schema(), "json", "/x", &[]);
        assert!(matches!(read_mcap(&bytes, McapLimits::default()), Err(IngestError::WrongSchema { .. })));
        let bytes = custom(None, ("other.Step", PROTOBUF, b""), PROTOBUF, STEP_TOPIC, &[]);
        let err = read_mcap(&bytes, McapLimits::default()).unwrap_err();
        assert!(matches!(&err, IngestError::WrongSchema { schema_name, .. } if schema_name == "other.Step"), "{err}");
        let bytes = custom(None, (STEP_SCHEMA, PROTOBUF, b"garbage"), PROTOBUF, STEP_TOPIC, &[]);
        assert!(matches!(read_mcap(&bytes, McapLimits::default()), Err(IngestError::IncompatibleSchema { .. })));
    }

    #[test]
    fn reports_undecodable_messages_and_invalid_steps() {
        let mut messages = encoded_steps(&demo_dataset(1));
        messages[3] = vec![0xff, 0xff, 0xff];
        let bytes = custom(Some(Compression::Zstd), step_schema(), PROTOBUF, STEP_TOPIC, &messages);
        let err = read_mcap(&bytes, McapLimits::default()).unwrap_err();
        assert!(matches!(&err, IngestError::Decode { index: 3, topic, .. } if topic == STEP_TOPIC), "{err}");

        let messages = encoded_steps(&demo_dataset(1));
        let bytes = custom(None, step_schema(), PROTOBUF, STEP_TOPIC, &[messages[0].clone(), messages[2].clone()]);
        let err = read_mcap(&bytes, McapLimits::default()).unwrap_err();
        assert!(matches!(err, IngestError::Dataset(DatasetError::NonContiguous { index: 1, expected: 1, got: 2, .. })));
        let bytes = custom(None, step_schema(), PROTOBUF, STEP_TOPIC, &[]);
        assert_eq!(read_mcap(&bytes, McapLimits::default()), Err(IngestError::Dataset(DatasetError::Empty)));
        let bytes = written(&demo_dataset(2));
        let limits = McapLimits { max_steps: 60, ..McapLimits::default() };
        assert_eq!(read_mcap(&bytes, limits), Err(IngestError::Dataset(DatasetError::TooLarge { limit: 60 })));
    }

    /// A zstd file of wide, constant steps is small; the bound counts what its chunks decode to.
    #[test]
    fn compressed_wide_steps_are_bounded_by_their_decoded_size() {
        let d = demo_dataset(1);
        let steps: Vec<Step> = crate::steps_from_dataset(&d)
            .into_iter()
            .map(|mut s| {
                s.observation = vec![0.0; 4096];
                s.next_observation = vec![0.0; 4096];
                s
            })
            .collect();
        let messages: Vec<Vec<u8>> = steps.iter().map(|s| s.encode_to_vec()).collect();
        let bytes = custom(Some(Compression::Zstd), step_schema(), PROTOBUF, STEP_TOPIC, &messages);
        let log_prob = if d.behavior_log_probs.is_some() { 8 } else { 0 };
        let episode = 4 + d.episode_ids[0].len() + 8;
        let decoded = steps.len() * (4 * (2 * 4096 + d.action_dim + 1) + 2 + log_prob) + episode + 8;
        assert!(bytes.len() * 50 < decoded, "{} bytes of file for {decoded} decoded", bytes.len());
        let limits = McapLimits { max_dataset_bytes: decoded - 1, ..McapLimits::default() };
        let err = read_mcap(&bytes, limits).unwrap_err();
        let last = steps.len() - 1;
        assert!(
            matches!(err, IngestError::Dataset(DatasetError::DecodedTooLarge { index, reached, .. })
                if index == last && reached == decoded),
            "{err}"
        );
        let limits = McapLimits { max_dataset_bytes: decoded, ..McapLimits::default() };
        assert_eq!(read_mcap(&bytes, limits).unwrap().dataset.len(), steps.len());
    }

    /// Every truncation and byte flip must give an error (or, where the damage is harmless, a
    /// valid dataset), never a panic, for compressed and uncompressed chunks.
    #[test]
    fn hostile_bytes_never_panic() {
        let d = demo_dataset(1);
        let files = [written(&d), custom(None, step_schema(), PROTOBUF, STEP_TOPIC, &encoded_steps(&d))];
        for bytes in &files {
            let n = bytes.len();
            let stride = (n / 300).max(1);
            for cut in (0..n).step_by(stride).chain([n - 1]) {
                let err = read_mcap(&bytes[..cut], McapLimits::default()).unwrap_err();
                assert!(matches!(err, IngestError::Corrupt { .. }), "cut at {cut}: {err}");
            }
            for (k, pos) in (0..n).step_by(stride).enumerate() {
                let mut damaged = bytes.clone();
                damaged[pos] ^= [0x01, 0x80, 0xff][k % 3];
                if let Ok(read) = read_mcap(&damaged, McapLimits::default()) {
                    assert_eq!(read.dataset.len(), d.len(), "flip at {pos}");
                }
            }
        }
    }

    #[test]
    fn a_record_overrunning_an_uncompressed_chunk_is_corrupt() {
        let d = demo_dataset(1);
        let mut bytes = custom(None, step_schema(), PROTOBUF, STEP_TOPIC, &encoded_steps(&d));
        // The first record inside the first chunk follows the chunk header (opcode, length, 4 × u64/u32 fields, "" compression).
        let chunk = bytes.iter().position(|&b| b == 0x06).unwrap();
        let first_inner = chunk + 9 + 8 + 8 + 8 + 4 + 4 + 8;
        bytes[first_inner + 1..first_inner + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
        let err = read_mcap(&bytes, McapLimits::default()).unwrap_err();
        assert!(matches!(&err, IngestError::Corrupt { reason, .. } if reason.contains("overruns")), "{err}");
    }

    #[test]
    fn write_rejects_malformed_datasets() {
        let mut d = demo_dataset(1);
        d.rewards.pop();
        let err = write_mcap(&d, &BTreeMap::new(), Cursor::new(Vec::new())).unwrap_err();
        assert!(matches!(err, IngestError::MalformedDataset(_)), "{err}");
    }

    fn shared_data(task: &str) -> Vec<u8> {
        let root = std::env::var("OPE_SHARED_DATA")
            .unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data").into());
        let path = format!("{root}/{task}/dataset.mcap");
        std::fs::read(&path).unwrap_or_else(|e| panic!("{path}: {e}"))
    }

    /// The development datasets (`OPE_SHARED_DATA`, by default the `shared/data` folder beside the checkout;
    /// `docs/data-format.md#development-tasks` lists them).
    #[test]
    #[ignore = "reads the shared development datasets (about 20 MB)"]
    fn reads_the_shared_datasets() {
        for (task, steps, obs_dim, act_dim, terminal_episodes) in
            [("Pendulum-v1", 40_000, 3, 1, 0), ("Hopper-v5", 160_142, 11, 3, 101)]
        {
            let start = std::time::Instant::now();
            let read = read_mcap(&shared_data(task), McapLimits::default()).unwrap();
            eprintln!("{task}: {} steps in {:?}", read.dataset.len(), start.elapsed());
            let d = &read.dataset;
            assert_eq!((d.len(), d.observation_dim, d.action_dim, d.episode_count()), (steps, obs_dim, act_dim, 200));
            let ends: Vec<_> = (0..200).map(|e| d.episode_end(e)).collect();
            let terminal = ends.iter().filter(|e| **e == Some(ope_core::EpisodeEnd::Terminal)).count();
            let truncated = ends.iter().filter(|e| **e == Some(ope_core::EpisodeEnd::Truncated)).count();
            assert_eq!((terminal, truncated), (terminal_episodes, 200 - terminal_episodes), "{task}");
            assert_eq!(d.terminals.iter().filter(|&&t| t).count(), terminal_episodes);
            assert_eq!(d.episode_ids[..3], ["0", "1", "2"]);
            assert!(d.behavior_log_probs.is_some());
            assert_eq!(read.metadata["steps"], steps.to_string());
            assert_eq!(read.metadata["env_id"], task);
        }
    }
}
