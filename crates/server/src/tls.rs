//! The TLS side of the listener: each accepted connection's handshake runs in its own task (a
//! slow or silent client holds up no one else), bounded by [`HANDSHAKE_TIMEOUT`]; failed
//! handshakes are logged and dropped, and the rest reach tonic as ready TLS streams. The server
//! runs the acceptor itself rather than through tonic's `tls_config`, which takes a fixed
//! certificate, so that `ope_tls`'s reloading certificate is used.

use std::sync::Arc;
use std::time::Duration;

use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;
use tokio_rustls::{rustls::ServerConfig, server::TlsStream, TlsAcceptor};
use tokio_stream::{wrappers::ReceiverStream, Stream};

/// Longest a client may take to finish its handshake.
pub(crate) const HANDSHAKE_TIMEOUT: Duration = Duration::from_secs(10);

/// Handshakes finished but not yet taken by the server.
const READY_CONNECTIONS: usize = 64;

/// TLS connections accepted on `listener` until the returned stream is dropped.
pub(crate) fn incoming(
    listener: TcpListener,
    config: Arc<ServerConfig>,
) -> impl Stream<Item = Result<TlsStream<TcpStream>, std::io::Error>> {
    let acceptor = TlsAcceptor::from(config);
    let (ready_tx, ready_rx) = mpsc::channel(READY_CONNECTIONS);
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                _ = ready_tx.closed() => return,
                accepted = listener.accept() => accepted,
            };
            let (tcp, peer) = match accepted {
                Ok(connection) => connection,
                // Out of file descriptors and the like: pass it on, as a plain listener would.
                Err(e) => {
                    if ready_tx.send(Err(e)).await.is_err() {
                        return;
                    }
                    continue;
                }
            };
            let (acceptor, ready_tx) = (acceptor.clone(), ready_tx.clone());
            tokio::spawn(async move {
                match tokio::time::timeout(HANDSHAKE_TIMEOUT, acceptor.accept(tcp)).await {
                    Ok(Ok(tls)) => {
                        let _ = ready_tx.send(Ok(tls)).await;
                    }
                    Ok(Err(e)) => tracing::debug!(%peer, error = %e, "TLS handshake failed"),
                    Err(_) => tracing::debug!(%peer, "TLS handshake timed out"),
                }
            });
        }
    });
    ReceiverStream::new(ready_rx)
}
