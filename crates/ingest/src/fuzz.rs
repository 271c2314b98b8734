//! Property tests of the decoders against hostile input (RELIABILITY.md, "Fuzzing"): whatever
//! bytes or steps come in, [`read_mcap`] and [`StepsBuilder`] return a typed error or a dataset
//! that writes back and reads again unchanged; they never panic, never run past a deadline and
//! never make one allocation larger than their limits allow.
//!
//! The default run is short; `PROPTEST_CASES=N` sets the cases of every property for a long run.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::collections::BTreeMap;
use std::io::Cursor;
use std::time::Duration;

use mcap::records::MessageHeader;
use mcap::{Compression, WriteOptions};
use ope_core::{Dataset, DatasetError};
use ope_proto::v1::Step;
use proptest::prelude::*;
use proptest::sample::Index;
use prost::Message;

use crate::{read_mcap, steps_from_dataset, write_mcap, IngestError, IngestedMcap, McapLimits, StepsBuilder};

/// Forwards to the system allocator and remembers, per thread, the largest single request, so a
/// property can check that a decoder never asks for more than its limits allow.
struct LargestAllocation;

thread_local! {
    static LARGEST: Cell<usize> = const { Cell::new(0) };
}

fn note(size: usize) {
    // `try_with`: the allocator also runs while a thread's locals are torn down.
    let _ = LARGEST.try_with(|largest| largest.set(largest.get().max(size)));
}

// SAFETY: every call is forwarded unchanged to `System`.
unsafe impl GlobalAlloc for LargestAllocation {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note(layout.size());
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note(new_size);
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: LargestAllocation = LargestAllocation;

/// Longest one decode may take before the property calls it a hang (debug build, busy machine).
const DEADLINE: Duration = Duration::from_secs(20);

/// Runs `work` on its own thread and returns its result with the largest single allocation it
/// made; panics, naming `what`, when it does not return within [`DEADLINE`].
fn bounded<T: Send + 'static>(what: &str, work: impl FnOnce() -> T + Send + 'static) -> (T, usize) {
    let (sender, receiver) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        LARGEST.with(|largest| largest.set(0));
        let result = work();
        let _ = sender.send((result, LARGEST.with(Cell::get)));
    });
    match receiver.recv_timeout(DEADLINE) {
        Ok(answer) => answer,
        Err(std::sync::mpsc::RecvTimeoutError::Timeout) => panic!("{what} did not return within {DEADLINE:?}"),
        // The worker panicked: its message is already printed; fail the case with it.
        Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => panic!("{what} panicked"),
    }
}

/// The limits the MCAP properties read with: small, so that exceeding them is cheap to reach.
const LIMITS: McapLimits = McapLimits { max_steps: 500, max_record_bytes: 256 << 10, max_dataset_bytes: 4 << 30 };

/// The most one read of `len` bytes under [`LIMITS`] may ask for at once: buffers of a record
/// or a chunk (up to the record limit, or the file's size for the pre-pass over uncompressed
/// chunks, each at most doubled as a vector grows) and the dataset's columns, which cannot hold
/// more than the decompressed records.
fn allocation_bound(len: usize) -> usize {
    4 * LIMITS.max_record_bytes.max(len) + (1 << 16)
}

/// Reads `bytes` under [`LIMITS`] within the deadline and the allocation bound.
fn read_checked(bytes: Vec<u8>) -> Result<IngestedMcap, IngestError> {
    let len = bytes.len();
    let (result, largest) = bounded("read_mcap", move || read_mcap(&bytes, LIMITS));
    assert!(largest <= allocation_bound(len), "read_mcap of {len} bytes allocated {largest} bytes at once");
    result
}

fn written(read: &IngestedMcap) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    write_mcap(&read.dataset, &read.metadata, &mut out).expect("a decoded dataset is well-formed");
    out.into_inner()
}

/// An accepted file writes back and reads again as the same dataset and metadata.
fn assert_round_trips(read: &IngestedMcap) {
    let again = read_mcap(&written(read), McapLimits { max_steps: read.dataset.len(), ..LIMITS });
    assert_eq!(again.as_ref(), Ok(read), "a decoded file did not read back the same after writing");
}

/// Finite values, either sign, from subnormal to the largest.
fn finite_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        3 => -100.0f32..100.0,
        1 => prop::num::f32::NORMAL | prop::num::f32::SUBNORMAL | prop::num::f32::ZERO,
    ]
}

/// Valid episodes: widths fixed by the first step, `t = 0, 1, …`, `next_observation` given or
/// left to the next step (always given on the last), terminal only at the end, log-probabilities
/// on every step or none.
fn valid_steps() -> impl Strategy<Value = Vec<Step>> {
    (1usize..5, 1usize..4, prop::collection::vec(1usize..6, 1..5), any::<bool>()).prop_flat_map(
        |(obs_dim, act_dim, lengths, with_log_probs)| {
            let total: usize = lengths.iter().sum();
            let row = (
                prop::collection::vec(finite_f32(), obs_dim),
                prop::collection::vec(finite_f32(), act_dim),
                finite_f32(),
                prop::collection::vec(finite_f32(), obs_dim),
                any::<(bool, bool, bool)>(),
                -50.0f64..0.0,
            );
            prop::collection::vec(row, total).prop_map(move |rows| {
                let mut rows = rows.into_iter();
                let mut steps = Vec::new();
                for (episode, &length) in lengths.iter().enumerate() {
                    for t in 0..length {
                        let (observation, action, reward, next, (give_next, terminal, truncated), log_prob) =
                            rows.next().expect("one row per step");
                        let last = t + 1 == length;
                        steps.push(Step {
                            episode_id: format!("episode-{episode}"),
                            t: t as u32,
                            observation,
                            action,
                            reward,
                            next_observation: if give_next || last { next } else { Vec::new() },
                            terminal: last && terminal,
                            truncated: last && truncated,
                            behavior_log_prob: with_log_probs.then_some(log_prob),
                        });
                    }
                }
                steps
            })
        },
    )
}

fn build(steps: impl IntoIterator<Item = Step>, max_steps: usize) -> Result<Dataset, DatasetError> {
    let mut builder = StepsBuilder::new(max_steps);
    for step in steps {
        builder.push(step)?;
    }
    builder.finish()
}

fn valid_dataset() -> impl Strategy<Value = Dataset> {
    valid_steps().prop_map(|steps| build(steps, usize::MAX).expect("valid steps build"))
}

/// How a test file is written: by [`write_mcap`] (zstd, with a summary) or by hand with small
/// chunks of each compression, so that mutations meet several chunks and uncompressed records.
#[derive(Debug, Clone, Copy)]
enum FileLayout {
    Written,
    SmallChunks(Option<Compression>),
}

fn file_layout() -> impl Strategy<Value = FileLayout> {
    prop_oneof![
        Just(FileLayout::Written),
        Just(FileLayout::SmallChunks(None)),
        Just(FileLayout::SmallChunks(Some(Compression::Zstd))),
        Just(FileLayout::SmallChunks(Some(Compression::Lz4))),
    ]
}

fn mcap_file(dataset: &Dataset, layout: FileLayout) -> Vec<u8> {
    let metadata = BTreeMap::from([("name".to_string(), "fuzz".to_string())]);
    let mut out = Cursor::new(Vec::new());
    match layout {
        FileLayout::Written => write_mcap(dataset, &metadata, &mut out).unwrap(),
        FileLayout::SmallChunks(compression) => {
            let mut writer =
                WriteOptions::new().compression(compression).chunk_size(Some(256)).create(&mut out).unwrap();
            let schema =
                writer.add_schema(crate::STEP_SCHEMA, "protobuf", ope_proto::STEP_FILE_DESCRIPTOR_SET).unwrap();
            let channel = writer.add_channel(schema, crate::STEP_TOPIC, "protobuf", &BTreeMap::new()).unwrap();
            for (i, step) in steps_from_dataset(dataset).iter().enumerate() {
                let header = MessageHeader {
                    channel_id: channel,
                    sequence: i as u32,
                    log_time: i as u64,
                    publish_time: i as u64,
                };
                writer.write_to_known_channel(&header, &step.encode_to_vec()).unwrap();
            }
            writer.finish().unwrap();
        }
    }
    out.into_inner()
}

/// Where the top-level records of an MCAP file start (after the 8-byte magic), as far as their
/// length fields can be followed.
fn record_starts(bytes: &[u8]) -> Vec<usize> {
    let mut starts = Vec::new();
    let mut at = 8;
    while let Some(len) = bytes.get(at + 1..at + 9).map(|b| u64::from_le_bytes(b.try_into().unwrap())) {
        starts.push(at);
        match usize::try_from(len).ok().and_then(|len| (at + 9).checked_add(len)) {
            Some(next) if next <= bytes.len() => at = next,
            _ => break,
        }
    }
    starts
}

/// Length-like values a hostile file may claim.
fn huge() -> impl Strategy<Value = u64> {
    prop_oneof![
        Just(u64::MAX),
        Just(u64::MAX / 2),
        Just(1 << 40),
        Just(1 << 32),
        Just(u64::from(u32::MAX)),
        Just(LIMITS.max_record_bytes as u64 + 1),
        any::<u64>(),
    ]
}

/// One damage done to a file.
#[derive(Debug, Clone)]
enum Mutation {
    FlipBits {
        at: Index,
        mask: u8,
    },
    Truncate {
        at: Index,
    },
    Insert {
        at: Index,
        bytes: Vec<u8>,
    },
    Remove {
        at: Index,
        len: usize,
    },
    /// Copies a span to another place: whole records appear twice or out of order.
    Duplicate {
        from: Index,
        len: usize,
        to: Index,
    },
    /// Overwrites the length field of a top-level record.
    RecordLength {
        record: Index,
        value: u64,
    },
    /// Overwrites eight bytes inside a record (chunk sizes, string and map lengths, counts).
    FieldU64 {
        record: Index,
        offset: usize,
        value: u64,
    },
    /// The same with four bytes (string and array length prefixes).
    FieldU32 {
        record: Index,
        offset: usize,
        value: u32,
    },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<Index>(), 1u8..=255).prop_map(|(at, mask)| Mutation::FlipBits { at, mask }),
        any::<Index>().prop_map(|at| Mutation::Truncate { at }),
        (any::<Index>(), prop::collection::vec(any::<u8>(), 1..32))
            .prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        (any::<Index>(), 1usize..64).prop_map(|(at, len)| Mutation::Remove { at, len }),
        (any::<Index>(), 1usize..256, any::<Index>()).prop_map(|(from, len, to)| Mutation::Duplicate { from, len, to }),
        (any::<Index>(), huge()).prop_map(|(record, value)| Mutation::RecordLength { record, value }),
        (any::<Index>(), 0usize..64, huge()).prop_map(|(record, offset, value)| Mutation::FieldU64 {
            record,
            offset,
            value
        }),
        (any::<Index>(), 0usize..64, huge()).prop_map(|(record, offset, value)| Mutation::FieldU32 {
            record,
            offset,
            value: value as u32
        }),
    ]
}

fn overwrite(bytes: &mut [u8], at: usize, value: &[u8]) {
    let end = (at + value.len()).min(bytes.len());
    if at < end {
        bytes[at..end].copy_from_slice(&value[..end - at]);
    }
}

fn apply(bytes: &mut Vec<u8>, mutation: &Mutation) {
    if bytes.is_empty() {
        return;
    }
    let n = bytes.len();
    let record_field = |record: &Index, offset: usize| {
        let starts = record_starts(bytes);
        // Past the opcode and the length: into the record's body.
        (!starts.is_empty()).then(|| starts[record.index(starts.len())] + 9 + offset)
    };
    match mutation {
        Mutation::FlipBits { at, mask } => bytes[at.index(n)] ^= mask,
        Mutation::Truncate { at } => bytes.truncate(at.index(n)),
        Mutation::Insert { at, bytes: inserted } => {
            let at = at.index(n + 1);
            bytes.splice(at..at, inserted.iter().copied());
        }
        Mutation::Remove { at, len } => {
            let at = at.index(n);
            bytes.drain(at..(at + len).min(n));
        }
        Mutation::Duplicate { from, len, to } => {
            let from = from.index(n);
            let span = bytes[from..(from + len).min(n)].to_vec();
            let to = to.index(n + 1);
            bytes.splice(to..to, span);
        }
        Mutation::RecordLength { record, value } => {
            if let Some(at) = record_field(record, 0) {
                overwrite(bytes, at - 8, &value.to_le_bytes());
            }
        }
        Mutation::FieldU64 { record, offset, value } => {
            if let Some(at) = record_field(record, *offset) {
                overwrite(bytes, at, &value.to_le_bytes());
            }
        }
        Mutation::FieldU32 { record, offset, value } => {
            if let Some(at) = record_field(record, *offset) {
                overwrite(bytes, at, &value.to_le_bytes());
            }
        }
    }
}

const MCAP_MAGIC: &[u8] = b"\x89MCAP0\r\n";

proptest! {
    #![proptest_config(ope_testing::proptest_config(256))]

    /// Any finite dataset written by `write_mcap` reads back identically, in every chunk layout.
    #[test]
    fn valid_files_round_trip(dataset in valid_dataset(), layout in file_layout()) {
        let read = read_checked(mcap_file(&dataset, layout)).expect("a valid file reads");
        prop_assert_eq!(&read.dataset, &dataset);
        assert_round_trips(&read);
    }

    /// Arbitrary bytes, with and without the MCAP magic at both ends, never panic or hang.
    #[test]
    fn arbitrary_bytes_are_refused_or_round_trip(
        body in prop::collection::vec(any::<u8>(), 0..4096),
        magic_front in any::<bool>(),
        magic_back in any::<bool>(),
    ) {
        let mut bytes = Vec::new();
        if magic_front { bytes.extend_from_slice(MCAP_MAGIC) }
        bytes.extend_from_slice(&body);
        if magic_back { bytes.extend_from_slice(MCAP_MAGIC) }
        if let Ok(read) = read_checked(bytes) {
            assert_round_trips(&read);
        }
    }

    /// Valid files damaged one to four times (flips, cuts, spans inserted, removed or repeated,
    /// length fields set huge) give an error or a dataset that round-trips.
    #[test]
    fn mutated_files_are_refused_or_round_trip(
        dataset in valid_dataset(),
        layout in file_layout(),
        mutations in prop::collection::vec(mutation(), 1..5),
    ) {
        let mut bytes = mcap_file(&dataset, layout);
        for mutation in &mutations {
            apply(&mut bytes, mutation);
        }
        if let Ok(read) = read_checked(bytes) {
            assert_round_trips(&read);
        }
    }
}

/// Values a hostile client may send: mostly finite, sometimes NaN or infinite.
fn any_f32() -> impl Strategy<Value = f32> {
    prop_oneof![
        12 => finite_f32(),
        1 => Just(f32::NAN),
        1 => Just(f32::INFINITY),
        1 => Just(f32::NEG_INFINITY),
    ]
}

/// A field that mostly keeps to the `usual` width, sometimes drifts or is empty, and now and then
/// is wide (plain values there: generating thousands of mixed ones dominated the run time).
fn values_around(usual: usize) -> impl Strategy<Value = Vec<f32>> {
    prop_oneof![
        24 => prop::collection::vec(any_f32(), usual),
        2 => prop::collection::vec(any_f32(), 0..5),
        1 => prop::collection::vec(-100.0f32..100.0, 1000..3000),
    ]
}

/// Where a hostile step claims to be: mostly the next `t` of the current episode or the start of
/// a new one, sometimes anywhere.
#[derive(Debug, Clone)]
enum Placement {
    Continue,
    NewEpisode,
    Anywhere { episode: &'static str, t: u32 },
}

fn placement() -> impl Strategy<Value = Placement> {
    prop_oneof![
        6 => Just(Placement::Continue),
        2 => Just(Placement::NewEpisode),
        1 => (prop::sample::select(vec!["e0", "e1", "e2", ""]), prop_oneof![4 => 0u32..4, 1 => any::<u32>()])
            .prop_map(|(episode, t)| Placement::Anywhere { episode, t }),
    ]
}

/// Step sequences as a hostile or careless client sends them: NaN and infinities, widths that
/// change, empty and wide fields, gaps, interleaved and reopened episodes, terminals in the
/// middle, log-probabilities on some steps only.
fn hostile_steps() -> impl Strategy<Value = Vec<Step>> {
    (1usize..4, 1usize..3).prop_flat_map(|(obs_dim, act_dim)| {
        let next_observation = prop_oneof![2 => Just(Vec::new()), 3 => values_around(obs_dim)];
        let log_prob = prop_oneof![
            4 => (-50.0f64..0.0).prop_map(Some),
            1 => Just(None),
            1 => prop::sample::select(vec![Some(f64::NAN), Some(f64::INFINITY), Some(f64::NEG_INFINITY)]),
        ];
        let step = (
            placement(),
            values_around(obs_dim),
            values_around(act_dim),
            any_f32(),
            next_observation,
            prop::bool::weighted(0.1),
            prop::bool::weighted(0.2),
            log_prob,
        );
        prop::collection::vec(step, 0..24).prop_map(|raw| {
            let (mut episode, mut t) = (0usize, 0u32);
            let mut steps = Vec::with_capacity(raw.len());
            for (i, (place, observation, action, reward, next_observation, terminal, truncated, log_prob)) in
                raw.into_iter().enumerate()
            {
                let (episode_id, step_t) = match place {
                    Placement::Continue if i > 0 => {
                        t = t.wrapping_add(1);
                        (format!("e{episode}"), t)
                    }
                    Placement::Continue | Placement::NewEpisode => {
                        episode += usize::from(i > 0);
                        t = 0;
                        (format!("e{episode}"), 0)
                    }
                    Placement::Anywhere { episode, t } => (episode.to_string(), t),
                };
                steps.push(Step {
                    episode_id,
                    t: step_t,
                    observation,
                    action,
                    reward,
                    next_observation,
                    terminal,
                    truncated,
                    behavior_log_prob: log_prob,
                });
            }
            steps
        })
    })
}

/// Pushes `steps` one by one, keeping those the builder accepts: a refused step leaves it as it was.
fn push_all(steps: Vec<Step>, max_steps: usize) -> (Result<Dataset, DatasetError>, Vec<Step>) {
    let mut builder = StepsBuilder::new(max_steps);
    let mut accepted = Vec::new();
    for step in steps {
        match builder.push(step.clone()) {
            Ok(()) => accepted.push(step),
            Err(e) => assert!(!e.to_string().is_empty(), "an error without a message"),
        }
        assert_eq!(builder.len(), accepted.len(), "a refused step changed the builder");
    }
    (builder.finish(), accepted)
}

proptest! {
    #![proptest_config(ope_testing::proptest_config(256))]

    /// Any step sequence gives a typed error per refused step and, if anything was accepted in a
    /// consistent shape, a finite dataset holding exactly the accepted steps, which goes back to
    /// the same steps and through an MCAP file unchanged.
    #[test]
    fn hostile_steps_build_exactly_the_accepted_ones(
        steps in hostile_steps(),
        max_steps in prop_oneof![3 => Just(usize::MAX), 1 => 1usize..8],
    ) {
        let input_bytes: usize = steps.iter().map(|s| 4 * (s.observation.len() + s.action.len() + s.next_observation.len())).sum();
        let ((result, accepted), largest) = bounded("StepsBuilder", move || push_all(steps, max_steps));
        // Columns at most double their contents as they grow.
        prop_assert!(largest <= 4 * input_bytes + (1 << 16), "{largest} bytes at once for {input_bytes} bytes of steps");
        prop_assert!(accepted.len() <= max_steps);
        let dataset = match result {
            Ok(dataset) => dataset,
            Err(e) => {
                prop_assert!(!e.to_string().is_empty());
                return Ok(());
            }
        };
        let values = dataset.observations.iter().chain(&dataset.actions).chain(&dataset.next_observations);
        prop_assert!(values.chain(&dataset.rewards).all(|x| x.is_finite()));
        let out = steps_from_dataset(&dataset);
        prop_assert_eq!(out.len(), accepted.len());
        for (i, (got, sent)) in out.iter().zip(&accepted).enumerate() {
            let expected_next = if sent.next_observation.is_empty() {
                &accepted[i + 1].observation
            } else {
                &sent.next_observation
            };
            prop_assert_eq!(&got.next_observation, expected_next, "step {}", i);
            prop_assert_eq!(got, &Step { next_observation: got.next_observation.clone(), ..sent.clone() }, "step {}", i);
        }
        prop_assert_eq!(build(out, usize::MAX), Ok(dataset.clone()));
        let read = IngestedMcap { dataset, metadata: BTreeMap::new() };
        assert_round_trips(&read);
    }
}

/// An MCAP record that claims a terabyte is refused before anything that size is allocated.
#[test]
fn a_record_claiming_a_terabyte_is_refused_before_allocating() {
    let dataset = small_dataset();
    for layout in [FileLayout::Written, FileLayout::SmallChunks(None)] {
        let file = mcap_file(&dataset, layout);
        for (k, start) in record_starts(&file).into_iter().enumerate() {
            let mut damaged = file.clone();
            damaged[start + 1..start + 9].copy_from_slice(&(1u64 << 40).to_le_bytes());
            let err = read_checked(damaged).unwrap_err();
            assert!(matches!(err, IngestError::Corrupt { .. }), "{layout:?}, record {k}: {err}");
        }
    }
}

/// A Step whose packed observation claims more bytes than the message holds is a decode error,
/// not an allocation of the claimed size.
#[test]
fn a_step_claiming_a_huge_observation_is_refused_before_allocating() {
    // Field 3 (observation), wire type 2, length 2⁴⁰ as a varint, then four bytes of floats.
    let mut message = vec![(3 << 3) | 2];
    let mut len = 1u64 << 40;
    while len >= 0x80 {
        message.push((len as u8) | 0x80);
        len >>= 7;
    }
    message.push(len as u8);
    message.extend_from_slice(&1.0f32.to_le_bytes());
    let mut out = Cursor::new(Vec::new());
    let mut writer = WriteOptions::new().create(&mut out).unwrap();
    let schema = writer.add_schema(crate::STEP_SCHEMA, "protobuf", ope_proto::STEP_FILE_DESCRIPTOR_SET).unwrap();
    let channel = writer.add_channel(schema, crate::STEP_TOPIC, "protobuf", &BTreeMap::new()).unwrap();
    let header = MessageHeader { channel_id: channel, sequence: 0, log_time: 0, publish_time: 0 };
    writer.write_to_known_channel(&header, &message).unwrap();
    writer.finish().unwrap();
    drop(writer);
    let err = read_checked(out.into_inner()).unwrap_err();
    assert!(matches!(err, IngestError::Decode { index: 0, .. }), "{err}");
}

fn small_dataset() -> Dataset {
    let steps = (0..3).map(|t| Step {
        episode_id: "e".into(),
        t,
        observation: vec![t as f32],
        action: vec![0.0],
        next_observation: vec![t as f32 + 1.0],
        ..Default::default()
    });
    build(steps, usize::MAX).unwrap()
}

/// Regression (found by `mutated_files_are_refused_or_round_trip`): the mcap parser reserved the
/// length a string claims before reading it, so a 1.8 kB file whose chunk's compression string
/// claimed 4 GiB allocated 4 GiB. Every string-bearing record is now checked first.
#[test]
fn a_string_claiming_gigabytes_is_refused_before_allocating() {
    use mcap::records::op;
    // Where each record's first string length sits in its body.
    let first_string = |opcode: u8| match opcode {
        op::HEADER | op::METADATA => Some(0),
        op::SCHEMA => Some(2),
        op::CHANNEL => Some(4),
        op::CHUNK => Some(28),
        op::METADATA_INDEX => Some(16),
        _ => None,
    };
    let mut refused = 0;
    for layout in [FileLayout::Written, FileLayout::SmallChunks(None)] {
        let file = mcap_file(&small_dataset(), layout);
        for start in record_starts(&file) {
            let Some(offset) = first_string(file[start]) else { continue };
            let mut damaged = file.clone();
            damaged[start + 9 + offset..start + 13 + offset].copy_from_slice(&u32::MAX.to_le_bytes());
            let err = read_checked(damaged).unwrap_err();
            assert!(matches!(err, IngestError::Corrupt { .. }), "record 0x{:02x}: {err}", file[start]);
            refused += 1;
        }
    }
    assert!(refused >= 8, "{refused} records checked");
}

/// Regression: the mcap parser sliced an attachment's CRC without checking that the record
/// holds it, and panicked on an attachment that ends less than 4 bytes after its data.
#[test]
fn an_attachment_without_room_for_its_crc_is_corrupt_not_a_panic() {
    let file = mcap_file(&small_dataset(), FileLayout::Written);
    // log time, create time, empty name and media type, no data, then 2 of the CRC's 4 bytes.
    let mut body = vec![0u8; 16 + 4 + 4 + 8];
    body.extend_from_slice(&[0, 0]);
    let mut attachment = vec![mcap::records::op::ATTACHMENT];
    attachment.extend_from_slice(&(body.len() as u64).to_le_bytes());
    attachment.extend_from_slice(&body);
    // After the header record, the first of the data section.
    let after_header = record_starts(&file)[1];
    let mut damaged = file.clone();
    damaged.splice(after_header..after_header, attachment);
    let err = read_checked(damaged).unwrap_err();
    assert!(matches!(&err, IngestError::Corrupt { reason, .. } if reason.contains("CRC")), "{err}");
}
