//! The one error type of the serving layer and its mappings onto each transport's codes.

use std::fmt;

use tonic::Code;

use crate::engine::{EngineError, ErrorCode};

/// A request failure with a gRPC status code; HTTP and websocket derive their codes from it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ServeError {
    pub code: Code,
    pub message: String,
}

/// Most characters of one client-chosen string (a head or camera name, a key) quoted back in an
/// error message.
pub const ECHO_CHARS: usize = 64;
/// Most items of a client-chosen list (unknown cameras) named in one message.
pub const ECHO_ITEMS: usize = 8;
/// Longest message sent back, bytes. gRPC carries it in a header, which clients limit (8 to 16 KiB
/// of metadata): a longer one would turn the real error into RESOURCE_EXHAUSTED on the client.
pub const MAX_MESSAGE_BYTES: usize = 1024;

/// A client-chosen string, bounded for quoting in a message: at most `ECHO_CHARS` characters,
/// control characters escaped (so the text stays on one line wherever it is shown), and the full
/// length named when it was cut.
pub fn echo(s: &str) -> String {
    echo_up_to(s, ECHO_CHARS)
}

/// As `echo`, for text that quotes client input inside a longer explanation (a parser's error).
pub fn echo_up_to(s: &str, max_chars: usize) -> String {
    let mut out = String::new();
    let mut chars = s.chars();
    for c in chars.by_ref().take(max_chars) {
        if c.is_control() {
            out.extend(c.escape_default());
        } else {
            out.push(c);
        }
    }
    if chars.next().is_some() {
        out.push_str(&format!("...({} bytes)", s.len()));
    }
    out
}

/// A client-chosen list, bounded: at most `ECHO_ITEMS` items, each through `echo`, then how many
/// there were in all.
pub fn echo_list<'a>(items: impl ExactSizeIterator<Item = &'a str>) -> String {
    let n = items.len();
    let mut shown: Vec<String> = items.take(ECHO_ITEMS).map(echo).collect();
    if n > ECHO_ITEMS {
        shown.push(format!("... ({n} in all)"));
    }
    shown.join(", ")
}

/// `message` cut to `MAX_MESSAGE_BYTES` on a character boundary.
fn bounded(mut message: String) -> String {
    if message.len() > MAX_MESSAGE_BYTES {
        let mut end = MAX_MESSAGE_BYTES - 3;
        while !message.is_char_boundary(end) {
            end -= 1;
        }
        message.truncate(end);
        message.push_str("...");
    }
    message
}

impl ServeError {
    pub fn new(code: Code, message: impl Into<String>) -> Self {
        Self {
            code,
            message: bounded(message.into()),
        }
    }
    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(Code::InvalidArgument, message)
    }
    pub fn not_found(message: impl Into<String>) -> Self {
        Self::new(Code::NotFound, message)
    }
    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(Code::Internal, message)
    }
    pub fn unavailable(message: impl Into<String>) -> Self {
        Self::new(Code::Unavailable, message)
    }

    /// The status label used in metrics and logs, e.g. "INVALID_ARGUMENT".
    pub fn code_name(&self) -> &'static str {
        code_name(self.code)
    }

    /// HTTP status for the JSON API.
    pub fn http_status(&self) -> u16 {
        match self.code {
            Code::Ok => 200,
            Code::InvalidArgument | Code::OutOfRange | Code::FailedPrecondition => 400,
            Code::Unauthenticated => 401,
            Code::PermissionDenied => 403,
            Code::NotFound => 404,
            Code::Cancelled => 499,
            Code::ResourceExhausted => 429,
            Code::Unavailable => 503,
            Code::DeadlineExceeded => 504,
            _ => 500,
        }
    }
}

/// gRPC's canonical upper-case code names.
pub fn code_name(code: Code) -> &'static str {
    match code {
        Code::Ok => "OK",
        Code::Cancelled => "CANCELLED",
        Code::Unknown => "UNKNOWN",
        Code::InvalidArgument => "INVALID_ARGUMENT",
        Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        Code::NotFound => "NOT_FOUND",
        Code::AlreadyExists => "ALREADY_EXISTS",
        Code::PermissionDenied => "PERMISSION_DENIED",
        Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        Code::FailedPrecondition => "FAILED_PRECONDITION",
        Code::Aborted => "ABORTED",
        Code::OutOfRange => "OUT_OF_RANGE",
        Code::Unimplemented => "UNIMPLEMENTED",
        Code::Internal => "INTERNAL",
        Code::Unavailable => "UNAVAILABLE",
        Code::DataLoss => "DATA_LOSS",
        Code::Unauthenticated => "UNAUTHENTICATED",
    }
}

impl From<EngineError> for ServeError {
    fn from(e: EngineError) -> Self {
        let code = match e.code {
            ErrorCode::InvalidArgument => Code::InvalidArgument,
            ErrorCode::NotFound => Code::NotFound,
            ErrorCode::Internal => Code::Internal,
        };
        Self::new(code, e.message)
    }
}

impl From<ServeError> for tonic::Status {
    fn from(e: ServeError) -> Self {
        tonic::Status::new(e.code, e.message)
    }
}

impl fmt::Display for ServeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}: {}", self.code_name(), self.message)
    }
}

impl std::error::Error for ServeError {}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn echoed_strings_and_lists_are_bounded_and_stay_on_one_line() {
        assert_eq!(echo("front"), "front");
        let long = "x".repeat(100_000);
        let e = echo(&long);
        assert!(e.len() < ECHO_CHARS + 32, "{e}");
        assert!(e.ends_with("...(100000 bytes)"), "{e}");
        assert_eq!(echo("a\nb\u{1b}[31m"), "a\\nb\\u{1b}[31m");
        // Multi-byte characters are counted as characters, never split.
        assert_eq!(
            echo(&"é".repeat(70)).chars().filter(|&c| c == 'é').count(),
            64
        );
        let names: Vec<String> = (0..3000).map(|i| format!("cam{i}")).collect();
        let l = echo_list(names.iter().map(String::as_str));
        assert!(l.starts_with("cam0, cam1,"), "{l}");
        assert!(l.ends_with("... (3000 in all)"), "{l}");
        assert!(l.len() < 200, "{l}");
        assert_eq!(echo_list(["a", "b"].into_iter()), "a, b");
    }

    #[test]
    fn messages_are_capped_whatever_builds_them() {
        let e = ServeError::invalid("é".repeat(5000));
        assert!(e.message.len() <= MAX_MESSAGE_BYTES, "{}", e.message.len());
        assert!(e.message.ends_with("..."));
        let e = ServeError::from(EngineError::invalid("y".repeat(50_000)));
        assert!(e.message.len() <= MAX_MESSAGE_BYTES);
        assert_eq!(ServeError::internal("short").message, "short");
    }
}
