//! The live view: what the recorder writes, streamed as it writes it to a Foxglove WebSocket
//! server (the `foxglove` crate's live visualization), so that an engineer can open
//! `ws://ADDR` in Foxglove while the graph runs.
//!
//! Every recorded topic ([`crate::TOPICS`]: the occupancy, cost and freespace grids as
//! `foxglove.Grid`, the plans as `foxglove.SceneUpdate`, the critic's metrics and the
//! per-plan latency) becomes a channel of the same name, schema and encoding; each message
//! is the recording's own encoded bytes, with the sensor time as its log time. The server
//! binds where `--live` says; it runs on the foxglove crate's tokio runtime, and a slow
//! client only ever misses messages (the crate's bounded backlog), never holds the
//! recorder back. The server stops when the recorder ends.

use std::net::SocketAddr;
use std::sync::Arc;

use foxglove::{ChannelBuilder, Context, Encode, PartialMetadata, RawChannel, WebSocketServer};

use crate::RecorderError;

/// The live channels and their server.
pub struct LiveSink {
    /// Held for the server's lifetime: the server and the channels keep only weak
    /// references to it.
    _context: Arc<Context>,
    channels: Vec<Arc<RawChannel>>,
    server: Option<foxglove::WebSocketServerHandle>,
    addr: SocketAddr,
}

impl std::fmt::Debug for LiveSink {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("LiveSink")
            .field("addr", &self.addr)
            .field("channels", &self.channels.len())
            .finish_non_exhaustive()
    }
}

/// A topic's schema and message encoding, from its message type.
pub(crate) fn channel_of<M: Encode>(
    ctx: &Arc<Context>,
    addr: SocketAddr,
    topic: &str,
) -> Result<Arc<RawChannel>, RecorderError> {
    ChannelBuilder::new(topic)
        .message_encoding(M::get_message_encoding())
        .schema(M::get_schema())
        .context(ctx)
        .build_raw()
        .map_err(|e| RecorderError::Live {
            addr: addr.to_string(),
            reason: format!("channel {topic}: {e}"),
        })
}

impl LiveSink {
    /// Starts the server at `addr` with `channels` (in [`crate::TOPICS`] order), all in
    /// `ctx`, a context of the recorder's own.
    pub(crate) fn start(
        addr: SocketAddr,
        ctx: &Arc<Context>,
        channels: Vec<Arc<RawChannel>>,
    ) -> Result<Self, RecorderError> {
        let err = |reason: String| RecorderError::Live {
            addr: addr.to_string(),
            reason,
        };
        let server = WebSocketServer::new()
            .name("occ")
            .context(ctx)
            .bind(addr.ip().to_string(), addr.port())
            .start_blocking()
            .map_err(|e| err(e.to_string()))?;
        let addr = SocketAddr::new(addr.ip(), server.port());
        tracing::info!(%addr, "live view: Foxglove WebSocket server listening");
        Ok(Self {
            _context: Arc::clone(ctx),
            channels,
            server: Some(server),
            addr,
        })
    }

    /// The address the server listens on (the port chosen when 0 was asked).
    pub fn addr(&self) -> SocketAddr {
        self.addr
    }

    /// Sends one encoded message on channel `index` ([`crate::TOPICS`] order).
    pub(crate) fn log(&self, index: usize, bytes: &[u8], log_time_ns: u64) {
        if let Some(ch) = self.channels.get(index) {
            ch.log_with_meta(
                bytes,
                PartialMetadata {
                    log_time: Some(log_time_ns),
                },
            );
        }
    }
}

impl Drop for LiveSink {
    fn drop(&mut self) {
        if let Some(server) = self.server.take() {
            server.stop().wait_blocking();
        }
    }
}
