//! Byte transports for the cell's serial devices.
//!
//! A driver is protocol logic over anything that is `AsyncRead + AsyncWrite`
//! ([`Transport`]): a USB serial port (KFLOP's FTDI device, udev name
//! `/dev/kflop`; grbl's `/dev/ttyACM0`), the KMotionServer socket (TCP or the
//! KMotionX Unix socket `/tmp/kmotionsocket`, PROTOCOLS.md "KFLOP"), or a
//! pseudo-terminal whose other side is a simulator. The simulator serves the
//! pty master and the driver opens the slave path exactly as it opens a
//! serial device, so the code under test is the code that runs the cell.

use std::future::Future;
use std::io;
use std::path::{Path, PathBuf};
use std::pin::Pin;

use tokio::io::{AsyncRead, AsyncWrite};
use tokio_serial::SerialPortBuilderExt;

/// A bidirectional byte stream to a device.
pub trait Transport: AsyncRead + AsyncWrite + Unpin + Send + 'static {}
impl<T: AsyncRead + AsyncWrite + Unpin + Send + 'static> Transport for T {}

/// A boxed transport, for drivers that pick the link at run time.
pub type BoxTransport = Box<dyn Transport>;

/// Opens (or reopens, after a link loss) the transport; a driver calls it
/// from its reconnect loop.
pub type Connector<T> =
    Box<dyn Fn() -> Pin<Box<dyn Future<Output = io::Result<T>> + Send>> + Send + Sync>;

/// Where a device is, as written in config.toml's `device` keys.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// A serial device path (also a pty slave path).
    Serial { path: PathBuf, baud: u32 },
    /// `tcp:HOST:PORT`.
    Tcp(String),
    /// `unix:PATH`.
    Unix(PathBuf),
}

impl Endpoint {
    /// Parses `tcp:HOST:PORT`, `unix:PATH`, or a device path.
    pub fn parse(device: &str, baud: u32) -> Result<Endpoint, String> {
        if let Some(addr) = device.strip_prefix("tcp:") {
            if !addr.contains(':') {
                return Err(format!(
                    "device {device:?}: expected tcp:HOST:PORT, e.g. tcp:192.168.1.20:5000"
                ));
            }
            Ok(Endpoint::Tcp(addr.to_owned()))
        } else if let Some(path) = device.strip_prefix("unix:") {
            Ok(Endpoint::Unix(PathBuf::from(path)))
        } else if device.is_empty() {
            Err("device is empty: give a serial path, tcp:HOST:PORT or unix:PATH".to_owned())
        } else {
            Ok(Endpoint::Serial {
                path: PathBuf::from(device),
                baud,
            })
        }
    }

    /// Opens the endpoint.
    pub async fn open(&self) -> io::Result<BoxTransport> {
        match self {
            Endpoint::Serial { path, baud } => Ok(Box::new(open_serial(path, *baud)?)),
            Endpoint::Tcp(addr) => {
                let stream = tokio::net::TcpStream::connect(addr).await?;
                stream.set_nodelay(true)?;
                Ok(Box::new(stream))
            }
            Endpoint::Unix(path) => Ok(Box::new(tokio::net::UnixStream::connect(path).await?)),
        }
    }

    /// A connector that reopens this endpoint on every call.
    pub fn connector(self) -> Connector<BoxTransport> {
        let endpoint = std::sync::Arc::new(self);
        Box::new(move || {
            let endpoint = endpoint.clone();
            Box::pin(async move { endpoint.open().await })
        })
    }
}

/// Opens a serial device (or pty slave) raw, 8N1, no flow control, with an
/// exclusive lock so a second daemon cannot talk over this one.
pub fn open_serial(path: &Path, baud: u32) -> io::Result<tokio_serial::SerialStream> {
    let name = path.to_string_lossy();
    tokio_serial::new(name, baud)
        .data_bits(tokio_serial::DataBits::Eight)
        .parity(tokio_serial::Parity::None)
        .stop_bits(tokio_serial::StopBits::One)
        .flow_control(tokio_serial::FlowControl::None)
        .open_native_async()
        .map_err(|e| {
            io::Error::new(
                io::ErrorKind::NotFound,
                format!(
                    "cannot open serial device {}: {e} (is it plugged in, and is the user in the dialout group?)",
                    path.display()
                ),
            )
        })
}

/// A pseudo-terminal for a simulator: it serves `master`; a driver opens
/// `path` (the slave) like a serial port. Both ends are raw (no echo, no line
/// editing). The slave end stays open here too, so the master does not read
/// EIO between a driver closing and reopening the port, as a USB device
/// stays present while no program has it open.
pub struct SimPty {
    pub master: tokio_serial::SerialStream,
    slave: tokio_serial::SerialStream,
}

impl SimPty {
    pub fn open() -> io::Result<SimPty> {
        let (master, slave) = tokio_serial::SerialStream::pair().map_err(io::Error::other)?;
        Ok(SimPty { master, slave })
    }

    /// The slave's device path (`/dev/pts/N`).
    pub fn path(&self) -> io::Result<PathBuf> {
        use tokio_serial::SerialPort;
        self.slave
            .name()
            .map(PathBuf::from)
            .ok_or_else(|| io::Error::other("pty has no slave name"))
    }

    /// Points `link` (e.g. `…/kflop`, as udev points `/dev/kflop`) at this
    /// pty's slave, replacing an older link.
    pub fn link_at(&self, link: &Path) -> io::Result<()> {
        let target = self.path()?;
        match std::fs::remove_file(link) {
            Ok(()) => {}
            Err(e) if e.kind() == io::ErrorKind::NotFound => {}
            Err(e) => return Err(e),
        }
        std::os::unix::fs::symlink(target, link)
    }
}
