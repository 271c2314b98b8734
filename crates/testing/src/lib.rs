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
