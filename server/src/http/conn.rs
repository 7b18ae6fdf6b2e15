//! The daemon's accept loop: HTTP/1.1 over hyper with the limits of
//! `[http]` that a router layer cannot enforce, because they act before a
//! request exists: connections in all and per address (one over is closed at
//! once, after a one-line 503), and hyper's header read timeout (a client
//! that sends partial headers and waits is disconnected, the "slowloris"
//! attack). Graceful shutdown as `axum::serve` does it: stop accepting, let
//! each connection finish its request, then return.

use std::collections::HashMap;
use std::future::Future;
use std::net::{IpAddr, SocketAddr};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::body::Body;
use axum::extract::ConnectInfo;
use axum::Router;
use hyper::body::Incoming;
use hyper_util::rt::{TokioIo, TokioTimer};
use tokio::io::AsyncWriteExt;
use tokio::net::TcpListener;
use tower::ServiceExt;

use crate::http_settings::HttpLimits;

/// Counts open connections, in all and per address.
#[derive(Debug, Default)]
pub struct ConnTracker {
    open: Mutex<(usize, HashMap<IpAddr, usize>)>,
    /// When freed memory was last handed back, ms since the epoch.
    last_trim_ms: AtomicU64,
}

/// One counted connection; uncounted when dropped.
#[derive(Debug)]
pub struct ConnGuard {
    tracker: Arc<ConnTracker>,
    ip: IpAddr,
}

impl ConnTracker {
    fn lock(&self) -> std::sync::MutexGuard<'_, (usize, HashMap<IpAddr, usize>)> {
        self.open.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Counts a connection from `ip`, or `None` when a limit is reached.
    pub fn admit(
        self: &Arc<Self>,
        ip: IpAddr,
        max_total: usize,
        max_per_address: usize,
    ) -> Option<ConnGuard> {
        let mut open = self.lock();
        let mine = open.1.get(&ip).copied().unwrap_or(0);
        if open.0 >= max_total || mine >= max_per_address {
            return None;
        }
        open.0 += 1;
        open.1.insert(ip, mine + 1);
        Some(ConnGuard {
            tracker: self.clone(),
            ip,
        })
    }

    /// Open connections in all.
    pub fn open(&self) -> usize {
        self.lock().0
    }
}

impl Drop for ConnGuard {
    fn drop(&mut self) {
        let idle = {
            let mut open = self.tracker.lock();
            open.0 = open.0.saturating_sub(1);
            if let Some(n) = open.1.get_mut(&self.ip) {
                *n -= 1;
                if *n == 0 {
                    open.1.remove(&self.ip);
                }
            }
            open.0 <= 1
        };
        if idle {
            self.tracker.release_freed_memory();
        }
    }
}

impl ConnTracker {
    /// When the daemon falls idle after a burst of connections, hands the
    /// memory they freed back to the system: glibc keeps freed heap pages
    /// in its per-thread arenas, so without this a burst of a few hundred
    /// connections would stay in the RSS for good. At most once a second.
    fn release_freed_memory(&self) {
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_millis() as u64)
            .unwrap_or(0);
        let last = self.last_trim_ms.load(Ordering::Relaxed);
        if now.saturating_sub(last) < 1000
            || self
                .last_trim_ms
                .compare_exchange(last, now, Ordering::Relaxed, Ordering::Relaxed)
                .is_err()
        {
            return;
        }
        #[cfg(all(target_os = "linux", target_env = "gnu"))]
        // SAFETY: malloc_trim only returns free pages to the kernel; it
        // touches no memory in use and is thread-safe (glibc malloc(3)).
        unsafe {
            libc::malloc_trim(0);
        }
    }
}

const REFUSED: &[u8] = b"HTTP/1.1 503 Service Unavailable\r\nconnection: close\r\ncontent-type: text/plain\r\ncontent-length: 59\r\n\r\ntoo many connections: close some or raise [http] in config\n";

/// Serves `router` on `listener` until `shutdown` completes, then waits for
/// the open requests to finish.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: HttpLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> std::io::Result<()> {
    let tracker = Arc::new(ConnTracker::default());
    let (stop_tx, stop_rx) = tokio::sync::watch::channel(false);
    // Every connection task holds a clone; `closed()` resolves when all are gone.
    let (done_tx, done_rx) = tokio::sync::watch::channel(());
    let mut shutdown = std::pin::pin!(shutdown);
    let header_timeout = Duration::from_millis(limits.header_read_timeout_ms);
    loop {
        let (mut stream, peer) = tokio::select! {
            accepted = listener.accept() => match accepted {
                Ok(a) => a,
                Err(e) => {
                    // EMFILE and friends: back off instead of spinning.
                    tracing::warn!("cannot accept a connection: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            () = &mut shutdown => break,
        };
        let Some(guard) = tracker.admit(
            peer.ip(),
            limits.max_connections,
            limits.max_connections_per_address,
        ) else {
            tracing::warn!(peer = %peer, "connection refused: the connection limit is reached");
            tokio::spawn(async move {
                let _ =
                    tokio::time::timeout(Duration::from_secs(1), stream.write_all(REFUSED)).await;
            });
            continue;
        };
        let router = router.clone();
        let mut stop_rx = stop_rx.clone();
        let done_rx = done_rx.clone();
        tokio::spawn(async move {
            let _guard = guard;
            let _done = done_rx;
            let _ = stream.set_nodelay(true);
            let service = hyper::service::service_fn(move |mut req: hyper::Request<Incoming>| {
                req.extensions_mut().insert(ConnectInfo::<SocketAddr>(peer));
                router.clone().oneshot(req.map(Body::new))
            });
            let mut builder = hyper::server::conn::http1::Builder::new();
            builder
                .timer(TokioTimer::new())
                .header_read_timeout(header_timeout)
                .keep_alive(true);
            let conn = builder
                .serve_connection(TokioIo::new(stream), service)
                .with_upgrades();
            let mut conn = std::pin::pin!(conn);
            tokio::select! {
                result = conn.as_mut() => {
                    if let Err(e) = result {
                        tracing::debug!(peer = %peer, "connection ended: {e}");
                    }
                    return;
                }
                _ = stop_rx.wait_for(|s| *s) => {}
            }
            conn.as_mut().graceful_shutdown();
            let _ = conn.await;
        });
    }
    drop(listener);
    let _ = stop_tx.send(true);
    drop(done_rx);
    done_tx.closed().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn connections_are_counted_in_all_and_per_address() {
        let t = Arc::new(ConnTracker::default());
        let a: IpAddr = "10.0.0.1".parse().unwrap();
        let b: IpAddr = "10.0.0.2".parse().unwrap();
        let a1 = t.admit(a, 3, 2).unwrap();
        let _a2 = t.admit(a, 3, 2).unwrap();
        assert!(t.admit(a, 3, 2).is_none(), "per address");
        let _b1 = t.admit(b, 3, 2).unwrap();
        assert!(t.admit(b, 3, 2).is_none(), "in all");
        drop(a1);
        assert_eq!(t.open(), 2);
        assert!(t.admit(b, 3, 2).is_some(), "a closed one frees its place");
    }
}
