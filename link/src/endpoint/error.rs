//! What went wrong, and where: [`LinkError`] names the endpoint and the [`Operation`].

use super::*; // the parent's imports, limits and shared types

/// What an endpoint was doing when the operating system said no.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Operation {
    /// Setting a socket option (non-blocking mode).
    Configure,
    /// Accepting a TCP client.
    Accept,
    /// Receiving from a socket or the serial line.
    Receive,
    /// Sending to a UDP peer.
    SendTo(SocketAddr),
    /// Writing to the serial line.
    Write,
}

impl fmt::Display for Operation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Configure => f.write_str("configuring the socket"),
            Self::Accept => f.write_str("accepting a client"),
            Self::Receive => f.write_str("receiving"),
            Self::SendTo(peer) => write!(f, "sending to {peer}"),
            Self::Write => f.write_str("writing"),
        }
    }
}

/// Endpoint failures; each names the endpoint.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The host name did not resolve.
    #[error("endpoint {endpoint}: cannot resolve `{address}`")]
    Resolve {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The `host:port` looked up.
        address: String,
        /// The resolver's reason.
        #[source]
        source: io::Error,
    },
    /// The host name resolved to nothing.
    #[error("endpoint {endpoint}: `{address}` resolves to no socket address")]
    NoAddress {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The `host:port` looked up.
        address: String,
    },
    /// The local address could not be bound.
    #[error("endpoint {endpoint}: cannot bind {address}")]
    Bind {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The address tried.
        address: SocketAddr,
        /// The operating system's reason.
        #[source]
        source: io::Error,
    },
    /// The serial device could not be opened or configured.
    #[error("endpoint {endpoint}: cannot open serial device {path} at {baud} baud")]
    OpenSerial {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// The device path.
        path: String,
        /// The requested baud rate.
        baud: u32,
        /// What serialport reported.
        #[source]
        source: serialport::Error,
    },
    /// A socket or device operation failed.
    #[error("endpoint {endpoint}: {operation} failed")]
    Io {
        /// The endpoint.
        endpoint: EndpointSpec,
        /// What was being done.
        operation: Operation,
        /// The operating system's reason.
        #[source]
        source: io::Error,
    },
}
