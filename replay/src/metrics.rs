//! The stats HTTP endpoint (tokio): `GET /metrics` (Prometheus text), `GET /stats.json`,
//! `POST /snapshot` (write a snapshot now; answers with its path). Bound to 127.0.0.1.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::server::Shared;

/// Why the endpoint could not start.
#[derive(Debug, thiserror::Error)]
pub enum MetricsError {
    /// Binding the port failed.
    #[error("cannot listen on 127.0.0.1:{port}: {source}")]
    Bind {
        /// The port (0: any).
        port: u16,
        /// The error.
        source: std::io::Error,
    },
}

/// A running endpoint; dropped: stopped.
pub struct MetricsServer {
    /// The bound address.
    pub addr: SocketAddr,
    _rt: tokio::runtime::Runtime,
}

/// Starts the endpoint on `port` (0: a free one) serving `shared`'s stats.
pub fn serve(port: u16, shared: Arc<Shared>) -> Result<MetricsServer, MetricsError> {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .thread_name("replay-metrics")
        .enable_all()
        .build()
        .map_err(|source| MetricsError::Bind { port, source })?;
    let listener = rt
        .block_on(tokio::net::TcpListener::bind(("127.0.0.1", port)))
        .map_err(|source| MetricsError::Bind { port, source })?;
    let addr = listener.local_addr().map_err(|source| MetricsError::Bind { port, source })?;
    rt.spawn(async move {
        loop {
            let Ok((mut sock, _)) = listener.accept().await else { continue };
            let shared = shared.clone();
            tokio::spawn(async move {
                let mut buf = Vec::with_capacity(1024);
                let mut chunk = [0u8; 1024];
                // Read the request head (until the blank line), at most 16 KiB and 5 s.
                while !buf.windows(4).any(|w| w == b"\r\n\r\n") && buf.len() < 16384 {
                    match tokio::time::timeout(Duration::from_secs(5), sock.read(&mut chunk)).await {
                        Ok(Ok(0)) | Ok(Err(_)) | Err(_) => break,
                        Ok(Ok(n)) => buf.extend_from_slice(&chunk[..n]),
                    }
                }
                let req = String::from_utf8_lossy(&buf);
                let line = req.lines().next().unwrap_or_default().to_string();
                let mut parts = line.split_whitespace();
                let (method, path) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
                let (code, ctype, body) = match (method, path) {
                    ("GET", "/metrics") => (200, "text/plain; version=0.0.4", shared.stats().render_prometheus()),
                    ("GET", "/stats.json") => {
                        (200, "application/json", serde_json::to_string(&shared.stats()).unwrap_or_default())
                    }
                    ("POST", "/snapshot") => {
                        let sh = shared.clone();
                        let r =
                            tokio::task::spawn_blocking(move || sh.request_snapshot(Duration::from_secs(600))).await;
                        match r {
                            Ok(Ok(p)) => (200, "text/plain", format!("{}\n", p.display())),
                            Ok(Err(e)) => (500, "text/plain", format!("{e}\n")),
                            Err(e) => (500, "text/plain", format!("{e}\n")),
                        }
                    }
                    _ => (404, "text/plain", "try /metrics, /stats.json or POST /snapshot\n".to_string()),
                };
                let head = format!(
                    "HTTP/1.1 {code} {}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
                    if code == 200 { "OK" } else { "Error" },
                    body.len()
                );
                let _ = sock.write_all(head.as_bytes()).await;
                let _ = sock.write_all(body.as_bytes()).await;
                let _ = sock.shutdown().await;
            });
        }
    });
    Ok(MetricsServer { addr, _rt: rt })
}

/// A blocking HTTP request to the endpoint (for `replay stats` / `replay snapshot`); returns the body.
pub fn http(addr: &str, method: &str, path: &str, timeout: Duration) -> Result<String, std::io::Error> {
    use std::io::{Read, Write};
    let sa: SocketAddr = addr
        .parse()
        .map_err(|e| std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("address {addr}: {e}")))?;
    let mut s = std::net::TcpStream::connect_timeout(&sa, timeout)?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))?;
    let req = format!("{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Length: 0\r\nConnection: close\r\n\r\n");
    s.write_all(req.as_bytes())?;
    let mut out = String::new();
    s.read_to_string(&mut out)?;
    let (head, body) = out.split_once("\r\n\r\n").unwrap_or((&out, ""));
    if !head.starts_with("HTTP/1.1 200") {
        return Err(std::io::Error::other(format!("{}: {}", head.lines().next().unwrap_or(""), body.trim())));
    }
    Ok(body.to_string())
}
