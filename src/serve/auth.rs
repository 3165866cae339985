//! Optional API key, shared by all transports. Comparison is constant-time in the key's content.
//! It is applied once per port: `require_key`, an axum middleware, guards every route of the
//! HTTP and websocket routers; gRPC services get the key interceptor in `server`. Handlers never
//! check the key themselves.

use axum::extract::{Request, State};
use axum::http::header::AUTHORIZATION;
use axum::middleware::Next;
use axum::response::Response;
use subtle::ConstantTimeEq;

/// The server's API key setting; the default has no key, and every request passes.
#[derive(Clone, Default)]
pub struct Auth {
    key: Option<Vec<u8>>,
    /// Also require the key on health, readiness and metrics endpoints.
    pub protect_health: bool,
}

impl std::fmt::Debug for Auth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the key.
        f.debug_struct("Auth")
            .field("enabled", &self.key.is_some())
            .field("protect_health", &self.protect_health)
            .finish()
    }
}

impl Auth {
    /// A key rule; `None` or an empty key turns authentication off.
    pub fn new(key: Option<String>, protect_health: bool) -> Self {
        Self {
            key: key.filter(|k| !k.is_empty()).map(String::into_bytes),
            protect_health,
        }
    }

    /// Whether a key is configured.
    pub fn enabled(&self) -> bool {
        self.key.is_some()
    }

    /// Checks an `authorization` header value. Accepted forms: `Api-Key <key>` (openpi's),
    /// `Bearer <key>`, or the bare key. Passes when no key is configured.
    pub fn check(&self, header: Option<&[u8]>) -> bool {
        let Some(key) = &self.key else { return true };
        let Some(value) = header else { return false };
        let presented = strip_scheme(value);
        // Length is not secret-dependent in a way that helps an attacker guess content; the content
        // comparison itself is constant-time.
        presented.len() == key.len() && bool::from(presented.ct_eq(key))
    }

    /// Whether an endpoint of the health/metrics family needs the key.
    pub fn check_health(&self, header: Option<&[u8]>) -> bool {
        !self.protect_health || self.check(header)
    }
}

/// The key rule of one router: paths of the health family need the key only under
/// `--protect-health`; every other path (inference, metadata, the websocket upgrade) always.
#[derive(Clone)]
pub struct KeyGuard {
    auth: Auth,
    health_paths: &'static [&'static str],
    /// The transport's own 401 response.
    reject: fn() -> Response,
}

impl KeyGuard {
    /// The rule for a router whose `health_paths` (exact paths) are of the health family;
    /// `reject` builds the transport's 401 response.
    pub fn new(
        auth: Auth,
        health_paths: &'static [&'static str],
        reject: fn() -> Response,
    ) -> Self {
        Self {
            auth,
            health_paths,
            reject,
        }
    }
}

/// Axum middleware (`from_fn_with_state(guard, require_key)`): checks the `authorization` header
/// before the handler runs, so an unauthenticated client is refused before its body is read.
pub async fn require_key(State(g): State<KeyGuard>, req: Request, next: Next) -> Response {
    let header = req.headers().get(AUTHORIZATION).map(|v| v.as_bytes());
    let ok = if g.health_paths.contains(&req.uri().path()) {
        g.auth.check_health(header)
    } else {
        g.auth.check(header)
    };
    if ok {
        next.run(req).await
    } else {
        (g.reject)()
    }
}

fn strip_scheme(value: &[u8]) -> &[u8] {
    for scheme in [&b"Api-Key "[..], &b"Bearer "[..]] {
        if value.len() >= scheme.len() && value[..scheme.len()].eq_ignore_ascii_case(scheme) {
            return trim(&value[scheme.len()..]);
        }
    }
    trim(value)
}

fn trim(v: &[u8]) -> &[u8] {
    let start = v
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .unwrap_or(v.len());
    let end = v
        .iter()
        .rposition(|b| !b.is_ascii_whitespace())
        .map_or(start, |e| e + 1);
    &v[start..end]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_the_three_forms_and_rejects_others() {
        let a = Auth::new(Some("s3cret".into()), false);
        assert!(a.check(Some(b"Api-Key s3cret")));
        assert!(a.check(Some(b"Bearer s3cret")));
        assert!(a.check(Some(b"bearer  s3cret ")));
        assert!(a.check(Some(b"s3cret")));
        assert!(!a.check(Some(b"Api-Key s3cre")));
        assert!(!a.check(Some(b"Api-Key s3cretX")));
        assert!(!a.check(Some(b"")));
        assert!(!a.check(None));
        assert!(a.check_health(None), "health stays open unless protected");
        assert!(!Auth::new(Some("k".into()), true).check_health(None));
        let open = Auth::new(None, true);
        assert!(open.check(None) && open.check_health(None));
        assert!(!format!("{a:?}").contains("s3cret"));
    }
}
