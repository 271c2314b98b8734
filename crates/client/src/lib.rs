//! The one async client of bridge-ope, used by the `bridge-ope` commands, the benchmark and the
//! end-to-end tests: uploads (MCAP bytes or `Step` streams), training jobs followed to their end,
//! evaluations of inline policies, listings, and the policy-file format.
//!
//! Every call goes through the generated gRPC stubs, as any other client would; failures are one
//! [`ClientError`], which keeps the service's [`tonic::Status`] where there is one. A service
//! that checks bearer tokens is reached with [`Client::connect_with`] and a token in
//! [`ConnectOptions`]; one over TLS with an `https://` URL and, for a private CA or a client
//! certificate, TLS settings from [`tls::client_config`] in the same options.
//!
//! ```no_run
//! # async fn run() -> Result<(), Box<dyn std::error::Error>> {
//! use ope_client::{policy_message, read_policy, Client};
//! use ope_proto::v1 as pb;
//!
//! let client = Client::connect("http://127.0.0.1:50051").await?;
//! let dataset = client.upload_mcap("lg", "", &std::fs::read("lg.mcap")?).await?;
//! let request = pb::CreateTrainingJobRequest {
//!     dataset_id: dataset.id,
//!     kind: pb::ModelKind::Gaussian as i32,
//!     ..Default::default()
//! };
//! let trained = client.train(request, |job| println!("{:?}", job.progress)).await?;
//! let policy = read_policy("policies/strong.json".as_ref())?;
//! let request = pb::EvaluatePolicyRequest {
//!     model_id: trained.model.id,
//!     policy: Some(policy_message(&policy.name, &policy.policy)),
//!     horizon: 50,
//!     ..Default::default()
//! };
//! let evaluated = client.evaluate(request, |_| {}).await?;
//! println!("{} ± {}", evaluated.estimate.value, evaluated.estimate.standard_error);
//! # Ok(()) }
//! ```
#![deny(missing_docs)]

mod client;
mod error;
mod mcap;
mod policy;
mod policy_file;

/// Loading and checking the PEM files of a TLS connection.
pub use ope_tls as tls;

pub use client::{model_of, Client, ConnectOptions, Credentials, Evaluated, EvaluatedSet, Trained, Transport, Watched};
pub use error::ClientError;
pub use mcap::{mcap_bytes, mcap_from_hdf5, mcap_from_npz};
pub use ope_ingest::HDF5_MAGIC;
pub use policy::{onnx_policy_message, policy_message};
pub use policy_file::{read_policy, LinearPolicyFile, NamedPolicy, PolicyFile, PolicyFileError};
