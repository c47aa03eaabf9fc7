//! The address grammar of an endpoint: `udpout:HOST:PORT`, `udpin:`, `tcpin:`, `tcpout:`, `serial:DEVICE:BAUD`.

use super::*; // the parent's imports, limits and shared types

/// Where an endpoint connects or listens; parsed from `scheme:address` and displayed the same way.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum EndpointSpec {
    /// Send to a fixed `host:port`; accept replies from anyone.
    UdpOut(String),
    /// Listen on `host:port` and reply to every recent sender.
    UdpIn(String),
    /// Listen for TCP clients on `host:port`.
    TcpIn(String),
    /// Connect to a TCP server at `host:port`, reconnecting when it goes away.
    TcpOut(String),
    /// A serial device at a baud rate (bits per second).
    Serial {
        /// Device path, e.g. `/dev/ttyUSB0`.
        path: String,
        /// Baud rate in bits per second, > 0.
        baud: u32,
    },
}

/// Why an endpoint string does not parse; each variant quotes the whole string.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SpecError {
    /// No `scheme:` prefix.
    #[error(
        "endpoint `{spec}`: missing scheme, expected udpout:, udpin:, tcpin:, tcpout: or serial:"
    )]
    MissingScheme {
        /// The string that was parsed.
        spec: String,
    },
    /// The scheme is not one of the five known ones.
    #[error(
        "endpoint `{spec}`: unknown scheme `{scheme}`, expected udpout, udpin, tcpin, tcpout or serial"
    )]
    UnknownScheme {
        /// The string that was parsed.
        spec: String,
        /// The scheme found.
        scheme: String,
    },
    /// `HOST:PORT` lacks the host.
    #[error("endpoint `{spec}`: missing host, expected {scheme}:HOST:PORT")]
    MissingHost {
        /// The string that was parsed.
        spec: String,
        /// The scheme.
        scheme: &'static str,
    },
    /// `HOST:PORT` lacks the port.
    #[error("endpoint `{spec}`: missing port, expected {scheme}:HOST:PORT")]
    MissingPort {
        /// The string that was parsed.
        spec: String,
        /// The scheme.
        scheme: &'static str,
    },
    /// The port is not a number in 0..=65535.
    #[error("endpoint `{spec}`: bad port `{port}`")]
    BadPort {
        /// The string that was parsed.
        spec: String,
        /// The port text.
        port: String,
        /// Why it is not a port.
        #[source]
        source: ParseIntError,
    },
    /// Port 0 means "any port" when binding, but cannot be a destination.
    #[error("endpoint `{spec}`: port 0 cannot be a destination")]
    ZeroDestinationPort {
        /// The string that was parsed.
        spec: String,
    },
    /// `serial:` without a device path.
    #[error("endpoint `{spec}`: missing device, expected serial:DEVICE:BAUD")]
    MissingDevice {
        /// The string that was parsed.
        spec: String,
    },
    /// `serial:DEVICE` without a baud rate.
    #[error("endpoint `{spec}`: missing baud rate, expected serial:DEVICE:BAUD")]
    MissingBaud {
        /// The string that was parsed.
        spec: String,
    },
    /// The baud rate is not a positive integer.
    #[error("endpoint `{spec}`: bad baud rate `{baud}`, expected a positive integer")]
    BadBaud {
        /// The string that was parsed.
        spec: String,
        /// The baud rate text.
        baud: String,
    },
}

impl EndpointSpec {
    /// The scheme, as written before the first `:`.
    pub fn scheme(&self) -> &'static str {
        match self {
            Self::UdpOut(_) => "udpout",
            Self::UdpIn(_) => "udpin",
            Self::TcpIn(_) => "tcpin",
            Self::TcpOut(_) => "tcpout",
            Self::Serial { .. } => "serial",
        }
    }
}

/// Splits `host:port` (IPv6 hosts in brackets, `[::1]:14550`) and checks the port.
fn parse_host_port(spec: &str, scheme: &'static str, rest: &str) -> Result<String, SpecError> {
    let Some((host, port)) = rest.rsplit_once(':').filter(|(_, port)| !port.is_empty()) else {
        return Err(SpecError::MissingPort {
            spec: spec.to_owned(),
            scheme,
        });
    };
    if host.is_empty() || host == "[]" {
        return Err(SpecError::MissingHost {
            spec: spec.to_owned(),
            scheme,
        });
    }
    let port: u16 = port.parse().map_err(|source| SpecError::BadPort {
        spec: spec.to_owned(),
        port: port.to_owned(),
        source,
    })?;
    if port == 0 && matches!(scheme, "udpout" | "tcpout") {
        return Err(SpecError::ZeroDestinationPort {
            spec: spec.to_owned(),
        });
    }
    Ok(rest.to_owned())
}

impl FromStr for EndpointSpec {
    type Err = SpecError;

    fn from_str(spec: &str) -> Result<Self, SpecError> {
        let Some((scheme, rest)) = spec.split_once(':') else {
            return Err(SpecError::MissingScheme {
                spec: spec.to_owned(),
            });
        };
        match scheme {
            "udpout" => parse_host_port(spec, "udpout", rest).map(Self::UdpOut),
            "udpin" => parse_host_port(spec, "udpin", rest).map(Self::UdpIn),
            "tcpin" => parse_host_port(spec, "tcpin", rest).map(Self::TcpIn),
            "tcpout" => parse_host_port(spec, "tcpout", rest).map(Self::TcpOut),
            "serial" => {
                let Some((path, baud)) = rest.rsplit_once(':') else {
                    return Err(if rest.is_empty() {
                        SpecError::MissingDevice {
                            spec: spec.to_owned(),
                        }
                    } else {
                        SpecError::MissingBaud {
                            spec: spec.to_owned(),
                        }
                    });
                };
                if path.is_empty() {
                    return Err(SpecError::MissingDevice {
                        spec: spec.to_owned(),
                    });
                }
                if baud.is_empty() {
                    return Err(SpecError::MissingBaud {
                        spec: spec.to_owned(),
                    });
                }
                match baud.parse::<u32>() {
                    Ok(baud) if baud > 0 => Ok(Self::Serial {
                        path: path.to_owned(),
                        baud,
                    }),
                    _ => Err(SpecError::BadBaud {
                        spec: spec.to_owned(),
                        baud: baud.to_owned(),
                    }),
                }
            }
            _ => Err(SpecError::UnknownScheme {
                spec: spec.to_owned(),
                scheme: scheme.to_owned(),
            }),
        }
    }
}

impl fmt::Display for EndpointSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::UdpOut(addr) | Self::UdpIn(addr) | Self::TcpIn(addr) | Self::TcpOut(addr) => {
                write!(f, "{}:{addr}", self.scheme())
            }
            Self::Serial { path, baud } => write!(f, "serial:{path}:{baud}"),
        }
    }
}
