//! The systemd notify protocol (`sd_notify`), without libsystemd.
//!
//! Owns sending `READY=1`, `WATCHDOG=1`, `STATUS=…` and `STOPPING=1` as
//! datagrams to the socket named by `$NOTIFY_SOCKET` (a path, or an abstract
//! name starting with `@`), and reading `$WATCHDOG_USEC`. Without the
//! variable (not under systemd) every call is a no-op. Never blocks: a
//! failed send is logged once and dropped.

use std::os::unix::net::UnixDatagram;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// A connection to the service manager, or nothing.
#[derive(Debug)]
pub struct Notifier {
    sock: Option<(UnixDatagram, String)>,
    warned: AtomicBool,
}

impl Notifier {
    /// From `$NOTIFY_SOCKET`; a no-op notifier when it is unset or unusable.
    pub fn from_env() -> Notifier {
        Notifier::new(std::env::var("NOTIFY_SOCKET").ok().as_deref())
    }

    /// For a given socket name (tests), or `None` for a no-op.
    pub fn new(name: Option<&str>) -> Notifier {
        let sock = name.filter(|n| !n.is_empty()).and_then(|n| {
            let s = UnixDatagram::unbound().ok()?;
            s.set_nonblocking(true).ok()?;
            Some((s, n.to_string()))
        });
        Notifier {
            sock,
            warned: AtomicBool::new(false),
        }
    }

    /// True when there is a service manager to talk to.
    pub fn enabled(&self) -> bool {
        self.sock.is_some()
    }

    fn send(&self, msg: &str) {
        let Some((sock, name)) = &self.sock else {
            return;
        };
        let r = if let Some(abs) = name.strip_prefix('@') {
            send_abstract(sock, abs, msg)
        } else {
            sock.send_to(msg.as_bytes(), name).map(|_| ())
        };
        if let Err(e) = r {
            if !self.warned.swap(true, Ordering::Relaxed) {
                tracing::warn!(error = %e, socket = %name, "cannot notify the service manager");
            }
        }
    }

    pub fn ready(&self) {
        self.send("READY=1");
    }

    pub fn watchdog(&self) {
        self.send("WATCHDOG=1");
    }

    pub fn stopping(&self) {
        self.send("STOPPING=1");
    }

    /// One line of status for `systemctl status`.
    pub fn status(&self, text: &str) {
        let line: String = text.chars().filter(|c| *c != '\n').collect();
        self.send(&format!("STATUS={line}"));
    }
}

#[cfg(target_os = "linux")]
fn send_abstract(sock: &UnixDatagram, name: &str, msg: &str) -> std::io::Result<()> {
    use std::os::linux::net::SocketAddrExt;
    let addr = std::os::unix::net::SocketAddr::from_abstract_name(name.as_bytes())?;
    sock.send_to_addr(msg.as_bytes(), &addr).map(|_| ())
}

#[cfg(not(target_os = "linux"))]
fn send_abstract(_sock: &UnixDatagram, _name: &str, _msg: &str) -> std::io::Result<()> {
    Err(std::io::Error::new(
        std::io::ErrorKind::Unsupported,
        "abstract sockets",
    ))
}

/// The watchdog interval systemd expects (`$WATCHDOG_USEC`), if any.
pub fn watchdog_interval() -> Option<Duration> {
    let usec: u64 = std::env::var("WATCHDOG_USEC").ok()?.parse().ok()?;
    (usec > 0).then(|| Duration::from_micros(usec))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn messages_reach_a_path_socket_in_order() {
        let dir = std::env::temp_dir().join(format!("fusemap-notify-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("notify.sock");
        let _ = std::fs::remove_file(&path);
        let server = UnixDatagram::bind(&path).expect("bind");
        server
            .set_read_timeout(Some(Duration::from_secs(2)))
            .expect("timeout");
        let n = Notifier::new(path.to_str());
        assert!(n.enabled());
        n.ready();
        n.status("mapping: 12 scans\nignored");
        n.watchdog();
        n.stopping();
        let mut got = vec![];
        let mut buf = [0u8; 256];
        for _ in 0..4 {
            let k = server.recv(&mut buf).expect("datagram");
            got.push(String::from_utf8_lossy(&buf[..k]).to_string());
        }
        assert_eq!(
            got,
            [
                "READY=1",
                "STATUS=mapping: 12 scansignored",
                "WATCHDOG=1",
                "STOPPING=1"
            ]
        );
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn without_a_socket_it_is_silent() {
        let n = Notifier::new(None);
        assert!(!n.enabled());
        n.ready();
    }
}
