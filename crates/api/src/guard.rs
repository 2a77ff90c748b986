//! The service's front door against other web sites: DNS rebinding (a page whose host name
//! resolves to this service reads it, since the browser thinks it same-origin) is answered by
//! serving only `Host` names that name this service; cross-site writes (a page posting a form
//! or a `fetch` with a "simple" body to loopback) by refusing state-changing requests that a
//! browser marks as coming from another origin.

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

use axum::extract::{Request, State};
use axum::http::{Method, header};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::ApiError;

/// Which `Host` names are answered.
#[derive(Clone, Debug)]
pub enum Hosts {
    /// Bound to every interface with no list given: the machine's names are not known.
    Any,
    /// These names (lower case, no port), and any loopback IP literal when `loopback`.
    Only { names: Vec<String>, loopback: bool },
}

impl Hosts {
    /// The names a server bound to `addr` answers: loopback binds answer `localhost` and
    /// loopback IPs, a specific address its own IP; `extra` (`--allowed-hosts`) adds names
    /// (a reverse proxy's, a DNS name) and, on a wildcard bind, restricts to them.
    pub fn for_bind(addr: SocketAddr, extra: &[String]) -> Self {
        let ip = addr.ip();
        let mut names: Vec<String> = extra.iter().map(|h| h.to_ascii_lowercase()).collect();
        if ip.is_unspecified() && names.is_empty() {
            return Hosts::Any;
        }
        let loopback = ip.is_loopback();
        if loopback {
            names.push("localhost".into());
        } else if !ip.is_unspecified() {
            names.push(ip.to_string());
        }
        Hosts::Only { names, loopback }
    }

    fn allows(&self, host: &str) -> bool {
        match self {
            Hosts::Any => true,
            Hosts::Only { names, loopback } => {
                let name = host_name(host);
                names.contains(&name)
                    || (*loopback && name.parse::<IpAddr>().is_ok_and(|ip| ip.is_loopback()))
            }
        }
    }
}

/// The name part of a `Host` value, lower case: `[::1]:8080` → `::1`, `Localhost:80` →
/// `localhost`.
fn host_name(host: &str) -> String {
    let host = host.trim();
    let name = if let Some(rest) = host.strip_prefix('[') {
        rest.split(']').next().unwrap_or_default()
    } else {
        host.rsplit_once(':')
            .filter(|(_, port)| port.bytes().all(|b| b.is_ascii_digit()))
            .map_or(host, |(n, _)| n)
    };
    name.to_ascii_lowercase()
}

fn changes_state(m: &Method) -> bool {
    !matches!(*m, Method::GET | Method::HEAD | Method::OPTIONS)
}

/// Refuses requests for a foreign `Host`, and state-changing requests a browser sent from
/// another origin (`Origin` not this service, or `Sec-Fetch-Site` other than same-origin).
/// Clients that are not browsers send neither header and pass.
pub async fn front_door(State(hosts): State<Arc<Hosts>>, req: Request, next: Next) -> Response {
    match check(&hosts, &req) {
        Ok(()) => next.run(req).await,
        Err(e) => e.into_response(),
    }
}

fn check(hosts: &Hosts, req: &Request) -> Result<(), ApiError> {
    let headers = req.headers();
    let host = headers
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .map(str::to_owned)
        .or_else(|| req.uri().authority().map(|a| a.to_string()));
    if let Some(h) = &host
        && !hosts.allows(h)
    {
        return Err(ApiError::Forbidden(format!(
            "this service does not answer to Host {h:?}: add it with --allowed-hosts (CPTRL_ALLOWED_HOSTS)"
        )));
    }
    if !changes_state(req.method()) {
        return Ok(());
    }
    if let Some(site) = headers.get("sec-fetch-site").and_then(|v| v.to_str().ok())
        && site != "same-origin"
        && site != "none"
    {
        return Err(ApiError::Forbidden(format!(
            "cross-site request refused (Sec-Fetch-Site: {site}): state changes come from this service's own pages or from non-browser clients"
        )));
    }
    if let Some(origin) = headers.get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or_default();
        let same = origin.split_once("://").is_some_and(|(_, authority)| {
            host.as_deref()
                .is_some_and(|h| h.eq_ignore_ascii_case(authority))
        });
        if !same {
            return Err(ApiError::Forbidden(format!(
                "cross-site request refused: Origin {origin:?} is not this service"
            )));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn host_names_are_read_without_their_port() {
        assert_eq!(host_name("[::1]:8080"), "::1");
        assert_eq!(host_name("LocalHost:80"), "localhost");
        assert_eq!(host_name("127.0.0.1"), "127.0.0.1");
        assert_eq!(host_name("evil.example:8080"), "evil.example");
    }

    #[test]
    fn a_loopback_bind_answers_loopback_names_only() {
        let h = Hosts::for_bind("127.0.0.1:8080".parse().unwrap(), &[]);
        for ok in [
            "localhost:8080",
            "127.0.0.1:8080",
            "127.5.6.7",
            "[::1]:8080",
        ] {
            assert!(h.allows(ok), "{ok}");
        }
        for bad in [
            "evil.example",
            "evil.example:8080",
            "10.0.0.1:8080",
            "localhost.evil.example",
        ] {
            assert!(!h.allows(bad), "{bad}");
        }
        let h = Hosts::for_bind("127.0.0.1:8080".parse().unwrap(), &["Robot.Lab".into()]);
        assert!(h.allows("robot.lab:8080"));
    }

    #[test]
    fn a_wildcard_bind_answers_any_host_unless_a_list_is_given() {
        let any = Hosts::for_bind("0.0.0.0:8080".parse().unwrap(), &[]);
        assert!(any.allows("whatever.example"));
        let listed = Hosts::for_bind("0.0.0.0:8080".parse().unwrap(), &["cptrl.lab".into()]);
        assert!(listed.allows("cptrl.lab:8080") && !listed.allows("whatever.example"));
    }
}
