//! Serving an axum router (the HTTP and websocket ports) with the connection limits that
//! `axum::serve` leaves unset: a cap on open connections and a timeout for reading request headers
//! (which also closes keep-alive connections that stay idle that long). Bodies are read by the
//! handlers themselves, under their own timeout, after the API key was checked.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use axum::body::Body;
use axum::extract::Request;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use hyper_util::service::TowerToHyperService;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::sync::{watch, Semaphore};
use tower::ServiceExt;

/// Limits of one HTTP listener.
#[derive(Clone, Debug)]
pub struct ConnLimits {
    /// Most connections open at once; more are closed as soon as they are accepted.
    pub max_connections: usize,
    /// Longest wait for a request's headers, from the first byte or from the end of the previous
    /// response on a kept-alive connection.
    pub header_read_timeout: Duration,
}

/// HTTP/2 streams one connection may have open on these ports (curl and probes use one).
const MAX_H2_STREAMS: u32 = 64;

/// Serves `app` on `listener` until `stop` resolves, then finishes the open requests (graceful
/// shutdown of every connection) and returns.
pub async fn serve<L>(
    mut listener: L,
    app: Router,
    limits: ConnLimits,
    stop: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()>
where
    L: axum::serve::Listener,
    L::Io: AsyncRead + AsyncWrite + Unpin + Send + 'static,
    L::Addr: std::fmt::Debug + Send + 'static,
{
    let permits = Arc::new(Semaphore::new(limits.max_connections.max(1)));
    let (shutdown_tx, _) = watch::channel(false);
    // Every connection task holds a receiver; `closed()` resolves when the last one ends.
    let (done_tx, done_rx) = watch::channel(());
    tokio::pin!(stop);
    loop {
        let (io, addr) = tokio::select! {
            c = listener.accept() => c,
            _ = &mut stop => break,
        };
        let Ok(permit) = permits.clone().try_acquire_owned() else {
            tracing::debug!(
                ?addr,
                max = limits.max_connections,
                "connection limit reached; closing the new connection"
            );
            drop(io);
            continue;
        };
        let service = TowerToHyperService::new(
            app.clone()
                .map_request(|req: Request<Incoming>| req.map(Body::new)),
        );
        let mut shutdown = shutdown_tx.subscribe();
        let done = done_rx.clone();
        let header_timeout = limits.header_read_timeout;
        tokio::spawn(async move {
            let mut builder = auto::Builder::new(TokioExecutor::new());
            builder
                .http1()
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout);
            builder
                .http2()
                .timer(TokioTimer::new())
                .max_concurrent_streams(MAX_H2_STREAMS)
                // Websockets over HTTP/2 (RFC 8441), as axum::serve enables.
                .enable_connect_protocol();
            let conn = builder.serve_connection_with_upgrades(TokioIo::new(io), service);
            tokio::pin!(conn);
            tokio::select! {
                r = conn.as_mut() => {
                    if let Err(e) = r {
                        tracing::debug!(?addr, error = %e, "connection ended with an error");
                    }
                }
                _ = async { drop(shutdown.wait_for(|s| *s).await) } => {
                    conn.as_mut().graceful_shutdown();
                    let _ = conn.await;
                }
            }
            drop(permit);
            drop(done);
        });
    }
    // Free the port before waiting for the connections.
    drop(listener);
    let _ = shutdown_tx.send(true);
    drop(done_rx);
    done_tx.closed().await;
    Ok(())
}
