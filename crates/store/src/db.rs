use std::path::Path;
use std::str::FromStr;
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use sqlx::any::{AnyConnectOptions, AnyPoolOptions, AnyRow};
use sqlx::migrate::{Migration, MigrationType, Migrator};
use sqlx::sqlite::SqliteConnectOptions;
use sqlx::{Any, AnyConnection, AnyPool, AssertSqlSafe, ConnectOptions, Row, SqlSafeStr, Transaction};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::StoreError;

/// Page size used when a caller asks for 0 items.
pub const DEFAULT_PAGE_SIZE: u32 = 50;
/// Largest page any `list_*` call returns.
pub const MAX_PAGE_SIZE: u32 = 1000;

/// One migration: version, description, SQL.
type EmbeddedMigration = (i64, &'static str, &'static str);

/// The migrations of each backend, embedded at compile time: `migrations/sqlite/` and
/// `migrations/postgres/`, the same versions and descriptions, each leaving the same schema in its
/// dialect. Versions and descriptions follow the sqlx file naming (`<version>_<description>.sql`),
/// so the sqlx CLI sees the same history. (`sqlx::migrate!` would do this, but it needs sqlx's
/// `macros` feature, which builds SQLite a second time for the proc-macro host.)
const SQLITE_MIGRATIONS: &[EmbeddedMigration] = &[
    (1, "init", include_str!("../../../migrations/sqlite/0001_init.sql")),
    (2, "dataset_evaluations", include_str!("../../../migrations/sqlite/0002_dataset_evaluations.sql")),
    (3, "created_by", include_str!("../../../migrations/sqlite/0003_created_by.sql")),
    (4, "request_ids", include_str!("../../../migrations/sqlite/0004_request_ids.sql")),
    (5, "evaluation_request_ids", include_str!("../../../migrations/sqlite/0005_evaluation_request_ids.sql")),
    (6, "one_model_per_job", include_str!("../../../migrations/sqlite/0006_one_model_per_job.sql")),
    (7, "evaluation_states", include_str!("../../../migrations/sqlite/0007_evaluation_states.sql")),
    (8, "evaluation_shards", include_str!("../../../migrations/sqlite/0008_evaluation_shards.sql")),
];
const POSTGRES_MIGRATIONS: &[EmbeddedMigration] = &[
    (1, "init", include_str!("../../../migrations/postgres/0001_init.sql")),
    (2, "dataset_evaluations", include_str!("../../../migrations/postgres/0002_dataset_evaluations.sql")),
    (3, "created_by", include_str!("../../../migrations/postgres/0003_created_by.sql")),
    (4, "request_ids", include_str!("../../../migrations/postgres/0004_request_ids.sql")),
    (5, "evaluation_request_ids", include_str!("../../../migrations/postgres/0005_evaluation_request_ids.sql")),
    (6, "one_model_per_job", include_str!("../../../migrations/postgres/0006_one_model_per_job.sql")),
    (7, "evaluation_states", include_str!("../../../migrations/postgres/0007_evaluation_states.sql")),
    (8, "evaluation_shards", include_str!("../../../migrations/postgres/0008_evaluation_shards.sql")),
];

/// The database server behind a [`Store`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// An embedded SQLite file (or `sqlite::memory:`): the default, one machine.
    Sqlite,
    /// A Postgres server, which workers on several machines can share.
    Postgres,
}

impl Backend {
    /// The backend a `Store::open` argument names: a `postgres://` or `postgresql://` URL is
    /// Postgres, anything else a SQLite path or `sqlite:` URL.
    pub fn of(path_or_url: &str) -> Backend {
        if path_or_url.starts_with("postgres://") || path_or_url.starts_with("postgresql://") {
            Backend::Postgres
        } else {
            Backend::Sqlite
        }
    }

    /// `path_or_url` as it may be shown in logs and errors: a URL's password replaced by `***`.
    pub fn redact(path_or_url: &str) -> String {
        let Some((scheme, rest)) = path_or_url.split_once("://") else { return path_or_url.to_owned() };
        let authority_end = rest.find('/').unwrap_or(rest.len());
        match rest[..authority_end].rfind('@').and_then(|at| rest[..at].find(':').map(|colon| (colon, at))) {
            Some((colon, at)) => format!("{scheme}://{}:***{}", &rest[..colon], &rest[at..]),
            None => path_or_url.to_owned(),
        }
    }

    fn migrations(self) -> &'static [EmbeddedMigration] {
        match self {
            Backend::Sqlite => SQLITE_MIGRATIONS,
            Backend::Postgres => POSTGRES_MIGRATIONS,
        }
    }
}

impl std::fmt::Display for Backend {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Backend::Sqlite => "sqlite",
            Backend::Postgres => "postgres",
        })
    }
}

/// The key of the Postgres advisory lock that write transactions take (see
/// [`Store::begin_write`]): "bridge-o" in ASCII, unlikely to meet another application's key.
const POSTGRES_WRITER_LOCK: i64 = 0x6272_6964_6765_2d6f;

/// How hard SQLite makes each commit durable before it answers (`PRAGMA synchronous`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Durability {
    /// `synchronous=NORMAL`, the usual pairing with WAL: a process crash loses nothing committed,
    /// but a power loss or OS crash can lose the last commits (never corrupt the file), since the
    /// WAL is synced only at checkpoints.
    #[default]
    Normal,
    /// `synchronous=FULL`: the WAL is synced at every commit, so an acknowledged write survives a
    /// power loss too; each commit waits for the disk.
    Full,
}

/// Largest size the WAL file is truncated back to after a checkpoint (`PRAGMA journal_size_limit`).
pub const WAL_SIZE_LIMIT_BYTES: u64 = 64 << 20;
/// WAL pages after which a commit checkpoints automatically (`PRAGMA wal_autocheckpoint`).
pub const WAL_AUTOCHECKPOINT_PAGES: u32 = 1000;

/// How [`Store::open`] sets up the pool.
#[derive(Debug, Clone)]
pub struct StoreOptions {
    /// Most pooled connections.
    pub max_connections: u32,
    /// How long a statement waits for another connection's (or process's) write lock: SQLite's
    /// busy timeout, Postgres's `lock_timeout`.
    pub busy_timeout: Duration,
    /// Rows per stored chunk of each dataset column.
    pub chunk_rows: usize,
    /// `synchronous` of every SQLite connection. (A Postgres server's durability is its own
    /// configuration: `synchronous_commit`, `fsync`.)
    pub durability: Durability,
}

impl Default for StoreOptions {
    fn default() -> Self {
        StoreOptions {
            max_connections: 8,
            busy_timeout: Duration::from_secs(10),
            chunk_rows: 16_384,
            durability: Durability::Normal,
        }
    }
}

/// Hears how long each store operation took (the service's metrics implement it; see
/// [`Store::with_observer`]). Called once per public operation, when it returns or is dropped, on
/// the task that ran it: it must be quick and must not block.
pub trait StoreObserver: Send + Sync + 'static {
    /// `operation` (the method's name, e.g. `"claim_job"`) took `elapsed`.
    fn observe(&self, operation: &'static str, elapsed: Duration);
}

/// The observer of a store, if any.
#[derive(Clone, Default)]
struct Observer(Option<Arc<dyn StoreObserver>>);

impl std::fmt::Debug for Observer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(if self.0.is_some() { "Some(StoreObserver)" } else { "None" })
    }
}

/// Times one operation for the store's observer; reports when dropped.
pub(crate) struct Timed<'a> {
    observer: Option<&'a dyn StoreObserver>,
    operation: &'static str,
    started: Instant,
}

impl Drop for Timed<'_> {
    fn drop(&mut self) {
        if let Some(observer) = self.observer {
            observer.observe(self.operation, self.started.elapsed());
        }
    }
}

/// Handle on the database: a connection pool, cheap to clone and share between tasks.
///
/// The pool is sqlx's `Any` pool, so that one body of SQL serves both backends: statements use
/// `$N` placeholders (which SQLite reads too), `IS [NOT] DISTINCT FROM`, and read boolean columns
/// through `CAST(… AS INTEGER)` (the `Any` driver cannot decode SQLite's BOOLEAN declared type).
#[derive(Debug, Clone)]
pub struct Store {
    pub(crate) pool: AnyPool,
    pub(crate) backend: Backend,
    pub(crate) chunk_rows: usize,
    observer: Observer,
    /// One write transaction of this process at a time, taken before a pooled connection: SQLite
    /// has one writer anyway, and writers that waited for its lock while holding connections
    /// could take the whole pool and leave reads waiting seconds for one.
    writers: Arc<Semaphore>,
}

impl Store {
    /// Opens the database and brings its schema up to date. `path_or_url` is a `postgres://`
    /// (or `postgresql://`) URL of an existing database on a Postgres server, or a SQLite file
    /// path or `sqlite:` URL such as `sqlite::memory:` (the file and its parent directory are
    /// created if missing).
    pub async fn open(path_or_url: &str, options: StoreOptions) -> Result<Store, StoreError> {
        if options.chunk_rows == 0 {
            return Err(StoreError::InvalidArgument("chunk_rows must be positive".into()));
        }
        sqlx::any::install_default_drivers();
        let backend = Backend::of(path_or_url);
        let pool = match backend {
            Backend::Sqlite => open_sqlite(path_or_url, &options).await?,
            Backend::Postgres => open_postgres(path_or_url, &options).await?,
        };
        let store = Store {
            pool,
            backend,
            chunk_rows: options.chunk_rows,
            observer: Observer::default(),
            writers: Arc::new(Semaphore::new(1)),
        };
        store.migrate().await?;
        Ok(store)
    }

    /// The backend this store runs on.
    pub fn backend(&self) -> Backend {
        self.backend
    }

    async fn migrate(&self) -> Result<(), StoreError> {
        let migrations = self.backend.migrations();
        let migrator = Migrator::with_migrations(
            migrations
                .iter()
                .map(|&(version, description, sql)| {
                    Migration::new(version, description.into(), MigrationType::Simple, sql.into_sql_str(), false)
                })
                .collect(),
        );
        // Processes opening a fresh SQLite file at once race through the migrations (Postgres
        // serialises them under sqlx's advisory lock): the loser of a race fails on what the
        // winner committed ("table already exists", a duplicate version) and, on retry, finds
        // that migration applied. Each lost race is one more migration applied, so one retry
        // per migration is enough.
        let mut retries = migrations.len();
        loop {
            match migrator.run(&self.pool).await {
                Ok(()) => return Ok(()),
                Err(e) if retries > 0 => {
                    retries -= 1;
                    tracing::debug!(error = %e, "migration failed, retrying");
                }
                Err(e) => return Err(e.into()),
            }
        }
    }

    /// This store (the same pool) with `observer` told the duration of every public operation
    /// of its clones from now on.
    pub fn with_observer(mut self, observer: Arc<dyn StoreObserver>) -> Store {
        self.observer = Observer(Some(observer));
        self
    }

    /// Starts timing `operation` for the observer; the guard reports when dropped.
    pub(crate) fn timed(&self, operation: &'static str) -> Timed<'_> {
        Timed { observer: self.observer.0.as_deref(), operation, started: Instant::now() }
    }

    /// Checks that the database answers.
    pub async fn ping(&self) -> Result<(), StoreError> {
        let _timed = self.timed("ping");
        sqlx::query("SELECT 1").execute(&self.pool).await?;
        Ok(())
    }

    /// Starts a transaction that holds the database's write lock from its first statement, so
    /// that what it reads stays true until it commits, across connections and processes: on
    /// SQLite `BEGIN IMMEDIATE` (a deferred transaction that reads and then writes fails with
    /// SQLITE_BUSY instead of waiting when another writer got in between), on Postgres a
    /// transaction-scoped advisory lock that every such transaction takes, which gives the same
    /// one-writer-at-a-time rule. Job claims need no such lock on Postgres (see
    /// [`Store::claim_job`]); single-statement writes take none on either backend.
    /// This process's writers take turns first ([`Store::writers`]); another process's writer
    /// is waited for up to the busy timeout.
    pub(crate) async fn begin_write(&self) -> Result<WriteTransaction, StoreError> {
        let turn = self.writers.clone().acquire_owned().await.map_err(|_| sqlx::Error::PoolClosed)?;
        let tx = match self.backend {
            Backend::Sqlite => self.pool.begin_with("BEGIN IMMEDIATE").await?,
            Backend::Postgres => {
                let mut tx = self.pool.begin().await?;
                sqlx::query("SELECT pg_advisory_xact_lock($1)").bind(POSTGRES_WRITER_LOCK).execute(&mut *tx).await?;
                tx
            }
        };
        Ok(WriteTransaction { tx, _turn: Some(turn) })
    }

    /// Starts a plain transaction (`BEGIN`) for statements that are safe without the write lock
    /// on Postgres because they lock the rows they change; on SQLite it is [`Store::begin_write`].
    pub(crate) async fn begin_row_locking(&self) -> Result<WriteTransaction, StoreError> {
        match self.backend {
            Backend::Sqlite => self.begin_write().await,
            Backend::Postgres => Ok(WriteTransaction { tx: self.pool.begin().await?, _turn: None }),
        }
    }

    /// `" FOR UPDATE OF {rows} SKIP LOCKED"` on Postgres, for claims that pass over rows of
    /// `rows` (a table or its alias in the query) that another claimer holds; nothing on SQLite
    /// (see [`Store::for_update`]).
    pub(crate) fn skip_locked(&self, rows: &str) -> String {
        match self.backend {
            Backend::Sqlite => String::new(),
            Backend::Postgres => format!(" FOR UPDATE OF {rows} SKIP LOCKED"),
        }
    }

    /// `" FOR UPDATE"` on Postgres, where a transaction that reads a row and then writes on what it
    /// read must lock the row against writers that take no write lock (job claims); nothing on
    /// SQLite, whose write transactions exclude every other writer.
    pub(crate) fn for_update(&self) -> &'static str {
        match self.backend {
            Backend::Sqlite => "",
            Backend::Postgres => " FOR UPDATE",
        }
    }
}

/// A SQLite pool on `path_or_url` with the connection settings of `options`.
async fn open_sqlite(path_or_url: &str, options: &StoreOptions) -> Result<AnyPool, StoreError> {
    let connect = if path_or_url.starts_with("sqlite:") {
        SqliteConnectOptions::from_str(path_or_url)?
    } else {
        SqliteConnectOptions::new().filename(path_or_url)
    };
    let connect = connect.create_if_missing(true);
    if let Some(parent) = Path::new(connect.get_filename()).parent() {
        if !parent.as_os_str().is_empty() {
            tokio::fs::create_dir_all(parent).await.map_err(|e| StoreError::Database(sqlx::Error::Io(e)))?;
        }
    }
    // An in-memory database has no file to name in a URL: its own URL is passed on as it is.
    let in_memory =
        path_or_url.starts_with("sqlite:") && (path_or_url.contains(":memory:") || path_or_url.contains("mode=memory"));
    let url = if in_memory {
        AnyConnectOptions::from_str(path_or_url)?
    } else {
        AnyConnectOptions::from_url(&connect.to_url_lossy())?
    };
    let synchronous = match options.durability {
        Durability::Normal => "NORMAL",
        Durability::Full => "FULL",
    };
    // The `Any` pool connects from a URL, which carries no pragmas: every new connection sets
    // them. The busy timeout comes first, so that switching a fresh file to WAL waits for a
    // concurrent opener's lock.
    let pragmas = format!(
        "PRAGMA busy_timeout = {busy_ms}; PRAGMA foreign_keys = ON; PRAGMA journal_mode = WAL; \
         PRAGMA synchronous = {synchronous}; PRAGMA journal_size_limit = {WAL_SIZE_LIMIT_BYTES}; \
         PRAGMA wal_autocheckpoint = {WAL_AUTOCHECKPOINT_PAGES};",
        busy_ms = options.busy_timeout.as_millis(),
    );
    // Two processes opening a fresh file at once both switch it to WAL, which takes a lock
    // the busy timeout does not wait for: the loser's first connection fails with "database
    // is locked". A few short retries let the winner finish.
    let mut attempt = 0;
    loop {
        let pragmas = pragmas.clone();
        let opened = AnyPoolOptions::new()
            .max_connections(options.max_connections.max(1))
            .after_connect(move |conn, _| {
                let pragmas = pragmas.clone();
                Box::pin(async move {
                    sqlx::raw_sql(AssertSqlSafe(pragmas)).execute(conn).await?;
                    Ok(())
                })
            })
            .connect_with(url.clone())
            .await
            .map_err(StoreError::from);
        match opened {
            Err(e) if e.is_transient() && attempt < OPEN_RETRIES => {
                attempt += 1;
                tracing::debug!(error = %e, attempt, "opening the database: locked, retrying");
                tokio::time::sleep(Duration::from_millis(20 * attempt as u64)).await;
            }
            other => return other,
        }
    }
}

/// A Postgres pool on the database at `url`; `options.busy_timeout` becomes each connection's
/// `lock_timeout`, so that a statement waiting for another writer gives up (transiently) as it
/// would on SQLite.
async fn open_postgres(url: &str, options: &StoreOptions) -> Result<AnyPool, StoreError> {
    let lock_timeout = format!("SET lock_timeout = {}", options.busy_timeout.as_millis().max(1));
    let pool = AnyPoolOptions::new()
        .max_connections(options.max_connections.max(1))
        .after_connect(move |conn, _| {
            let lock_timeout = lock_timeout.clone();
            Box::pin(async move {
                sqlx::raw_sql(AssertSqlSafe(lock_timeout)).execute(conn).await?;
                Ok(())
            })
        })
        .connect(url)
        .await?;
    Ok(pool)
}

/// A transaction of [`Store::begin_write`] (holding the database's write lock and this process's
/// writer turn) or [`Store::begin_row_locking`] until it commits or is dropped (rolled back).
pub(crate) struct WriteTransaction {
    tx: Transaction<'static, Any>,
    _turn: Option<OwnedSemaphorePermit>,
}

impl WriteTransaction {
    pub(crate) async fn commit(self) -> Result<(), StoreError> {
        Ok(self.tx.commit().await?)
    }

    #[cfg(test)]
    pub(crate) async fn rollback(self) -> Result<(), StoreError> {
        Ok(self.tx.rollback().await?)
    }
}

impl std::ops::Deref for WriteTransaction {
    type Target = AnyConnection;

    fn deref(&self) -> &AnyConnection {
        &self.tx
    }
}

impl std::ops::DerefMut for WriteTransaction {
    fn deref_mut(&mut self) -> &mut AnyConnection {
        &mut self.tx
    }
}

/// A boolean column read through `CAST(… AS INTEGER)` (see [`Store`]).
pub(crate) fn flag(row: &AnyRow, column: &str) -> Result<bool, StoreError> {
    Ok(row.try_get::<i64, _>(column)? != 0)
}

/// Retries of a first connection that found a fresh file locked by another process's start.
const OPEN_RETRIES: u32 = 5;

/// Now, in unix milliseconds.
pub(crate) fn now_ms() -> i64 {
    let since = SystemTime::now().duration_since(UNIX_EPOCH).unwrap_or_default();
    i64::try_from(since.as_millis()).unwrap_or(i64::MAX)
}

/// A duration in milliseconds, saturating.
pub(crate) fn duration_ms(d: Duration) -> i64 {
    i64::try_from(d.as_millis()).unwrap_or(i64::MAX)
}

/// The page size to query: `requested`, 0 meaning the default, capped at [`MAX_PAGE_SIZE`].
pub(crate) fn page_size(requested: u32) -> i64 {
    let n = if requested == 0 { DEFAULT_PAGE_SIZE } else { requested.min(MAX_PAGE_SIZE) };
    i64::from(n)
}

/// Splits `rows` fetched with `LIMIT size + 1` into a page and the cursor of the next one.
pub(crate) fn paginate<T, I>(mut rows: Vec<T>, size: i64, id: impl Fn(&T) -> I) -> (Vec<T>, Option<I>) {
    let size = size as usize;
    if rows.len() > size {
        rows.truncate(size);
        let next = rows.last().map(id);
        (rows, next)
    } else {
        (rows, None)
    }
}

/// Converts a stored non-negative integer, or reports which column was corrupt.
pub(crate) fn to_usize(value: i64, what: &str) -> Result<usize, StoreError> {
    usize::try_from(value).map_err(|_| StoreError::Corrupt(format!("{what} is {value}")))
}

#[cfg(test)]
mod tests {
    use sqlx::sqlite::SqlitePool;

    use super::*;

    /// Writers of one process wait for their turn without a pooled connection, so reads find one
    /// however many writers queue (before the turn, each waiting writer held a connection for up
    /// to the busy timeout, and a read behind them waited as long).
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn queued_writers_leave_connections_for_reads() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ope.db");
        let options = StoreOptions { max_connections: 2, busy_timeout: Duration::from_secs(20), ..Default::default() };
        let store = Store::open(path.to_str().unwrap(), options).await.unwrap();
        let held = store.begin_write().await.unwrap();
        let waiting: Vec<_> = (0..4)
            .map(|_| {
                let store = store.clone();
                tokio::spawn(async move { store.begin_write().await.map(drop) })
            })
            .collect();
        tokio::time::sleep(Duration::from_millis(200)).await;
        // Far below the busy timeout a waiting writer would have held the connection for.
        let read = tokio::time::timeout(Duration::from_secs(5), store.ping()).await;
        assert!(matches!(read, Ok(Ok(()))), "a read waited behind queued writers: {read:?}");
        held.commit().await.unwrap();
        for writer in waiting {
            writer.await.unwrap().unwrap();
        }
    }

    #[tokio::test]
    async fn open_creates_parent_dir_and_pings() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("nested/deeper/ope.db");
        let store = Store::open(path.to_str().unwrap(), StoreOptions::default()).await.unwrap();
        store.ping().await.unwrap();
        assert!(path.exists());
        let mode: String = sqlx::query_scalar("PRAGMA journal_mode").fetch_one(&store.pool).await.unwrap();
        assert_eq!(mode, "wal");
        let fk: i64 = sqlx::query_scalar("PRAGMA foreign_keys").fetch_one(&store.pool).await.unwrap();
        assert_eq!(fk, 1);
        // Reopening an up-to-date file is a no-op.
        drop(store);
        Store::open(path.to_str().unwrap(), StoreOptions::default()).await.unwrap().ping().await.unwrap();
    }

    #[tokio::test]
    async fn the_durability_setting_and_wal_bounds_take_effect_on_every_connection() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ope.db");
        for (durability, expected) in [(Durability::Normal, 1), (Durability::Full, 2)] {
            let options = StoreOptions { durability, max_connections: 2, ..Default::default() };
            let store = Store::open(path.to_str().unwrap(), options).await.unwrap();
            // Two connections held at once: the pragmas are per connection.
            let mut first = store.pool.acquire().await.unwrap();
            let mut second = store.pool.acquire().await.unwrap();
            for conn in [&mut first, &mut second] {
                let synchronous: i64 = sqlx::query_scalar("PRAGMA synchronous").fetch_one(&mut **conn).await.unwrap();
                assert_eq!(synchronous, expected, "{durability:?}");
                let limit: i64 = sqlx::query_scalar("PRAGMA journal_size_limit").fetch_one(&mut **conn).await.unwrap();
                assert_eq!(limit, WAL_SIZE_LIMIT_BYTES as i64);
                let pages: i64 = sqlx::query_scalar("PRAGMA wal_autocheckpoint").fetch_one(&mut **conn).await.unwrap();
                assert_eq!(pages, i64::from(WAL_AUTOCHECKPOINT_PAGES));
            }
        }
    }

    #[tokio::test]
    async fn concurrent_opens_of_a_fresh_file_both_succeed() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("ope.db");
        let path = path.to_str().unwrap();
        let (a, b) =
            tokio::join!(Store::open(path, StoreOptions::default()), Store::open(path, StoreOptions::default()));
        a.unwrap().ping().await.unwrap();
        b.unwrap().ping().await.unwrap();
    }

    /// A version-1 file keeps its evaluations, their ids and the id counter through versions 2 and 7
    /// (which rebuild the table), and its evaluations read as succeeded.
    #[tokio::test]
    async fn evaluations_migrate_to_name_their_dataset() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v1.db");
        let connect = SqliteConnectOptions::new().filename(&path).create_if_missing(true).foreign_keys(true);
        let pool = SqlitePool::connect_with(connect).await.unwrap();
        let (version, description, sql) = SQLITE_MIGRATIONS[0];
        let first = Migration::new(version, description.into(), MigrationType::Simple, sql.into_sql_str(), false);
        Migrator::with_migrations(vec![first]).run(&pool).await.unwrap();
        for statement in [
            "INSERT INTO datasets (name, description, metadata_json, stats_json, observation_dim, action_dim, steps, \
             episodes, has_behavior_log_probs, size_bytes, created_at) VALUES ('d', '', '{}', '{}', 1, 1, 1, 1, 0, 1, 0)",
            "INSERT INTO jobs (dataset_id, name, kind, config_json, seed, validation_fraction, state, created_at, \
             updated_at) VALUES (1, 'j', 'gaussian', '{}', 0, 0.1, 'succeeded', 0, 0)",
            "INSERT INTO models (job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, \
             metrics_json, created_at) VALUES (1, 1, 'm', 'gaussian', 1, 1, '{}', '{}', 0)",
            "INSERT INTO evaluations (model_id, request_json, result_json, created_at) VALUES (1, 'a', '1', 5), \
             (1, 'b', '2', 6), (1, 'c', '3', 7)",
            "DELETE FROM evaluations WHERE id = 3",
        ] {
            sqlx::query(sqlx::AssertSqlSafe(statement)).execute(&pool).await.unwrap();
        }
        pool.close().await;

        let store = Store::open(path.to_str().unwrap(), StoreOptions::default()).await.unwrap();
        let kept = store.get_evaluation(crate::EvaluationId(2)).await.unwrap();
        assert_eq!((kept.dataset_id.0, kept.model_id.map(|m| m.0), kept.request_json.as_str()), (1, Some(1), "b"));
        assert_eq!(kept.created_at, 6);
        assert_eq!((kept.state, kept.result_json.as_deref()), (crate::EvaluationState::Succeeded, Some("2")));
        let fresh = crate::test_support::finished_evaluation(
            &store,
            crate::EvaluationSubject::Dataset(kept.dataset_id),
            "{}",
            "{}",
            None,
        )
        .await
        .unwrap();
        assert_eq!(fresh.id.0, 4, "the deleted evaluation's id 3 is not handed out again");
    }

    /// A version-5 file at `path` holding one dataset and one job, with a model per entry of
    /// `models` for that job.
    async fn version_5_with_models(path: &Path, models: usize) {
        let connect = SqliteConnectOptions::new().filename(path).create_if_missing(true).foreign_keys(true);
        let pool = SqlitePool::connect_with(connect).await.unwrap();
        let first_five = SQLITE_MIGRATIONS[..5]
            .iter()
            .map(|&(v, d, sql)| Migration::new(v, d.into(), MigrationType::Simple, sql.into_sql_str(), false))
            .collect();
        Migrator::with_migrations(first_five).run(&pool).await.unwrap();
        let rows = [
            "INSERT INTO datasets (name, description, metadata_json, stats_json, observation_dim, action_dim, steps, \
             episodes, has_behavior_log_probs, size_bytes, created_at) VALUES ('d', '', '{}', '{}', 1, 1, 1, 1, 0, 1, 0)",
            "INSERT INTO jobs (dataset_id, name, kind, config_json, seed, validation_fraction, state, created_at, \
             updated_at) VALUES (1, 'j', 'gaussian', '{}', 0, 0.1, 'succeeded', 0, 0)",
        ];
        let model = "INSERT INTO models (job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, \
                     metrics_json, created_at) VALUES (1, 1, 'm', 'gaussian', 1, 1, '{}', '{}', 0)";
        for statement in rows.into_iter().chain(std::iter::repeat_n(model, models)) {
            sqlx::query(sqlx::AssertSqlSafe(statement)).execute(&pool).await.unwrap();
        }
        pool.close().await;
    }

    /// Version 6 makes one model per job a rule of the schema; a file that breaks it is refused
    /// with the constraint named and left as it was, and opens once it is repaired.
    #[tokio::test]
    async fn a_second_model_of_a_job_is_refused_by_the_schema() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("v5.db");
        version_5_with_models(&path, 2).await;
        let err = Store::open(path.to_str().unwrap(), StoreOptions::default()).await.unwrap_err();
        assert!(matches!(err, StoreError::Migrate(_)), "{err}");
        assert!(err.to_string().contains("UNIQUE constraint failed: models.job_id"), "{err}");
        let pool = SqlitePool::connect_with(SqliteConnectOptions::new().filename(&path)).await.unwrap();
        let version: i64 =
            sqlx::query_scalar("SELECT MAX(version) FROM _sqlx_migrations").fetch_one(&pool).await.unwrap();
        let models: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM models").fetch_one(&pool).await.unwrap();
        assert_eq!((version, models), (5, 2), "the failed migration changed nothing");
        sqlx::query("DELETE FROM models WHERE id = 2").execute(&pool).await.unwrap();
        pool.close().await;

        let store = Store::open(path.to_str().unwrap(), StoreOptions::default()).await.unwrap();
        let second = "INSERT INTO models (job_id, dataset_id, name, kind, observation_dim, action_dim, config_json, \
                      metrics_json, created_at) VALUES (1, 1, 'again', 'gaussian', 1, 1, '{}', '{}', 0)";
        let refused = sqlx::query(second).execute(&store.pool).await.unwrap_err();
        assert!(refused.to_string().contains("UNIQUE constraint failed: models.job_id"), "{refused}");

        let fresh = dir.path().join("fresh.db");
        version_5_with_models(&fresh, 1).await;
        let store = Store::open(fresh.to_str().unwrap(), StoreOptions::default()).await.unwrap();
        assert_eq!(store.get_model(crate::ModelId(1)).await.unwrap().name, "m", "a model per job migrates as it was");
    }

    #[tokio::test]
    async fn opens_in_memory_url() {
        Store::open("sqlite::memory:", StoreOptions::default()).await.unwrap().ping().await.unwrap();
    }

    /// Each backend embeds every file of its folder, and both folders hold the same versions
    /// and descriptions (a migration added for one backend only would leave the schemas apart).
    #[test]
    fn every_migration_file_is_embedded_for_both_backends() {
        let read = |folder: &str| -> Vec<(i64, String, String)> {
            let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../migrations").join(folder);
            let mut files: Vec<(i64, String, String)> = std::fs::read_dir(dir)
                .unwrap()
                .map(|e| e.unwrap().path())
                .filter(|p| p.extension().is_some_and(|x| x == "sql"))
                .map(|p| {
                    let stem = p.file_stem().unwrap().to_str().unwrap().to_owned();
                    let (version, description) = stem.split_once('_').unwrap();
                    (version.parse().unwrap(), description.to_owned(), std::fs::read_to_string(&p).unwrap())
                })
                .collect();
            files.sort();
            files
        };
        let embedded = |migrations: &[EmbeddedMigration]| -> Vec<(i64, String, String)> {
            migrations.iter().map(|&(v, d, s)| (v, d.to_owned(), s.to_owned())).collect()
        };
        assert_eq!(read("sqlite"), embedded(SQLITE_MIGRATIONS));
        assert_eq!(read("postgres"), embedded(POSTGRES_MIGRATIONS));
        let history = |m: &[EmbeddedMigration]| m.iter().map(|&(v, d, _)| (v, d)).collect::<Vec<_>>();
        assert_eq!(history(SQLITE_MIGRATIONS), history(POSTGRES_MIGRATIONS));
    }

    #[test]
    fn the_backend_is_named_by_the_url() {
        assert_eq!(Backend::of("postgres://ope@db.internal/ope"), Backend::Postgres);
        assert_eq!(Backend::of("postgresql://localhost/ope"), Backend::Postgres);
        assert_eq!(Backend::of("sqlite::memory:"), Backend::Sqlite);
        assert_eq!(Backend::of("data/postgres.db"), Backend::Sqlite);
        assert_eq!(
            Backend::redact("postgres://ope:s3cr:et@db:5432/ope?sslmode=require"),
            "postgres://ope:***@db:5432/ope?sslmode=require"
        );
        assert_eq!(Backend::redact("postgres://ope@db/ope"), "postgres://ope@db/ope");
        assert_eq!(Backend::redact("data/a:b@c.db"), "data/a:b@c.db");
    }

    #[test]
    fn page_sizes_are_clamped() {
        assert_eq!(page_size(0), 50);
        assert_eq!(page_size(7), 7);
        assert_eq!(page_size(5000), 1000);
    }
}
