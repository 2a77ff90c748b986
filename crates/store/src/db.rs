//! The two SQL backends behind one query interface: an embedded SQLite file and a PostgreSQL
//! server. Statements are written once, with `?` placeholders and two markers for what the
//! dialects spell differently — the database's clock ([`NOW_MS`]) and the row locks a claim
//! skips ([`SKIP_LOCKED`]) — and each backend runs them on its own typed pool: PostgreSQL gets
//! `$n` placeholders, `clock_timestamp()` and `FOR UPDATE SKIP LOCKED`; SQLite, whose writers
//! are serialised by the file's lock, needs no row locks. Rows decode through sqlx's `FromRow`
//! for either backend's row type; values are bound as the few types the schema uses.

use std::str::FromStr;

use sqlx::postgres::{PgPool, PgRow};
use sqlx::sqlite::{SqlitePool, SqliteRow};
use sqlx::{FromRow, Postgres, Sqlite};

use super::Result;

/// The database's clock in Unix milliseconds. Every lease deadline is taken from it, never
/// from a worker's clock, so workers whose clocks disagree still agree on who holds what.
pub(crate) const NOW_MS: &str = "{now_ms}";
/// Where a claim's inner `SELECT` ends: on PostgreSQL it locks the row it picks and skips rows
/// another claimer holds, so concurrent claimers take different rows without waiting.
pub(crate) const SKIP_LOCKED: &str = "{skip_locked}";
/// As [`SKIP_LOCKED`], locking only the rows of the table aliased `c` in a join.
pub(crate) const SKIP_LOCKED_C: &str = "{skip_locked_c}";

/// Which database a store lives in: `--db cptrl.db` (or `sqlite://cptrl.db`), or
/// `--db postgres://user@host/name`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Location {
    Sqlite(std::path::PathBuf),
    Postgres(String),
}

impl Location {
    /// The URL with any password replaced by `***`, for logs and `/readyz`.
    pub fn redacted(&self) -> String {
        match self {
            Location::Sqlite(p) => p.display().to_string(),
            Location::Postgres(url) => match url::Url::parse(url) {
                Ok(mut u) if u.password().is_some() => {
                    let _ = u.set_password(Some("***"));
                    u.to_string()
                }
                _ => url.clone(),
            },
        }
    }

    /// The file, for SQLite.
    pub fn sqlite_path(&self) -> Option<&std::path::Path> {
        match self {
            Location::Sqlite(p) => Some(p),
            Location::Postgres(_) => None,
        }
    }
}

impl FromStr for Location {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s.starts_with("postgres://") || s.starts_with("postgresql://") {
            return url::Url::parse(s)
                .map(|_| Location::Postgres(s.to_owned()))
                .map_err(|e| format!("not a PostgreSQL URL: {e}"));
        }
        let path = s.strip_prefix("sqlite://").unwrap_or(s);
        if path.is_empty() {
            return Err("a database file path or a postgres:// URL is required".into());
        }
        Ok(Location::Sqlite(path.into()))
    }
}

impl From<&std::path::Path> for Location {
    fn from(p: &std::path::Path) -> Self {
        Location::Sqlite(p.to_owned())
    }
}

impl From<&std::path::PathBuf> for Location {
    fn from(p: &std::path::PathBuf) -> Self {
        Location::Sqlite(p.clone())
    }
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.redacted())
    }
}

/// A connection pool of one backend.
#[derive(Clone, Debug)]
pub(crate) enum Db {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

impl Db {
    pub(crate) async fn begin(&self) -> Result<Tx> {
        Ok(match self {
            Db::Sqlite(p) => Tx::Sqlite(p.begin().await?),
            Db::Postgres(p) => Tx::Postgres(p.begin().await?),
        })
    }

    pub(crate) async fn close(&self) {
        match self {
            Db::Sqlite(p) => p.close().await,
            Db::Postgres(p) => p.close().await,
        }
    }
}

/// A transaction of one backend; dropped without [`Tx::commit`], it rolls back.
pub(crate) enum Tx {
    Sqlite(sqlx::Transaction<'static, Sqlite>),
    Postgres(sqlx::Transaction<'static, Postgres>),
}

impl Tx {
    pub(crate) async fn commit(self) -> Result<()> {
        match self {
            Tx::Sqlite(t) => t.commit().await?,
            Tx::Postgres(t) => t.commit().await?,
        }
        Ok(())
    }

    pub(crate) async fn rollback(self) -> Result<()> {
        match self {
            Tx::Sqlite(t) => t.rollback().await?,
            Tx::Postgres(t) => t.rollback().await?,
        }
        Ok(())
    }
}

/// Where a statement runs: on a pooled connection, or inside a transaction.
pub(crate) enum On<'a> {
    Pool(&'a Db),
    Tx(&'a mut Tx),
}

impl<'a> From<&'a Db> for On<'a> {
    fn from(db: &'a Db) -> Self {
        On::Pool(db)
    }
}

impl<'a> From<&'a mut Tx> for On<'a> {
    fn from(tx: &'a mut Tx) -> Self {
        On::Tx(tx)
    }
}

/// A bound value: the types the schema's columns hold.
#[derive(Clone, Debug)]
pub(crate) enum Arg {
    Int(Option<i64>),
    Real(f64),
    Text(Option<String>),
    Bytes(Vec<u8>),
    Bool(bool),
}

impl From<i64> for Arg {
    fn from(v: i64) -> Self {
        Arg::Int(Some(v))
    }
}
impl From<Option<i64>> for Arg {
    fn from(v: Option<i64>) -> Self {
        Arg::Int(v)
    }
}
impl From<f64> for Arg {
    fn from(v: f64) -> Self {
        Arg::Real(v)
    }
}
impl From<bool> for Arg {
    fn from(v: bool) -> Self {
        Arg::Bool(v)
    }
}
impl From<&str> for Arg {
    fn from(v: &str) -> Self {
        Arg::Text(Some(v.to_owned()))
    }
}
impl From<String> for Arg {
    fn from(v: String) -> Self {
        Arg::Text(Some(v))
    }
}
impl From<Option<&str>> for Arg {
    fn from(v: Option<&str>) -> Self {
        Arg::Text(v.map(str::to_owned))
    }
}
impl From<&Option<String>> for Arg {
    fn from(v: &Option<String>) -> Self {
        Arg::Text(v.clone())
    }
}
impl From<&[u8]> for Arg {
    fn from(v: &[u8]) -> Self {
        Arg::Bytes(v.to_vec())
    }
}

/// A row type either backend can decode.
pub(crate) trait Decoded:
    for<'r> FromRow<'r, SqliteRow> + for<'r> FromRow<'r, PgRow> + Send + Unpin
{
}
impl<T> Decoded for T where
    T: for<'r> FromRow<'r, SqliteRow> + for<'r> FromRow<'r, PgRow> + Send + Unpin
{
}

/// A statement and its bound values, run on either backend.
pub(crate) struct Sql {
    text: String,
    args: Vec<Arg>,
}

/// A statement written with `?` placeholders and the dialect markers of this module.
pub(crate) fn sql(text: impl Into<String>) -> Sql {
    Sql {
        text: text.into(),
        args: vec![],
    }
}

/// `text` in SQLite's dialect.
fn sqlite_text(text: &str) -> String {
    text.replace(NOW_MS, "CAST(unixepoch('subsec') * 1000 AS INTEGER)")
        .replace(SKIP_LOCKED_C, "")
        .replace(SKIP_LOCKED, "")
}

/// `text` in PostgreSQL's dialect: `?n` becomes `$n` and each bare `?` the next `$k`.
fn postgres_text(text: &str) -> String {
    let text = text
        .replace(
            NOW_MS,
            "CAST(EXTRACT(EPOCH FROM clock_timestamp()) * 1000 AS BIGINT)",
        )
        .replace(SKIP_LOCKED_C, "FOR UPDATE OF c SKIP LOCKED")
        .replace(SKIP_LOCKED, "FOR UPDATE SKIP LOCKED");
    let mut out = String::with_capacity(text.len() + 16);
    let mut next = 0;
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        if c != '?' {
            out.push(c);
            continue;
        }
        out.push('$');
        if chars.peek().is_some_and(char::is_ascii_digit) {
            while let Some(d) = chars.next_if(char::is_ascii_digit) {
                out.push(d);
            }
        } else {
            next += 1;
            out.push_str(&next.to_string());
        }
    }
    out
}

/// Binds `args` to a sqlx query of either kind (`query`, `query_as`), in order.
macro_rules! bind_all {
    ($q:expr, $args:expr) => {{
        let mut q = $q;
        for a in $args {
            q = match a {
                Arg::Int(v) => q.bind(v),
                Arg::Real(v) => q.bind(v),
                Arg::Text(v) => q.bind(v),
                Arg::Bytes(v) => q.bind(v),
                Arg::Bool(v) => q.bind(v),
            };
        }
        q
    }};
}

/// Runs `$body` with `$ex` bound to the executor of the backend `$on` names and `$text` to
/// the statement in that backend's dialect.
macro_rules! on_backend {
    ($self:ident, $on:expr, |$text:ident, $args:ident, $ex:ident| $body:expr) => {{
        let Sql { text, args: $args } = $self;
        match $on {
            On::Pool(Db::Sqlite(p)) => {
                let $text = sqlite_text(&text);
                let $ex = p;
                $body
            }
            On::Tx(Tx::Sqlite(t)) => {
                let $text = sqlite_text(&text);
                let $ex = &mut **t;
                $body
            }
            On::Pool(Db::Postgres(p)) => {
                let $text = postgres_text(&text);
                let $ex = p;
                $body
            }
            On::Tx(Tx::Postgres(t)) => {
                let $text = postgres_text(&text);
                let $ex = &mut **t;
                $body
            }
        }
    }};
}

impl Sql {
    pub(crate) fn bind(mut self, v: impl Into<Arg>) -> Self {
        self.args.push(v.into());
        self
    }

    /// Runs the statement; returns the rows it changed.
    pub(crate) async fn execute<'a>(self, on: impl Into<On<'a>>) -> Result<u64> {
        Ok(on_backend!(self, on.into(), |text, args, ex| {
            bind_all!(sqlx::query(&text), args)
                .execute(ex)
                .await?
                .rows_affected()
        }))
    }

    pub(crate) async fn fetch_optional<'a, T: Decoded>(
        self,
        on: impl Into<On<'a>>,
    ) -> Result<Option<T>> {
        Ok(on_backend!(self, on.into(), |text, args, ex| {
            bind_all!(sqlx::query_as::<_, T>(&text), args)
                .fetch_optional(ex)
                .await?
        }))
    }

    pub(crate) async fn fetch_all<'a, T: Decoded>(self, on: impl Into<On<'a>>) -> Result<Vec<T>> {
        Ok(on_backend!(self, on.into(), |text, args, ex| {
            bind_all!(sqlx::query_as::<_, T>(&text), args)
                .fetch_all(ex)
                .await?
        }))
    }

    pub(crate) async fn fetch_one<'a, T: Decoded>(self, on: impl Into<On<'a>>) -> Result<T> {
        Ok(on_backend!(self, on.into(), |text, args, ex| {
            bind_all!(sqlx::query_as::<_, T>(&text), args)
                .fetch_one(ex)
                .await?
        }))
    }

    /// The first column of the first row, if there is a row.
    pub(crate) async fn scalar_optional<'a, T>(self, on: impl Into<On<'a>>) -> Result<Option<T>>
    where
        (T,): Decoded,
    {
        Ok(self.fetch_optional::<(T,)>(on).await?.map(|(v,)| v))
    }

    /// The first column of the only row.
    pub(crate) async fn scalar<'a, T>(self, on: impl Into<On<'a>>) -> Result<T>
    where
        (T,): Decoded,
    {
        Ok(self.fetch_one::<(T,)>(on).await?.0)
    }

    /// The first column of every row.
    pub(crate) async fn scalars<'a, T>(self, on: impl Into<On<'a>>) -> Result<Vec<T>>
    where
        (T,): Decoded,
    {
        Ok(self
            .fetch_all::<(T,)>(on)
            .await?
            .into_iter()
            .map(|(v,)| v)
            .collect())
    }
}

/// `VALUES (?, …), (?, …)` for `rows` rows of `columns` values: a multi-row insert's tail.
pub(crate) fn values_placeholders(rows: usize, columns: usize) -> String {
    let row = format!("({})", vec!["?"; columns].join(", "));
    format!("VALUES {}", vec![row; rows].join(", "))
}

#[cfg(test)]
mod dialect_tests {
    use super::*;

    #[test]
    fn placeholders_and_markers_are_spelled_per_dialect() {
        let q = format!(
            "UPDATE t SET a = ?, b = {NOW_MS} + ? WHERE id = (SELECT id FROM t {SKIP_LOCKED})"
        );
        assert_eq!(
            postgres_text(&q),
            "UPDATE t SET a = $1, b = CAST(EXTRACT(EPOCH FROM clock_timestamp()) * 1000 AS BIGINT) + $2 \
             WHERE id = (SELECT id FROM t FOR UPDATE SKIP LOCKED)"
        );
        assert_eq!(
            sqlite_text(&q),
            "UPDATE t SET a = ?, b = CAST(unixepoch('subsec') * 1000 AS INTEGER) + ? WHERE id = (SELECT id FROM t )"
        );
        assert_eq!(postgres_text("?1 ?2 ?1 ?12"), "$1 $2 $1 $12");
        assert_eq!(values_placeholders(2, 3), "VALUES (?, ?, ?), (?, ?, ?)");
    }

    #[test]
    fn locations_parse_from_paths_and_urls() {
        assert_eq!(
            "cptrl.db".parse::<Location>(),
            Ok(Location::Sqlite("cptrl.db".into()))
        );
        assert_eq!(
            "sqlite:///var/lib/cptrl.db".parse::<Location>(),
            Ok(Location::Sqlite("/var/lib/cptrl.db".into()))
        );
        let pg: Location = "postgres://cptrl:secret@db:5432/cptrl".parse().unwrap();
        assert_eq!(pg.redacted(), "postgres://cptrl:***@db:5432/cptrl");
        assert!("".parse::<Location>().is_err());
    }
}
