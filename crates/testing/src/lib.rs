//! Test support shared by the workspace's crates; a dev-dependency only.
#![deny(missing_docs)]

use proptest::test_runner::Config;

/// The proptest settings of a property test: `default_cases` cases in the default run, unless
/// `PROPTEST_CASES` asks for more (a long run); failures are kept as named regression tests, not
/// as files beside the source.
pub fn proptest_config(default_cases: u32) -> Config {
    let mut config = Config::default();
    if std::env::var_os("PROPTEST_CASES").is_none() {
        config.cases = default_cases;
    }
    config.failure_persistence = None;
    config
}

/// The variable naming the Postgres server that tests which run on both backends use: the URL of
/// a server whose user may create databases (`.ci/run` starts one and sets it).
pub const POSTGRES_VARIABLE: &str = "BRIDGE_OPE_TEST_POSTGRES";

/// The URL of a new, empty database on the server of [`POSTGRES_VARIABLE`], named so that no
/// other test of this or another run uses it (left on the server: CI's is thrown away with its
/// machine); `None` when the variable is unset or empty.
pub async fn fresh_postgres_database() -> Option<String> {
    use sqlx::{ConnectOptions, Connection};
    use std::sync::atomic::{AtomicU32, Ordering};
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let server = std::env::var(POSTGRES_VARIABLE).ok().filter(|s| !s.is_empty())?;
    let unique = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros();
    let name = format!("ope_test_{}_{unique}_{}", std::process::id(), NEXT.fetch_add(1, Ordering::Relaxed));
    let options: sqlx::postgres::PgConnectOptions =
        server.parse().unwrap_or_else(|e| panic!("{POSTGRES_VARIABLE} is not a Postgres URL: {e}"));
    let mut admin = options.connect().await.expect("connect to the test Postgres server");
    sqlx::query(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}"))).execute(&mut admin).await.unwrap();
    admin.close().await.unwrap();
    let mut url = options.database(&name).to_url_lossy();
    url.set_query(None);
    Some(url.to_string())
}
