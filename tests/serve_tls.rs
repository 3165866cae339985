//! TLS on all three ports with the fixture certificate (tests/fixtures/serve-tls).

mod common_serve;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use futures::{SinkExt, StreamExt};
use imle_vla::serve::pb::policy_service_client::PolicyServiceClient;
use imle_vla::serve::testing::{good_request, FakeModel};
use imle_vla::serve::{start, ServeConfig, TlsFiles};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio_rustls::rustls::pki_types::pem::PemObject;
use tokio_rustls::rustls::pki_types::{CertificateDer, ServerName};
use tokio_rustls::rustls::{self, ClientConfig, RootCertStore};
use tonic::transport::{Certificate, ClientTlsConfig, Endpoint};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/serve-tls")
        .join(name)
}

fn client_config() -> Arc<ClientConfig> {
    let mut roots = RootCertStore::empty();
    roots
        .add(CertificateDer::from_pem_file(fixture("ca.pem")).unwrap())
        .unwrap();
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let cfg = ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .unwrap()
        .with_root_certificates(roots)
        .with_no_client_auth();
    Arc::new(cfg)
}

async fn tls_connect(
    addr: std::net::SocketAddr,
) -> tokio_rustls::client::TlsStream<tokio::net::TcpStream> {
    let tcp = tokio::net::TcpStream::connect(addr).await.unwrap();
    let connector = tokio_rustls::TlsConnector::from(client_config());
    connector
        .connect(ServerName::try_from("localhost").unwrap(), tcp)
        .await
        .expect("TLS handshake")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn grpc_http_and_websocket_serve_over_tls() {
    let config = ServeConfig {
        tls: Some(TlsFiles {
            cert: fixture("server.pem"),
            key: fixture("server.key"),
        }),
        ..ServeConfig::ephemeral()
    };
    let h = start(config, Arc::new(FakeModel::new())).await.unwrap();
    h.wait_warm(Duration::from_secs(10)).await.unwrap();

    // gRPC with the test CA.
    let ca = Certificate::from_pem(std::fs::read(fixture("ca.pem")).unwrap());
    let channel = Endpoint::from_shared(format!("https://localhost:{}", h.grpc_addr.port()))
        .unwrap()
        .tls_config(
            ClientTlsConfig::new()
                .ca_certificate(ca)
                .domain_name("localhost"),
        )
        .unwrap()
        .connect()
        .await
        .expect("gRPC over TLS");
    let resp = PolicyServiceClient::new(channel)
        .infer_once(good_request())
        .await
        .unwrap()
        .into_inner();
    assert_eq!(resp.actions.len(), 28);
    // Plain text is refused on the TLS port.
    let plain = tokio::time::timeout(Duration::from_secs(5), async {
        match common_serve::client_try(h.grpc_addr).await {
            Ok(mut c) => c.infer_once(good_request()).await.is_ok(),
            Err(_) => false,
        }
    })
    .await
    .unwrap_or(false);
    assert!(!plain, "plain-text gRPC worked on a TLS port");

    // HTTPS.
    let mut s = tls_connect(h.http_addr).await;
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).await.ok();
    let text = String::from_utf8_lossy(&buf);
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(text.ends_with("OK\n"), "{text}");

    // wss:// for the openpi websocket.
    let s = tls_connect(h.ws_addr).await;
    let (mut ws, _) =
        tokio_tungstenite::client_async(format!("wss://localhost:{}/", h.ws_addr.port()), s)
            .await
            .unwrap();
    let first = ws.next().await.unwrap().unwrap();
    assert!(first.is_binary());
    ws.send(tokio_tungstenite::tungstenite::Message::Binary(
        vec![0xc1].into(),
    ))
    .await
    .unwrap();
    assert!(ws.next().await.unwrap().unwrap().is_text());
    h.shutdown().await.unwrap();
}

#[tokio::test]
async fn a_bad_key_file_is_a_clear_startup_error() {
    let config = ServeConfig {
        tls: Some(TlsFiles {
            cert: fixture("server.pem"),
            key: fixture("README.md"),
        }),
        ..ServeConfig::ephemeral()
    };
    let err = start(config, Arc::new(FakeModel::new()))
        .await
        .err()
        .expect("must fail");
    assert!(format!("{err:#}").to_lowercase().contains("key"), "{err:#}");
}
