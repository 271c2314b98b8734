//! Tests that run the `bridge-ope` binary as real processes: kill -9 durability, the client
//! commands' `--json` output and exit statuses, and trace export. One test binary for both, since each links the
//! whole service.

mod json_output;
mod kill9;
mod otlp;
mod process;
mod shared_queue;
