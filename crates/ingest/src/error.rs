use ope_core::DatasetError;
use thiserror::Error;

/// Why an MCAP or NPZ file could not be turned into a dataset, or a dataset into an MCAP file.
///
/// Every variant says what was wrong and where (byte offset, message index, channel), so that the
/// message can be returned to the user unchanged.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum IngestError {
    /// The bytes are not a well-formed MCAP file: truncated, a bad magic, a CRC mismatch, a
    /// record that does not parse or overruns its container.
    #[error("the MCAP file is truncated or corrupt: {reason} (detected after reading {offset} of {len} bytes)")]
    Corrupt {
        /// Bytes consumed when the problem was detected: the faulty record starts at or before it.
        offset: usize,
        /// Size of the file.
        len: usize,
        /// What the MCAP decoder reported.
        reason: String,
    },
    /// No channel carries `ope.v1.Step` messages.
    #[error("no channel with schema `ope.v1.Step` (schema encoding `protobuf`, message encoding `protobuf`); found channels: {found}")]
    NoStepChannel {
        /// The channels of the file, with their schema and encodings, or `none`.
        found: String,
    },
    /// A channel meant to carry steps (schema `ope.v1.Step`, or topic `/ope/steps`) has the wrong
    /// schema name or encodings.
    #[error("channel {channel_id} (topic `{topic}`) has schema `{schema_name}` with schema encoding `{schema_encoding}` and message encoding `{message_encoding}`; steps need schema `ope.v1.Step`, schema encoding `protobuf` and message encoding `protobuf`")]
    WrongSchema {
        /// Channel id.
        channel_id: u16,
        /// Channel topic.
        topic: String,
        /// Schema name found.
        schema_name: String,
        /// Schema encoding found.
        schema_encoding: String,
        /// Message encoding found.
        message_encoding: String,
    },
    /// The channel's schema data (a `FileDescriptorSet`) does not describe a compatible
    /// `ope.v1.Step`.
    #[error("channel {channel_id} (topic `{topic}`): the schema data is not a compatible `ope.v1.Step` descriptor: {reason}")]
    IncompatibleSchema {
        /// Channel id.
        channel_id: u16,
        /// Channel topic.
        topic: String,
        /// What does not match.
        reason: String,
    },
    /// A message on a Step channel is not a valid protobuf `ope.v1.Step`.
    #[error("message {index} (channel {channel_id}, topic `{topic}`) does not decode as `ope.v1.Step`: {reason}")]
    Decode {
        /// 0-based index of the message among all messages of the file.
        index: usize,
        /// Channel id.
        channel_id: u16,
        /// Channel topic.
        topic: String,
        /// What the protobuf decoder reported.
        reason: String,
    },
    /// The bytes are not a readable NPZ (zip) archive.
    #[error("the NPZ file is not a readable zip archive: {reason}")]
    NpzArchive {
        /// What the zip reader reported.
        reason: String,
    },
    /// An array of an NPZ dataset decompresses to more than the limit.
    #[error("NPZ array `{name}` is more than {limit} bytes uncompressed")]
    NpzArrayTooLarge {
        /// The array's name in the archive (without `.npy`).
        name: String,
        /// The limit, in bytes.
        limit: usize,
    },
    /// An array of an NPZ dataset is missing, or of the wrong type or shape.
    #[error("NPZ array `{name}` {reason}")]
    NpzArray {
        /// The array's name in the archive (without `.npy`).
        name: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The bytes are not a readable HDF5 file.
    #[error("the HDF5 file cannot be read: {reason}")]
    Hdf5File {
        /// What the HDF5 decoder reported.
        reason: String,
    },
    /// A dataset of an HDF5 file is missing, too large, or of the wrong type or shape.
    #[error("HDF5 dataset `{name}` {reason}")]
    Hdf5Dataset {
        /// Its path in the file (`observations`, `infos/action_log_probs`).
        name: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The steps decode but do not form a valid dataset.
    #[error(transparent)]
    Dataset(#[from] DatasetError),
    /// The dataset to write has columns of inconsistent lengths.
    #[error("the dataset to write is malformed: {0}")]
    MalformedDataset(String),
    /// Writing the MCAP file failed (I/O or encoder error).
    #[error("could not write the MCAP file: {0}")]
    Write(String),
}
