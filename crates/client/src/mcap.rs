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
