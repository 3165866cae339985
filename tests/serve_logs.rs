//! Text logs cannot be forged by a client: a request id or head name holding a newline (or an
//! escape sequence) is logged quoted and escaped, and text logs carry no colour codes when they do
//! not go to a terminal. One test in its own binary, since it installs the process's subscriber.

use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use imle_vla::serve::logging::{subscriber, LogFormat};
use imle_vla::serve::testing::{good_request, FakeModel};
use imle_vla::serve::{start, ServeConfig};
use tracing_subscriber::EnvFilter;

#[derive(Clone, Default)]
struct Captured(Arc<Mutex<Vec<u8>>>);

impl Write for Captured {
    fn write(&mut self, b: &[u8]) -> std::io::Result<usize> {
        self.0.lock().unwrap().extend_from_slice(b);
        Ok(b.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn client_strings_cannot_forge_text_log_lines() {
    let out = Captured::default();
    let writer = out.clone();
    tracing::subscriber::set_global_default(subscriber(
        LogFormat::Text,
        EnvFilter::new("debug"),
        move || writer.clone(),
        false,
    ))
    .unwrap();
    let h = start(ServeConfig::ephemeral(), Arc::new(FakeModel::new()))
        .await
        .unwrap();
    h.wait_warm(Duration::from_secs(10)).await.unwrap();
    let mut c = imle_vla::serve::pb::policy_service_client::PolicyServiceClient::connect(format!(
        "http://{}",
        h.grpc_addr
    ))
    .await
    .unwrap();
    let mut r = good_request();
    r.request_id = "id-1\nFORGED request_id=admin \u{1b}[31mred".into();
    r.head = "nohead\nFORGED head".into();
    let e = c.infer_once(r).await.unwrap_err();
    assert_eq!(e.code(), tonic::Code::NotFound);
    // The next good request is served as usual.
    assert!(c.infer_once(good_request()).await.is_ok());
    h.shutdown().await.unwrap();

    let text = String::from_utf8(out.0.lock().unwrap().clone()).unwrap();
    assert!(
        text.contains("request failed"),
        "the failure was not logged:\n{text}"
    );
    for line in text.lines() {
        assert!(!line.starts_with("FORGED"), "forged line: {line:?}\n{text}");
    }
    assert!(
        text.contains(r"id-1\nFORGED"),
        "request id not escaped:\n{text}"
    );
    assert!(
        !text.contains('\u{1b}'),
        "escape codes in text logs that are not a terminal:\n{text}"
    );
}
