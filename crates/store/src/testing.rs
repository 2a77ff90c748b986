//! Fresh databases for tests, on the PostgreSQL server that `CPTRL_TEST_POSTGRES` names (an
//! admin URL such as `postgres://postgres@127.0.0.1:5432/postgres`). Without it PostgreSQL cases
//! are skipped — unless `CPTRL_REQUIRE_POSTGRES` is set, as CI sets it, and then they fail.

use sqlx::Connection;

/// The test server's admin URL, or `None` (the case is skipped) when none is configured.
pub fn postgres_admin() -> Option<String> {
    match std::env::var("CPTRL_TEST_POSTGRES") {
        Ok(url) if !url.is_empty() => Some(url),
        _ if std::env::var_os("CPTRL_REQUIRE_POSTGRES").is_some() => {
            panic!("CPTRL_REQUIRE_POSTGRES is set but CPTRL_TEST_POSTGRES names no server")
        }
        _ => None,
    }
}

/// The URL of a new, empty database named after `name` and this process, on the test server;
/// `None` when no server is configured.
pub async fn fresh_postgres(name: &str) -> Option<String> {
    let admin = postgres_admin()?;
    let unique = format!("cptrl_{name}_{}", std::process::id());
    let mut conn = sqlx::PgConnection::connect(&admin).await.unwrap();
    for statement in [
        format!("DROP DATABASE IF EXISTS {unique} WITH (FORCE)"),
        format!("CREATE DATABASE {unique}"),
    ] {
        sqlx::query(&statement).execute(&mut conn).await.unwrap();
    }
    let mut url = url::Url::parse(&admin).unwrap();
    url.set_path(&unique);
    Some(url.to_string())
}
