//! `ope.v1.DatasetService`: upload, inspect and delete logged datasets.

use std::collections::BTreeMap;

use futures::StreamExt;
use ope_core::DatasetStats;
use ope_ingest::StepsBuilder;
use ope_proto::v1::{self as pb, dataset_service_server::DatasetService, upload_dataset_request::Payload};
use ope_store::{DatasetId, NewDataset, RequestKey};
use prost::Message;
use sha2::{Digest, Sha256};
use tonic::{Request, Response, Status, Streaming};

use crate::spill::SpillFile;
use crate::{auth, convert, ApiError, AppState};

/// The dataset service over the shared application state.
pub struct Datasets {
    pub(crate) state: AppState,
}

/// The payload of an upload as it arrives: a file's bytes spilled to disk (decoded once whole),
/// or steps decoded one by one.
enum Body {
    Mcap(SpillFile),
    Npz(SpillFile),
    Hdf5(SpillFile),
    Steps(Box<StepsBuilder>),
}

impl Datasets {
    async fn upload(
        &self,
        mut stream: Streaming<pb::UploadDatasetRequest>,
        created_by: Option<String>,
    ) -> Result<pb::Dataset, ApiError> {
        let limits = &self.state.limits;
        let header = match stream.next().await {
            Some(Ok(pb::UploadDatasetRequest { payload: Some(Payload::Header(h)) })) => h,
            Some(Ok(_)) => return Err(ApiError::invalid("payload", "the first message of an upload must be a header")),
            Some(Err(status)) => return Err(ApiError::client_stream(&status, 0, limits.max_message_bytes)),
            None => return Err(ApiError::invalid("payload", "the upload stream is empty; send a header first")),
        };
        let request_id = convert::request_id("header.request_id", &header.request_id)?;
        // What a retry repeats exactly: the header without its id (metadata in key order), then
        // the MCAP bytes or each step, whatever the message boundaries.
        let mut digest = Sha256::new();
        let mut sorted_metadata: Vec<(&String, &String)> = header.metadata.iter().collect();
        sorted_metadata.sort();
        let bare_header =
            pb::DatasetHeader { request_id: String::new(), metadata: Default::default(), ..header.clone() };
        digest.update(bare_header.encode_length_delimited_to_vec());
        for (key, value) in sorted_metadata {
            digest.update((key.len() as u64).to_le_bytes());
            digest.update(key);
            digest.update((value.len() as u64).to_le_bytes());
            digest.update(value);
        }
        let mut body = match pb::DatasetFormat::try_from(header.format) {
            Ok(pb::DatasetFormat::Mcap) => Body::Mcap(SpillFile::create(&limits.spill_dir)?),
            Ok(pb::DatasetFormat::Npz) => Body::Npz(SpillFile::create(&limits.spill_dir)?),
            Ok(pb::DatasetFormat::Hdf5) => Body::Hdf5(SpillFile::create(&limits.spill_dir)?),
            Ok(pb::DatasetFormat::Steps) => Body::Steps(Box::new(
                StepsBuilder::new(limits.max_dataset_steps).with_max_bytes(limits.max_dataset_bytes),
            )),
            _ => {
                return Err(ApiError::invalid(
                    "header.format",
                    "must be DATASET_FORMAT_MCAP, DATASET_FORMAT_STEPS, DATASET_FORMAT_NPZ or DATASET_FORMAT_HDF5",
                ))
            }
        };
        let mut message_index = 0usize;
        let mut received = 0usize;
        while let Some(message) = stream.next().await {
            message_index += 1;
            let message = message.map_err(|s| ApiError::client_stream(&s, message_index, limits.max_message_bytes))?;
            // Both formats count: a Step stream is no cheaper to hold than an MCAP file.
            received += match &message.payload {
                Some(Payload::McapChunk(chunk) | Payload::NpzChunk(chunk) | Payload::Hdf5Chunk(chunk)) => chunk.len(),
                Some(Payload::Steps(batch)) => batch.encoded_len(),
                _ => 0,
            };
            if received > limits.max_upload_bytes {
                return Err(ApiError::UploadTooLarge {
                    index: message_index,
                    received,
                    limit: limits.max_upload_bytes,
                });
            }
            match (&mut body, message.payload) {
                (Body::Mcap(file), Some(Payload::McapChunk(chunk)))
                | (Body::Npz(file), Some(Payload::NpzChunk(chunk)))
                | (Body::Hdf5(file), Some(Payload::Hdf5Chunk(chunk))) => {
                    digest.update(&chunk);
                    file.append(&chunk)?;
                }
                (Body::Steps(builder), Some(Payload::Steps(batch))) => {
                    for step in batch.steps {
                        digest.update(step.encode_length_delimited_to_vec());
                        builder.push(step)?;
                    }
                }
                (_, Some(Payload::Header(_))) => {
                    return Err(ApiError::invalid("payload", format!("message {message_index}: a second header")));
                }
                (Body::Mcap(_), _) => {
                    return Err(ApiError::invalid(
                        "payload",
                        format!("message {message_index}: expected mcap_chunk for DATASET_FORMAT_MCAP"),
                    ));
                }
                (Body::Npz(_), _) => {
                    return Err(ApiError::invalid(
                        "payload",
                        format!("message {message_index}: expected npz_chunk for DATASET_FORMAT_NPZ"),
                    ));
                }
                (Body::Hdf5(_), _) => {
                    return Err(ApiError::invalid(
                        "payload",
                        format!("message {message_index}: expected hdf5_chunk for DATASET_FORMAT_HDF5"),
                    ));
                }
                (Body::Steps(_), _) => {
                    return Err(ApiError::invalid(
                        "payload",
                        format!("message {message_index}: expected steps for DATASET_FORMAT_STEPS"),
                    ));
                }
            }
        }

        let (max_steps, max_dataset_bytes) = (limits.max_dataset_steps, limits.max_dataset_bytes);
        let (dataset, mut metadata, stats) = tokio::task::spawn_blocking(move || -> Result<_, ApiError> {
            let (dataset, metadata) = match body {
                Body::Mcap(file) => file.decode(|bytes| {
                    let limits = ope_ingest::McapLimits { max_steps, max_dataset_bytes, ..Default::default() };
                    let ingested = ope_ingest::read_mcap(bytes, limits)?;
                    Ok((ingested.dataset, ingested.metadata))
                })?,
                Body::Npz(file) => file.decode(|bytes| {
                    let limits =
                        ope_ingest::NpzLimits { max_steps, max_array_bytes: max_dataset_bytes, max_dataset_bytes };
                    Ok((ope_ingest::read_npz(bytes, limits)?, BTreeMap::new()))
                })?,
                Body::Hdf5(file) => file.decode(|bytes| {
                    let limits =
                        ope_ingest::NpzLimits { max_steps, max_array_bytes: max_dataset_bytes, max_dataset_bytes };
                    Ok((ope_ingest::read_hdf5(bytes, limits)?, BTreeMap::new()))
                })?,
                Body::Steps(builder) => (builder.finish()?, BTreeMap::new()),
            };
            // A pass over every column: off the async threads too.
            let stats = DatasetStats::compute(&dataset);
            Ok((dataset, metadata, stats))
        })
        .await
        .map_err(|e| ApiError::Internal(format!("decoding task failed: {e}")))??;

        if let Some(expected) = header.expected_steps {
            if dataset.len() as u64 != expected {
                return Err(ApiError::invalid(
                    "header.expected_steps",
                    format!("the upload holds {} steps, the header announced {expected}", dataset.len()),
                ));
            }
        }
        let request = request_id.map(|request_id| RequestKey { request_id, digest: hex::encode(digest.finalize()) });
        metadata.extend(header.metadata);
        let name =
            non_empty(header.name).or_else(|| metadata.get("name").cloned()).unwrap_or_else(|| "unnamed".to_string());
        let description =
            non_empty(header.description).or_else(|| metadata.get("description").cloned()).unwrap_or_default();
        let record = self
            .state
            .store
            .insert_dataset(NewDataset {
                name,
                description,
                metadata,
                dataset: &dataset,
                stats: &stats,
                created_by,
                request,
            })
            .await?;
        tracing::info!(dataset = %record.id, steps = stats.steps, episodes = stats.episodes, "dataset stored");
        Ok(convert::dataset(&record))
    }
}

fn non_empty(s: String) -> Option<String> {
    (!s.trim().is_empty()).then_some(s)
}

#[tonic::async_trait]
impl DatasetService for Datasets {
    async fn upload_dataset(
        &self,
        request: Request<Streaming<pb::UploadDatasetRequest>>,
    ) -> Result<Response<pb::Dataset>, Status> {
        let created_by = auth::caller(&request).map(|p| p.name);
        Ok(Response::new(self.upload(request.into_inner(), created_by).await?))
    }

    async fn get_dataset(&self, request: Request<pb::GetDatasetRequest>) -> Result<Response<pb::Dataset>, Status> {
        let record = self.state.store.get_dataset(DatasetId(request.into_inner().id)).await.map_err(ApiError::from)?;
        Ok(Response::new(convert::dataset(&record)))
    }

    async fn list_datasets(
        &self,
        request: Request<pb::ListDatasetsRequest>,
    ) -> Result<Response<pb::ListDatasetsResponse>, Status> {
        let r = request.into_inner();
        let after = convert::page_token(&r.page_token)?.map(DatasetId);
        let (records, next) =
            self.state.store.list_datasets(convert::page_size(r.page_size), after).await.map_err(ApiError::from)?;
        Ok(Response::new(pb::ListDatasetsResponse {
            datasets: records.iter().map(convert::dataset).collect(),
            next_page_token: next.map(|id| id.0.to_string()).unwrap_or_default(),
        }))
    }

    async fn delete_dataset(
        &self,
        request: Request<pb::DeleteDatasetRequest>,
    ) -> Result<Response<pb::DeleteDatasetResponse>, Status> {
        let only_own = auth::only_own(&request);
        let r = request.into_inner();
        self.state.store.delete_dataset(DatasetId(r.id), r.force, only_own.as_deref()).await.map_err(ApiError::from)?;
        self.state.forget_dataset(DatasetId(r.id));
        Ok(Response::new(pb::DeleteDatasetResponse {}))
    }
}
