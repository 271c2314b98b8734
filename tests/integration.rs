//! The integration suites, one module each, in one binary (see `Cargo.toml` for why).

mod auth;
mod bad_input;
mod deploy_files;
mod end_to_end;
mod evaluation_lifecycle;
mod evaluation_queue;
mod fqe_and_dr;
mod health_and_reflection;
mod importance_sampling;
mod job_lifecycle;
mod load;
mod metrics;
mod onnx_policy;
mod policy_set;
mod python_client;
mod readme_grpcurl;
mod sharded;
mod tls;
mod worker_restart;
