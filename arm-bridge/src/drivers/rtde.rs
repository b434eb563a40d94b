//! The RTDE codec (Universal Robots' Real-Time Data Exchange, TCP port 30004), protocol version 2,
//! written from the protocol description: every package is a big-endian `u16` size (header
//! included), a `u8` type, then its payload. Both directions are encoded and decoded, so the same
//! code serves the driver and the fake controller of the tests.

use tokio::io::{AsyncRead, AsyncReadExt};

/// The RTDE TCP port of a UR controller.
pub const PORT: u16 = 30004;
/// The protocol version this codec speaks.
pub const PROTOCOL_VERSION: u16 = 2;
/// Bytes of a package header.
pub const HEADER_LEN: usize = 3;

/// Package type bytes (ASCII letters).
pub mod kind {
    /// Request protocol version / its answer.
    pub const REQUEST_PROTOCOL_VERSION: u8 = b'V';
    /// Get the controller version / its answer.
    pub const GET_URCONTROL_VERSION: u8 = b'v';
    /// A text message (errors, warnings, info) from either side.
    pub const TEXT_MESSAGE: u8 = b'M';
    /// A data package: recipe id, then the recipe's fields.
    pub const DATA_PACKAGE: u8 = b'U';
    /// Set up the output recipe (controller to client).
    pub const CONTROL_PACKAGE_SETUP_OUTPUTS: u8 = b'O';
    /// Set up an input recipe (client to controller).
    pub const CONTROL_PACKAGE_SETUP_INPUTS: u8 = b'I';
    /// Start the synchronisation loop.
    pub const CONTROL_PACKAGE_START: u8 = b'S';
    /// Pause the synchronisation loop.
    pub const CONTROL_PACKAGE_PAUSE: u8 = b'P';
}

/// Why bytes are not an RTDE package (or not the expected one).
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum RtdeError {
    /// Fewer bytes than the package needs.
    #[error("truncated RTDE package: {len} bytes, {needed} needed")]
    Truncated { len: usize, needed: usize },
    /// The size field is smaller than the header or disagrees with the bytes.
    #[error("RTDE package size {size} does not fit {len} bytes")]
    BadSize { size: usize, len: usize },
    /// A type byte this codec does not know.
    #[error("unknown RTDE package type 0x{0:02x}")]
    UnknownType(u8),
    /// Bytes after the payload.
    #[error("{extra} trailing bytes in an RTDE {what} package")]
    Trailing { what: &'static str, extra: usize },
    /// Text that is not UTF-8.
    #[error("RTDE text is not UTF-8")]
    BadText,
    /// A field type name outside the protocol's list.
    #[error("unknown RTDE data type {0:?}")]
    UnknownDataType(String),
    /// A payload too large for the u16 size field.
    #[error("RTDE payload of {0} bytes exceeds the u16 size field")]
    TooLarge(usize),
    /// A value does not have the type its recipe says.
    #[error("RTDE value {index} is not a {expected:?}")]
    TypeMismatch { index: usize, expected: DataType },
    /// The socket failed.
    #[error("RTDE i/o: {0}")]
    Io(String),
}

/// The field types of RTDE recipes, as named in setup answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DataType {
    /// 1 byte, 0 or 1.
    Bool,
    /// 1 byte.
    Uint8,
    /// 4 bytes.
    Uint32,
    /// 8 bytes.
    Uint64,
    /// 4 bytes, signed.
    Int32,
    /// 8-byte IEEE 754.
    Double,
    /// 3 doubles.
    Vector3d,
    /// 6 doubles.
    Vector6d,
    /// 6 signed 32-bit integers.
    Vector6Int32,
    /// 6 unsigned 32-bit integers.
    Vector6Uint32,
}

impl DataType {
    /// The protocol's name of the type.
    pub fn name(self) -> &'static str {
        match self {
            DataType::Bool => "BOOL",
            DataType::Uint8 => "UINT8",
            DataType::Uint32 => "UINT32",
            DataType::Uint64 => "UINT64",
            DataType::Int32 => "INT32",
            DataType::Double => "DOUBLE",
            DataType::Vector3d => "VECTOR3D",
            DataType::Vector6d => "VECTOR6D",
            DataType::Vector6Int32 => "VECTOR6INT32",
            DataType::Vector6Uint32 => "VECTOR6UINT32",
        }
    }

    /// Parses a type name of a setup answer.
    pub fn parse(name: &str) -> Result<Self, RtdeError> {
        Ok(match name {
            "BOOL" => DataType::Bool,
            "UINT8" => DataType::Uint8,
            "UINT32" => DataType::Uint32,
            "UINT64" => DataType::Uint64,
            "INT32" => DataType::Int32,
            "DOUBLE" => DataType::Double,
            "VECTOR3D" => DataType::Vector3d,
            "VECTOR6D" => DataType::Vector6d,
            "VECTOR6INT32" => DataType::Vector6Int32,
            "VECTOR6UINT32" => DataType::Vector6Uint32,
            other => return Err(RtdeError::UnknownDataType(other.to_string())),
        })
    }

    fn size(self) -> usize {
        match self {
            DataType::Bool | DataType::Uint8 => 1,
            DataType::Uint32 | DataType::Int32 => 4,
            DataType::Uint64 | DataType::Double => 8,
            DataType::Vector3d => 24,
            DataType::Vector6d => 48,
            DataType::Vector6Int32 | DataType::Vector6Uint32 => 24,
        }
    }
}

/// One field of a data package.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// BOOL
    Bool(bool),
    /// UINT8
    Uint8(u8),
    /// UINT32
    Uint32(u32),
    /// UINT64
    Uint64(u64),
    /// INT32
    Int32(i32),
    /// DOUBLE
    Double(f64),
    /// VECTOR3D
    Vector3d([f64; 3]),
    /// VECTOR6D
    Vector6d([f64; 6]),
    /// VECTOR6INT32
    Vector6Int32([i32; 6]),
    /// VECTOR6UINT32
    Vector6Uint32([u32; 6]),
}

/// Who sent a package: the same type byte means a request one way and an answer the other.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Origin {
    /// The client (the driver).
    Client,
    /// The controller.
    Controller,
}

/// An RTDE package.
#[derive(Debug, Clone, PartialEq)]
pub enum Package {
    /// 'V' from the client: the protocol version it wants.
    RequestProtocolVersion(u16),
    /// 'V' from the controller: whether it accepted.
    ProtocolVersionAccepted(bool),
    /// 'v' from the client (no payload).
    GetControllerVersion,
    /// 'v' from the controller.
    ControllerVersion {
        /// Major version.
        major: u32,
        /// Minor version.
        minor: u32,
        /// Bug-fix version.
        bugfix: u32,
        /// Build number.
        build: u32,
    },
    /// 'M' (version 2 layout): u8 length + message, u8 length + source, u8 warning level.
    TextMessage {
        /// The text.
        message: String,
        /// Who wrote it.
        source: String,
        /// 0 exception, 1 error, 2 warning, 3 info.
        level: u8,
    },
    /// 'O' from the client: output frequency (Hz) and the comma-separated variable names.
    SetupOutputs {
        /// Hz.
        frequency: f64,
        /// Variable names, in order.
        variables: Vec<String>,
    },
    /// 'O' from the controller: the recipe id and the type of each variable
    /// (`NOT_FOUND` for an unknown name).
    OutputsSetup {
        /// Recipe id (0 = refused).
        recipe: u8,
        /// Type names, in order.
        types: Vec<String>,
    },
    /// 'I' from the client: the variable names of an input recipe.
    SetupInputs {
        /// Variable names, in order.
        variables: Vec<String>,
    },
    /// 'I' from the controller: the recipe id and types (`IN_USE` for a taken input).
    InputsSetup {
        /// Recipe id (0 = refused).
        recipe: u8,
        /// Type names, in order.
        types: Vec<String>,
    },
    /// 'S' from the client.
    Start,
    /// 'S' from the controller.
    Started(bool),
    /// 'P' from the client.
    Pause,
    /// 'P' from the controller.
    Paused(bool),
    /// 'U' either way: the recipe id and the encoded fields (see [`encode_values`]).
    Data {
        /// Recipe id.
        recipe: u8,
        /// The fields, big-endian, in recipe order.
        payload: Vec<u8>,
    },
}

impl Package {
    /// The type byte of this package.
    pub fn kind(&self) -> u8 {
        use kind::*;
        match self {
            Package::RequestProtocolVersion(_) | Package::ProtocolVersionAccepted(_) => {
                REQUEST_PROTOCOL_VERSION
            }
            Package::GetControllerVersion | Package::ControllerVersion { .. } => {
                GET_URCONTROL_VERSION
            }
            Package::TextMessage { .. } => TEXT_MESSAGE,
            Package::SetupOutputs { .. } | Package::OutputsSetup { .. } => {
                CONTROL_PACKAGE_SETUP_OUTPUTS
            }
            Package::SetupInputs { .. } | Package::InputsSetup { .. } => {
                CONTROL_PACKAGE_SETUP_INPUTS
            }
            Package::Start | Package::Started(_) => CONTROL_PACKAGE_START,
            Package::Pause | Package::Paused(_) => CONTROL_PACKAGE_PAUSE,
            Package::Data { .. } => DATA_PACKAGE,
        }
    }

    /// The package as bytes, header included.
    pub fn encode(&self) -> Result<Vec<u8>, RtdeError> {
        let mut p = Vec::new();
        match self {
            Package::RequestProtocolVersion(v) => p.extend_from_slice(&v.to_be_bytes()),
            Package::ProtocolVersionAccepted(b) | Package::Started(b) | Package::Paused(b) => {
                p.push(u8::from(*b))
            }
            Package::GetControllerVersion | Package::Start | Package::Pause => {}
            Package::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            } => {
                for v in [major, minor, bugfix, build] {
                    p.extend_from_slice(&v.to_be_bytes());
                }
            }
            Package::TextMessage {
                message,
                source,
                level,
            } => {
                for text in [message, source] {
                    let len =
                        u8::try_from(text.len()).map_err(|_| RtdeError::TooLarge(text.len()))?;
                    p.push(len);
                    p.extend_from_slice(text.as_bytes());
                }
                p.push(*level);
            }
            Package::SetupOutputs {
                frequency,
                variables,
            } => {
                p.extend_from_slice(&frequency.to_be_bytes());
                p.extend_from_slice(variables.join(",").as_bytes());
            }
            Package::SetupInputs { variables } => {
                p.extend_from_slice(variables.join(",").as_bytes())
            }
            Package::OutputsSetup { recipe, types } | Package::InputsSetup { recipe, types } => {
                p.push(*recipe);
                p.extend_from_slice(types.join(",").as_bytes());
            }
            Package::Data { recipe, payload } => {
                p.push(*recipe);
                p.extend_from_slice(payload);
            }
        }
        let size = p.len() + HEADER_LEN;
        let size16 = u16::try_from(size).map_err(|_| RtdeError::TooLarge(size))?;
        let mut out = Vec::with_capacity(size);
        out.extend_from_slice(&size16.to_be_bytes());
        out.push(self.kind());
        out.extend_from_slice(&p);
        Ok(out)
    }

    /// Decodes one whole package (header included) sent by `from`.
    pub fn decode(bytes: &[u8], from: Origin) -> Result<Package, RtdeError> {
        if bytes.len() < HEADER_LEN {
            return Err(RtdeError::Truncated {
                len: bytes.len(),
                needed: HEADER_LEN,
            });
        }
        let size = usize::from(u16::from_be_bytes([bytes[0], bytes[1]]));
        if size < HEADER_LEN || size != bytes.len() {
            return Err(RtdeError::BadSize {
                size,
                len: bytes.len(),
            });
        }
        Self::decode_payload(bytes[2], &bytes[HEADER_LEN..], from)
    }

    /// Decodes the payload of a package of type `kind` sent by `from`.
    pub fn decode_payload(kind: u8, p: &[u8], from: Origin) -> Result<Package, RtdeError> {
        let mut r = Reader { p, at: 0 };
        let pkg = match (kind, from) {
            (kind::REQUEST_PROTOCOL_VERSION, Origin::Client) => {
                Package::RequestProtocolVersion(r.u16()?)
            }
            (kind::REQUEST_PROTOCOL_VERSION, Origin::Controller) => {
                Package::ProtocolVersionAccepted(r.u8()? != 0)
            }
            (kind::GET_URCONTROL_VERSION, Origin::Client) => Package::GetControllerVersion,
            (kind::GET_URCONTROL_VERSION, Origin::Controller) => Package::ControllerVersion {
                major: r.u32()?,
                minor: r.u32()?,
                bugfix: r.u32()?,
                build: r.u32()?,
            },
            (kind::TEXT_MESSAGE, _) => {
                let n = usize::from(r.u8()?);
                let message = r.text(n)?;
                let n = usize::from(r.u8()?);
                let source = r.text(n)?;
                Package::TextMessage {
                    message,
                    source,
                    level: r.u8()?,
                }
            }
            (kind::CONTROL_PACKAGE_SETUP_OUTPUTS, Origin::Client) => {
                let frequency = f64::from_be_bytes(r.array()?);
                Package::SetupOutputs {
                    frequency,
                    variables: r.list()?,
                }
            }
            (kind::CONTROL_PACKAGE_SETUP_OUTPUTS, Origin::Controller) => Package::OutputsSetup {
                recipe: r.u8()?,
                types: r.list()?,
            },
            (kind::CONTROL_PACKAGE_SETUP_INPUTS, Origin::Client) => Package::SetupInputs {
                variables: r.list()?,
            },
            (kind::CONTROL_PACKAGE_SETUP_INPUTS, Origin::Controller) => Package::InputsSetup {
                recipe: r.u8()?,
                types: r.list()?,
            },
            (kind::CONTROL_PACKAGE_START, Origin::Client) => Package::Start,
            (kind::CONTROL_PACKAGE_START, Origin::Controller) => Package::Started(r.u8()? != 0),
            (kind::CONTROL_PACKAGE_PAUSE, Origin::Client) => Package::Pause,
            (kind::CONTROL_PACKAGE_PAUSE, Origin::Controller) => Package::Paused(r.u8()? != 0),
            (kind::DATA_PACKAGE, _) => {
                let recipe = r.u8()?;
                let payload = p[r.at..].to_vec();
                r.at = p.len();
                Package::Data { recipe, payload }
            }
            (other, _) => return Err(RtdeError::UnknownType(other)),
        };
        if r.at != p.len() {
            return Err(RtdeError::Trailing {
                what: kind_name(kind),
                extra: p.len() - r.at,
            });
        }
        Ok(pkg)
    }
}

fn kind_name(kind: u8) -> &'static str {
    match kind {
        kind::REQUEST_PROTOCOL_VERSION => "request protocol version",
        kind::GET_URCONTROL_VERSION => "controller version",
        kind::TEXT_MESSAGE => "text message",
        kind::DATA_PACKAGE => "data",
        kind::CONTROL_PACKAGE_SETUP_OUTPUTS => "setup outputs",
        kind::CONTROL_PACKAGE_SETUP_INPUTS => "setup inputs",
        kind::CONTROL_PACKAGE_START => "start",
        kind::CONTROL_PACKAGE_PAUSE => "pause",
        _ => "unknown",
    }
}

struct Reader<'a> {
    p: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], RtdeError> {
        let end = self.at + n;
        if end > self.p.len() {
            return Err(RtdeError::Truncated {
                len: self.p.len(),
                needed: end,
            });
        }
        let s = &self.p[self.at..end];
        self.at = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], RtdeError> {
        let s = self.take(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn u8(&mut self) -> Result<u8, RtdeError> {
        Ok(self.array::<1>()?[0])
    }
    fn u16(&mut self) -> Result<u16, RtdeError> {
        Ok(u16::from_be_bytes(self.array()?))
    }
    fn u32(&mut self) -> Result<u32, RtdeError> {
        Ok(u32::from_be_bytes(self.array()?))
    }
    fn text(&mut self, n: usize) -> Result<String, RtdeError> {
        let s = self.take(n)?;
        String::from_utf8(s.to_vec()).map_err(|_| RtdeError::BadText)
    }
    /// The rest of the payload, a comma-separated list.
    fn list(&mut self) -> Result<Vec<String>, RtdeError> {
        let n = self.p.len() - self.at;
        let s = self.text(n)?;
        Ok(if s.is_empty() {
            Vec::new()
        } else {
            s.split(',').map(str::to_string).collect()
        })
    }
}

/// The types of a setup answer, checked against what the client needs.
pub fn parse_types(types: &[String]) -> Result<Vec<DataType>, RtdeError> {
    types.iter().map(|t| DataType::parse(t)).collect()
}

/// Encodes the fields of a data package, checking each against its recipe type.
pub fn encode_values(recipe: &[DataType], values: &[Value]) -> Result<Vec<u8>, RtdeError> {
    if recipe.len() != values.len() {
        return Err(RtdeError::BadSize {
            size: recipe.len(),
            len: values.len(),
        });
    }
    let mut out = Vec::new();
    for (index, (t, v)) in recipe.iter().zip(values).enumerate() {
        match (t, v) {
            (DataType::Bool, Value::Bool(b)) => out.push(u8::from(*b)),
            (DataType::Uint8, Value::Uint8(x)) => out.push(*x),
            (DataType::Uint32, Value::Uint32(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Uint64, Value::Uint64(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Int32, Value::Int32(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Double, Value::Double(x)) => out.extend_from_slice(&x.to_be_bytes()),
            (DataType::Vector3d, Value::Vector3d(xs)) => xs
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            (DataType::Vector6d, Value::Vector6d(xs)) => xs
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            (DataType::Vector6Int32, Value::Vector6Int32(xs)) => xs
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            (DataType::Vector6Uint32, Value::Vector6Uint32(xs)) => xs
                .iter()
                .for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            _ => {
                return Err(RtdeError::TypeMismatch {
                    index,
                    expected: *t,
                })
            }
        }
    }
    Ok(out)
}

/// Decodes the fields of a data package by its recipe; refuses short or long payloads.
pub fn decode_values(recipe: &[DataType], payload: &[u8]) -> Result<Vec<Value>, RtdeError> {
    let needed: usize = recipe.iter().map(|t| t.size()).sum();
    if payload.len() != needed {
        return Err(RtdeError::BadSize {
            size: needed,
            len: payload.len(),
        });
    }
    let mut r = Reader { p: payload, at: 0 };
    let mut out = Vec::with_capacity(recipe.len());
    for t in recipe {
        let f = |r: &mut Reader| -> Result<f64, RtdeError> { Ok(f64::from_be_bytes(r.array()?)) };
        out.push(match t {
            DataType::Bool => Value::Bool(r.u8()? != 0),
            DataType::Uint8 => Value::Uint8(r.u8()?),
            DataType::Uint32 => Value::Uint32(r.u32()?),
            DataType::Uint64 => Value::Uint64(u64::from_be_bytes(r.array()?)),
            DataType::Int32 => Value::Int32(i32::from_be_bytes(r.array()?)),
            DataType::Double => Value::Double(f(&mut r)?),
            DataType::Vector3d => Value::Vector3d([f(&mut r)?, f(&mut r)?, f(&mut r)?]),
            DataType::Vector6d => {
                let mut v = [0.0; 6];
                for x in &mut v {
                    *x = f(&mut r)?;
                }
                Value::Vector6d(v)
            }
            DataType::Vector6Int32 => {
                let mut v = [0i32; 6];
                for x in &mut v {
                    *x = i32::from_be_bytes(r.array()?);
                }
                Value::Vector6Int32(v)
            }
            DataType::Vector6Uint32 => {
                let mut v = [0u32; 6];
                for x in &mut v {
                    *x = r.u32()?;
                }
                Value::Vector6Uint32(v)
            }
        });
    }
    Ok(out)
}

/// Reads one package from a stream (the size field bounds it to 64 KiB).
pub async fn read_package<R: AsyncRead + Unpin>(
    reader: &mut R,
    from: Origin,
) -> Result<Package, RtdeError> {
    let mut header = [0u8; HEADER_LEN];
    reader
        .read_exact(&mut header)
        .await
        .map_err(|e| RtdeError::Io(e.to_string()))?;
    let size = usize::from(u16::from_be_bytes([header[0], header[1]]));
    if size < HEADER_LEN {
        return Err(RtdeError::BadSize {
            size,
            len: HEADER_LEN,
        });
    }
    let mut payload = vec![0u8; size - HEADER_LEN];
    reader
        .read_exact(&mut payload)
        .await
        .map_err(|e| RtdeError::Io(e.to_string()))?;
    Package::decode_payload(header[2], &payload, from)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn hex(s: &str) -> Vec<u8> {
        let s: String = s.chars().filter(|c| !c.is_whitespace()).collect();
        (0..s.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
            .collect()
    }

    /// Each fixture written by hand from the package layouts: (bytes, sender, package).
    fn fixtures() -> Vec<(&'static str, Origin, Package)> {
        vec![
            // size 5, 'V', version 2
            (
                "0005 56 0002",
                Origin::Client,
                Package::RequestProtocolVersion(2),
            ),
            (
                "0004 56 01",
                Origin::Controller,
                Package::ProtocolVersionAccepted(true),
            ),
            ("0003 76", Origin::Client, Package::GetControllerVersion),
            // 5.11.0 build 108
            (
                "0013 76 00000005 0000000b 00000000 0000006c",
                Origin::Controller,
                Package::ControllerVersion {
                    major: 5,
                    minor: 11,
                    bugfix: 0,
                    build: 108,
                },
            ),
            // 125.0 Hz = 0x405F400000000000, then "timestamp,actual_q"
            (
                "001d 4f 405f400000000000 74696d657374616d702c61637475616c5f71",
                Origin::Client,
                Package::SetupOutputs {
                    frequency: 125.0,
                    variables: vec!["timestamp".into(), "actual_q".into()],
                },
            ),
            // recipe 1, "DOUBLE,VECTOR6D"
            (
                "0013 4f 01 444f55424c452c564543544f523644",
                Origin::Controller,
                Package::OutputsSetup {
                    recipe: 1,
                    types: vec!["DOUBLE".into(), "VECTOR6D".into()],
                },
            ),
            // "speed_slider_mask"
            (
                "0014 49 73706565645f736c696465725f6d61736b",
                Origin::Client,
                Package::SetupInputs {
                    variables: vec!["speed_slider_mask".into()],
                },
            ),
            (
                "000a 49 02 55494e543332",
                Origin::Controller,
                Package::InputsSetup {
                    recipe: 2,
                    types: vec!["UINT32".into()],
                },
            ),
            ("0003 53", Origin::Client, Package::Start),
            ("0004 53 01", Origin::Controller, Package::Started(true)),
            ("0003 50", Origin::Client, Package::Pause),
            ("0004 50 00", Origin::Controller, Package::Paused(false)),
            // "hi" from "ur", warning level 2
            (
                "000a 4d 02 6869 02 7572 02",
                Origin::Controller,
                Package::TextMessage {
                    message: "hi".into(),
                    source: "ur".into(),
                    level: 2,
                },
            ),
            (
                "0006 55 01 abcd",
                Origin::Controller,
                Package::Data {
                    recipe: 1,
                    payload: vec![0xab, 0xcd],
                },
            ),
        ]
    }

    #[test]
    fn packages_match_the_hand_written_fixtures_byte_for_byte() {
        for (text, from, pkg) in fixtures() {
            let bytes = hex(text);
            assert_eq!(pkg.encode().unwrap(), bytes, "encode {pkg:?}");
            assert_eq!(Package::decode(&bytes, from).unwrap(), pkg, "decode {text}");
        }
    }

    #[test]
    fn data_values_match_a_fixture() {
        let recipe = [
            DataType::Double,
            DataType::Vector6d,
            DataType::Int32,
            DataType::Uint32,
            DataType::Uint64,
            DataType::Bool,
        ];
        let values = vec![
            Value::Double(1.5),
            Value::Vector6d([0.0, -1.0, 2.0, 0.5, -0.25, 1.0]),
            Value::Int32(-1),
            Value::Uint32(7),
            Value::Uint64(0x0102_0304_0506_0708),
            Value::Bool(true),
        ];
        let expected = hex(
            "3ff8000000000000
             0000000000000000 bff0000000000000 4000000000000000 3fe0000000000000 bfd0000000000000 3ff0000000000000
             ffffffff 00000007 0102030405060708 01",
        );
        let bytes = encode_values(&recipe, &values).unwrap();
        assert_eq!(bytes, expected);
        assert_eq!(decode_values(&recipe, &expected).unwrap(), values);
        let pkg = Package::Data {
            recipe: 1,
            payload: bytes,
        }
        .encode()
        .unwrap();
        assert_eq!(&pkg[..4], &hex("004d 55 01")[..]);
    }

    #[test]
    fn bad_packages_are_refused_without_panicking() {
        assert!(matches!(
            Package::decode(&hex("00"), Origin::Client),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            Package::decode(&hex("0002 56"), Origin::Client),
            Err(RtdeError::BadSize { .. })
        ));
        assert!(matches!(
            Package::decode(&hex("0006 56 0002"), Origin::Client),
            Err(RtdeError::BadSize { .. })
        ));
        assert!(matches!(
            Package::decode(&hex("0004 56"), Origin::Client),
            Err(RtdeError::BadSize { .. })
        ));
        assert!(matches!(
            Package::decode(&hex("0004 56 00"), Origin::Client),
            Err(RtdeError::Truncated { .. })
        ));
        assert!(matches!(
            Package::decode(&hex("0006 56 000200"), Origin::Client),
            Err(RtdeError::Trailing { .. })
        ));
        assert_eq!(
            Package::decode(&hex("0003 7a"), Origin::Client),
            Err(RtdeError::UnknownType(0x7a))
        );
        assert_eq!(
            Package::decode(&hex("0005 4d 05 68"), Origin::Client).unwrap_err(),
            RtdeError::Truncated { len: 2, needed: 6 }
        );
        assert!(decode_values(&[DataType::Double], &[0; 7]).is_err());
        assert!(encode_values(&[DataType::Double], &[Value::Int32(1)]).is_err());
        assert!(DataType::parse("NOT_FOUND").is_err());
        // Random bytes: errors or packages, never a panic.
        let mut x = 0x1234_5678u32;
        for _ in 0..5000 {
            let mut b = Vec::new();
            for _ in 0..(x % 40) {
                x ^= x << 13;
                x ^= x >> 17;
                x ^= x << 5;
                b.push(x as u8);
            }
            let _ = Package::decode(&b, Origin::Client);
            let _ = Package::decode(&b, Origin::Controller);
            let _ = decode_values(&[DataType::Vector6d, DataType::Uint8], &b);
        }
    }
}
