//! Datasets in D4RL's own format: the transition arrays of [`crate::read_npz`] as datasets of an
//! HDF5 file (`observations`, `actions`, `rewards`, `next_observations`, `terminals`, optional
//! `timeouts` and `infos/action_log_probs` or `behavior_log_probs`), as h5py writes them:
//! contiguous or chunked, gzip or shuffle filtered, flags as h5py's bool enum or integers.
//! Read by `hdf5-reader`, a pure-Rust decoder (no libhdf5).

use hdf5_reader::{Datatype, Hdf5File};
use ope_core::Dataset;

use crate::transitions::{Array, TransitionArrays};
use crate::{IngestError, NpzLimits};

/// The first eight bytes of every HDF5 file (whose superblock is at offset 0).
pub const HDF5_MAGIC: &[u8] = b"\x89HDF\r\n\x1a\n";

fn dataset_error(name: &str, reason: impl std::fmt::Display) -> IngestError {
    IngestError::Hdf5Dataset { name: name.to_string(), reason: reason.to_string() }
}

fn not_found(e: &hdf5_reader::error::Error) -> bool {
    match e {
        hdf5_reader::error::Error::DatasetNotFound(_) | hdf5_reader::error::Error::GroupNotFound(_) => true,
        hdf5_reader::error::Error::Context { source, .. } => not_found(source),
        _ => false,
    }
}

/// The dataset `name` as `f64` values, or `None` when the file has none; at most
/// `limits.max_array_bytes` of it are decoded.
fn read_dataset(file: &Hdf5File, name: &str, limits: &NpzLimits) -> Result<Option<Array>, IngestError> {
    let dataset = match file.dataset(name) {
        Ok(d) => d,
        Err(e) if not_found(&e) => return Ok(None),
        Err(e) => return Err(dataset_error(name, format!("cannot be read: {e}"))),
    };
    let bytes = dataset.raw_byte_len().map_err(|e| dataset_error(name, format!("cannot be read: {e}")))?;
    if bytes > limits.max_array_bytes {
        return Err(dataset_error(name, format!("is {bytes} bytes, past the limit of {}", limits.max_array_bytes)));
    }
    let shape = dataset.shape().to_vec();
    let decode = |e: hdf5_reader::error::Error| dataset_error(name, format!("does not decode: {e}"));
    let values: Vec<f64> = match dataset.dtype() {
        Datatype::FloatingPoint { size: 4, .. } => {
            dataset.read_array::<f32>().map_err(decode)?.iter().map(|&v| v.into()).collect()
        }
        Datatype::FloatingPoint { size: 8, .. } => {
            dataset.read_array::<f64>().map_err(decode)?.iter().copied().collect()
        }
        Datatype::FixedPoint { size: 1, signed: false, .. } => {
            dataset.read_array::<u8>().map_err(decode)?.iter().map(|&v| v.into()).collect()
        }
        Datatype::FixedPoint { size: 1, signed: true, .. } => {
            dataset.read_array::<i8>().map_err(decode)?.iter().map(|&v| v.into()).collect()
        }
        Datatype::FixedPoint { size: 4, signed: true, .. } => {
            dataset.read_array::<i32>().map_err(decode)?.iter().map(|&v| v.into()).collect()
        }
        Datatype::FixedPoint { size: 8, signed: true, .. } => {
            dataset.read_array::<i64>().map_err(decode)?.iter().map(|&v| v as f64).collect()
        }
        // h5py's bool: an enum of one byte, FALSE = 0 and TRUE = 1.
        Datatype::Enum { base, .. } if matches!(base.as_ref(), Datatype::FixedPoint { size: 1, .. }) => {
            dataset.read_raw_bytes().map_err(decode)?.iter().map(|&b| f64::from(b != 0)).collect()
        }
        other => {
            return Err(dataset_error(
                name,
                format!("has type {other:?}; expected float32/float64, or bool/int8/uint8/int32/int64 for flags"),
            ))
        }
    };
    Ok(Some(Array { values, shape }))
}

/// Reads an HDF5 file of the D4RL transition layout (see the module docs) within `limits`.
pub fn read_hdf5(bytes: &[u8], limits: NpzLimits) -> Result<Dataset, IngestError> {
    let file = Hdf5File::from_bytes(bytes).map_err(|e| IngestError::Hdf5File { reason: e.to_string() })?;
    let required = |name: &str| -> Result<Array, IngestError> {
        read_dataset(&file, name, &limits)?.ok_or_else(|| {
            dataset_error(
                name,
                "is missing (a D4RL file holds observations, actions, rewards, next_observations and terminals)",
            )
        })
    };
    let arrays = TransitionArrays {
        observations: required("observations")?,
        actions: required("actions")?,
        rewards: required("rewards")?,
        next_observations: required("next_observations")?,
        terminals: required("terminals")?,
        timeouts: read_dataset(&file, "timeouts", &limits)?,
        log_probs: match read_dataset(&file, "infos/action_log_probs", &limits)? {
            Some(a) => Some(("infos/action_log_probs", a)),
            None => read_dataset(&file, "behavior_log_probs", &limits)?.map(|a| ("behavior_log_probs", a)),
        },
    };
    arrays.into_dataset(limits.max_steps, limits.max_dataset_bytes, &|name, reason| dataset_error(name, reason))
}

#[cfg(test)]
mod tests {
    use super::*;

    const HDF5: &[u8] = include_bytes!("../fixtures/d4rl_small.hdf5");
    const NPZ: &[u8] = include_bytes!("../fixtures/d4rl_small.npz");

    #[test]
    fn an_h5py_file_reads_to_the_dataset_its_npz_twin_does() {
        assert!(HDF5.starts_with(HDF5_MAGIC));
        let from_hdf5 = read_hdf5(HDF5, NpzLimits::default()).unwrap();
        let from_npz = crate::read_npz(NPZ, NpzLimits::default()).unwrap();
        assert_eq!(from_hdf5, from_npz);
        // A terminal at row 19, a timeout at row 44, the rest cut at the end of the file.
        assert_eq!((from_hdf5.len(), from_hdf5.episode_count()), (60, 3));
        assert_eq!(from_hdf5.episode_offsets, vec![0, 20, 45, 60]);
        assert!(from_hdf5.terminals[19] && from_hdf5.truncations[44] && from_hdf5.truncations[59]);
        assert!(from_hdf5.behavior_log_probs.as_ref().is_some_and(|p| p.len() == 60));
    }

    #[test]
    fn what_is_not_a_d4rl_file_is_refused_naming_the_dataset() {
        let e = read_hdf5(b"not hdf5", NpzLimits::default()).unwrap_err().to_string();
        assert!(e.starts_with("the HDF5 file cannot be read"), "{e}");
        let e = read_hdf5(&HDF5[..HDF5.len() / 3], NpzLimits::default()).unwrap_err().to_string();
        assert!(e.contains("HDF5"), "{e}");
        let small = NpzLimits { max_array_bytes: 500, ..NpzLimits::default() };
        let e = read_hdf5(HDF5, small).unwrap_err().to_string();
        assert_eq!(e, "HDF5 dataset `observations` is 720 bytes, past the limit of 500");
        let few = NpzLimits { max_steps: 10, ..NpzLimits::default() };
        assert!(read_hdf5(HDF5, few).is_err());
    }
}
