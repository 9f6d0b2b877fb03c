//! `sd_notify`: tell systemd (or whoever set `$NOTIFY_SOCKET`) about readiness and liveness.

use std::ffi::OsStr;
use std::os::unix::net::UnixDatagram;

use crate::error::StageError;

/// The environment variable that names the notification socket.
pub const NOTIFY_SOCKET_ENV: &str = "NOTIFY_SOCKET";

/// A notification, as `sd_notify(3)` defines them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdNotify<'a> {
    /// `READY=1`: start-up finished.
    Ready,
    /// `WATCHDOG=1`: still alive (send at least every `WatchdogSec / 2`).
    Watchdog,
    /// `STOPPING=1`: shutting down.
    Stopping,
    /// `STATUS=...`: a free-form status line (no newlines).
    Status(&'a str),
}

impl SdNotify<'_> {
    /// The datagram's text.
    pub fn message(&self) -> String {
        match self {
            Self::Ready => "READY=1".to_string(),
            Self::Watchdog => "WATCHDOG=1".to_string(),
            Self::Stopping => "STOPPING=1".to_string(),
            Self::Status(s) => format!("STATUS={}", s.replace('\n', " ")),
        }
    }
}

/// Send `notification` to `$NOTIFY_SOCKET`. Returns `Ok(false)` (and does nothing) when the
/// variable is unset or empty, `Ok(true)` when the datagram was sent.
pub fn sd_notify(notification: SdNotify<'_>) -> Result<bool, StageError> {
    match std::env::var_os(NOTIFY_SOCKET_ENV) {
        Some(socket) if !socket.is_empty() => {
            sd_notify_to(&socket, notification)?;
            Ok(true)
        }
        _ => Ok(false),
    }
}

/// Send `notification` to the socket named `socket`: a filesystem path, or, when it starts
/// with `@`, a name in Linux's abstract namespace.
pub fn sd_notify_to(socket: &OsStr, notification: SdNotify<'_>) -> Result<(), StageError> {
    let io = |op: &'static str| move |source: std::io::Error| StageError::Io { op, source };
    let message = notification.message();
    let sender = UnixDatagram::unbound().map_err(io("socket(AF_UNIX, SOCK_DGRAM)"))?;
    let bytes = socket.as_encoded_bytes();
    if let Some(name) = bytes.strip_prefix(b"@") {
        #[cfg(target_os = "linux")]
        {
            use std::os::linux::net::SocketAddrExt;
            let addr = std::os::unix::net::SocketAddr::from_abstract_name(name)
                .map_err(io("abstract socket address"))?;
            sender
                .send_to_addr(message.as_bytes(), &addr)
                .map_err(io("sendto($NOTIFY_SOCKET)"))?;
            return Ok(());
        }
        #[cfg(not(target_os = "linux"))]
        {
            let _ = name;
            return Err(StageError::config(
                NOTIFY_SOCKET_ENV,
                "abstract socket names are Linux-only",
            ));
        }
    }
    sender
        .send_to(message.as_bytes(), socket)
        .map_err(io("sendto($NOTIFY_SOCKET)"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn receive(socket: &UnixDatagram) -> String {
        socket
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let mut buf = [0u8; 256];
        let n = socket.recv(&mut buf).unwrap();
        String::from_utf8(buf[..n].to_vec()).unwrap()
    }

    #[test]
    fn notifies_a_socket_bound_at_a_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("notify.sock");
        let socket = UnixDatagram::bind(&path).unwrap();
        for (n, expected) in [
            (SdNotify::Ready, "READY=1"),
            (SdNotify::Watchdog, "WATCHDOG=1"),
            (SdNotify::Stopping, "STOPPING=1"),
            (SdNotify::Status("a\nb"), "STATUS=a b"),
        ] {
            sd_notify_to(path.as_os_str(), n).unwrap();
            assert_eq!(receive(&socket), expected);
        }
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn notifies_a_socket_in_the_abstract_namespace() {
        use std::os::linux::net::SocketAddrExt;
        let name = format!("occ-stage-test-{}", std::process::id());
        let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes()).unwrap();
        let socket = UnixDatagram::bind_addr(&addr).unwrap();
        let target = format!("@{name}");
        sd_notify_to(OsStr::new(&target), SdNotify::Ready).unwrap();
        assert_eq!(receive(&socket), "READY=1");
    }

    #[test]
    fn a_missing_socket_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("absent.sock");
        assert!(sd_notify_to(path.as_os_str(), SdNotify::Ready).is_err());
    }
}
