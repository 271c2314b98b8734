//! Logged steps in, validated [`ope_core::Dataset`] out.
//!
//! - [`StepsBuilder`] validates `ope.v1.Step` messages one at a time (from an MCAP file or a gRPC
//!   stream): fixed dimensions, finite values, contiguous episodes, terminal only at the end,
//!   `next_observation` resolved from the following step, log-probabilities on all steps or none;
//! - [`read_mcap`] decodes an MCAP file of Step messages (zstd or lz4 chunks) and its
//!   `ope.dataset` metadata, with errors that say what is wrong and where, never a panic;
//! - [`read_npz`] reads the arrays of the D4RL/Minari transition layout from an NPZ file, and
//!   [`read_hdf5`] from an HDF5 file (D4RL's own format, read by a pure-Rust decoder);
//! - [`write_mcap`] writes a dataset by the project's MCAP convention, and
//!   [`steps_from_dataset`] turns one back into Steps for streaming.
//!
//! ```
//! use std::collections::BTreeMap;
//! use ope_ingest::{read_mcap, steps_from_dataset, write_mcap, McapLimits, StepsBuilder};
//! use ope_proto::v1::Step;
//!
//! let mut builder = StepsBuilder::new(1000);
//! for t in 0..3 {
//!     builder.push(Step {
//!         episode_id: "0".into(),
//!         t,
//!         observation: vec![t as f32],
//!         action: vec![0.5],
//!         reward: 1.0,
//!         truncated: t == 2,
//!         next_observation: if t == 2 { vec![3.0] } else { vec![] }, // else: the next step's
//!         ..Default::default()
//!     })?;
//! }
//! let dataset = builder.finish()?;
//! assert_eq!(dataset.next_observations, vec![1.0, 2.0, 3.0]);
//!
//! let mut file = std::io::Cursor::new(Vec::new());
//! let metadata = BTreeMap::from([("name".to_string(), "demo".to_string())]);
//! write_mcap(&dataset, &metadata, &mut file)?;
//! let read = read_mcap(file.get_ref(), McapLimits::default())?;
//! assert_eq!(read.dataset, dataset);
//! assert_eq!(read.metadata, metadata);
//! assert_eq!(steps_from_dataset(&dataset)[0].next_observation, vec![1.0]);
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```
#![deny(missing_docs)]

mod builder;
mod error;
#[cfg(test)]
mod fuzz;
mod hdf5;
mod mcap_io;
mod npz;
mod schema;
mod transitions;

pub use builder::{steps_from_dataset, StepsBuilder};
pub use error::IngestError;
pub use hdf5::{read_hdf5, HDF5_MAGIC};
pub use mcap_io::{read_mcap, write_mcap, IngestedMcap, McapLimits, DATASET_METADATA, STEP_SCHEMA, STEP_TOPIC};
pub use npz::{read_npz, NpzLimits};
