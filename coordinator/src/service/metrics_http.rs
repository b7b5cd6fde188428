//! The Prometheus endpoint (`serve --metrics-listen ADDR`, path `/metrics`): plain HTTP/1.1, one request per
//! connection, each answered from a fresh snapshot of the owner task rendered by [`Metrics`].

use crate::service::metrics::Metrics;
use crate::service::owner::OwnerHandle;
use crate::service::store::Store;
use std::sync::Arc;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

/// Serves `/metrics` over plain HTTP/1.1 on `listener` until the task is aborted: one request per connection,
/// answered from a fresh owner snapshot.
pub async fn serve(
    listener: tokio::net::TcpListener,
    metrics: Arc<Metrics>,
    owner: OwnerHandle,
    store: Store,
) {
    loop {
        let Ok((mut sock, _)) = listener.accept().await else {
            continue;
        };
        let (metrics, owner, store) = (metrics.clone(), owner.clone(), store.clone());
        tokio::spawn(async move {
            let mut buf = vec![0u8; 4096];
            let mut n = 0;
            // read the request head (bounded); the body, if any, is ignored
            while n < buf.len() {
                match tokio::time::timeout(
                    std::time::Duration::from_secs(5),
                    sock.read(&mut buf[n..]),
                )
                .await
                {
                    Ok(Ok(0)) | Err(_) | Ok(Err(_)) => break,
                    Ok(Ok(k)) => {
                        n += k;
                        if buf[..n].windows(4).any(|w| w == b"\r\n\r\n") {
                            break;
                        }
                    }
                }
            }
            let head = String::from_utf8_lossy(&buf[..n]);
            let path = head.split_whitespace().nth(1).unwrap_or("");
            let method = head.split_whitespace().next().unwrap_or("");
            let (status, ctype, body) = if method != "GET" {
                (
                    "405 Method Not Allowed",
                    "text/plain",
                    "only GET\n".to_string(),
                )
            } else if path == "/metrics" || path.starts_with("/metrics?") {
                match owner.metrics_snapshot().await {
                    Ok(snap) => (
                        "200 OK",
                        "application/openmetrics-text; version=1.0.0; charset=utf-8",
                        metrics.render(&snap, store.wal_stats()),
                    ),
                    Err(e) => ("503 Service Unavailable", "text/plain", format!("{e}\n")),
                }
            } else {
                ("404 Not Found", "text/plain", "try /metrics\n".to_string())
            };
            let resp = format!(
                "HTTP/1.1 {status}\r\ncontent-type: {ctype}\r\ncontent-length: {}\r\nconnection: close\r\n\r\n{body}",
                body.len()
            );
            let _ = sock.write_all(resp.as_bytes()).await;
            let _ = sock.shutdown().await;
        });
    }
}
