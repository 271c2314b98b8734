//! Datasets as MCAP files in memory, ready for [`Client::upload_mcap`](crate::Client::upload_mcap).

use std::{collections::BTreeMap, io::Cursor};

use ope_core::Dataset;
use ope_ingest::IngestError;

/// Encodes `dataset` as an MCAP file of `ope.v1.Step` messages, with `metadata` as its
/// `ope.dataset` record (`name` and `description` name the dataset when the upload does not).
pub fn mcap_bytes(dataset: &Dataset, metadata: &BTreeMap<String, String>) -> Result<Vec<u8>, IngestError> {
    let mut out = Cursor::new(Vec::new());
    ope_ingest::write_mcap(dataset, metadata, &mut out)?;
    Ok(out.into_inner())
}

/// Converts an NPZ file of the D4RL/Minari transition arrays (see [`ope_ingest::read_npz`]) into
/// an MCAP file of `ope.v1.Step` messages, with `metadata` as its `ope.dataset` record; the same
/// checks as an upload, with default limits. Returns the MCAP bytes and the dataset.
pub fn mcap_from_npz(npz: &[u8], metadata: &BTreeMap<String, String>) -> Result<(Vec<u8>, Dataset), IngestError> {
    let dataset = ope_ingest::read_npz(npz, ope_ingest::NpzLimits::default())?;
    Ok((mcap_bytes(&dataset, metadata)?, dataset))
}

/// [`mcap_from_npz`] for an HDF5 file of the same arrays, as D4RL stores them (see
/// [`ope_ingest::read_hdf5`]).
pub fn mcap_from_hdf5(hdf5: &[u8], metadata: &BTreeMap<String, String>) -> Result<(Vec<u8>, Dataset), IngestError> {
    let dataset = ope_ingest::read_hdf5(hdf5, ope_ingest::NpzLimits::default())?;
    Ok((mcap_bytes(&dataset, metadata)?, dataset))
}
