//! Foxglove's `foxglove.RawImage` in the protobuf wire format: the message a recording holds per
//! image, the `FileDescriptorSet` that names it in the MCAP schema record, and a reader that
//! takes a recorded message apart again (with an error for every malformed byte).
//!
//! The schema is Foxglove's (`foxglove/RawImage.proto`, proto3):
//!
//! ```text
//! message RawImage {
//!   google.protobuf.Timestamp timestamp = 1;
//!   string frame_id = 7;
//!   fixed32 width = 2;
//!   fixed32 height = 3;
//!   string encoding = 4;
//!   fixed32 step = 5;
//!   bytes data = 6;
//! }
//! ```
//!
//! Written by hand rather than generated: seven fields do not pay for a protobuf code
//! generator in every build. The Python test reads the files with the `mcap-protobuf-support`
//! decoder, which builds its message classes from the descriptor written here.

use std::fmt;

/// The MCAP schema name of [`RawImage`].
pub const RAW_IMAGE_SCHEMA: &str = "foxglove.RawImage";

/// One image as Foxglove's `RawImage` carries it.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct RawImage<'a> {
    /// Capture time, ns (the message's `timestamp`, split into seconds and nanoseconds).
    pub timestamp_ns: u64,
    /// The camera (`cam120`, `cam60`).
    pub frame_id: &'a str,
    /// Pixel columns.
    pub width: u32,
    /// Pixel rows.
    pub height: u32,
    /// `rgb8`, `bgr8`, `mono8`, or `nv12` (not one of Foxglove's: recorded as the sensor sent it).
    pub encoding: &'a str,
    /// Bytes between the starts of consecutive rows.
    pub step: u32,
    /// The rows, `step` bytes apart.
    pub data: &'a [u8],
}

impl fmt::Debug for RawImage<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("RawImage")
            .field("timestamp_ns", &self.timestamp_ns)
            .field("frame_id", &self.frame_id)
            .field("width", &self.width)
            .field("height", &self.height)
            .field("encoding", &self.encoding)
            .field("step", &self.step)
            .field("data_len", &self.data.len())
            .finish()
    }
}

// Wire types.
const VARINT: u8 = 0;
const FIXED64: u8 = 1;
const LEN: u8 = 2;
const FIXED32: u8 = 5;

fn put_varint(out: &mut Vec<u8>, mut value: u64) {
    while value >= 0x80 {
        out.push((value as u8) | 0x80);
        value >>= 7;
    }
    out.push(value as u8);
}

fn put_tag(out: &mut Vec<u8>, field: u32, wire_type: u8) {
    put_varint(out, (u64::from(field) << 3) | u64::from(wire_type));
}

fn put_bytes(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
    put_tag(out, field, LEN);
    put_varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn put_fixed32(out: &mut Vec<u8>, field: u32, value: u32) {
    put_tag(out, field, FIXED32);
    out.extend_from_slice(&value.to_le_bytes());
}

fn put_uint(out: &mut Vec<u8>, field: u32, value: u64) {
    put_tag(out, field, VARINT);
    put_varint(out, value);
}

/// A length-delimited sub-message written by `body`.
fn put_message(out: &mut Vec<u8>, field: u32, body: impl FnOnce(&mut Vec<u8>)) {
    let mut inner = Vec::new();
    body(&mut inner);
    put_bytes(out, field, &inner);
}

impl RawImage<'_> {
    /// Appends the message's wire form to `out` (fields in number order, proto3 defaults
    /// included so every field is explicit).
    pub fn encode(&self, out: &mut Vec<u8>) {
        put_message(out, 1, |timestamp| {
            put_uint(timestamp, 1, self.timestamp_ns / 1_000_000_000);
            put_uint(timestamp, 2, self.timestamp_ns % 1_000_000_000);
        });
        put_fixed32(out, 2, self.width);
        put_fixed32(out, 3, self.height);
        put_bytes(out, 4, self.encoding.as_bytes());
        put_fixed32(out, 5, self.step);
        put_bytes(out, 6, self.data);
        put_bytes(out, 7, self.frame_id.as_bytes());
    }
}

/// Why bytes are not a `RawImage`.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum RawImageDecodeError {
    /// The message ends inside a field.
    #[error("the message ends inside field {field} (at byte {at})")]
    Truncated { field: u32, at: usize },
    /// A varint longer than 10 bytes.
    #[error("a varint at byte {at} is longer than 10 bytes")]
    LongVarint { at: usize },
    /// A wire type protobuf does not define (3, 4: groups; 6, 7).
    #[error("field {field} has wire type {wire_type}, which this reader does not take")]
    WireType { field: u32, wire_type: u8 },
    /// A known field with the wrong wire type.
    #[error("field {field} ({name}) has wire type {wire_type}, expected {expected}")]
    FieldType {
        field: u32,
        name: &'static str,
        wire_type: u8,
        expected: u8,
    },
    /// A string field that is not UTF-8.
    #[error("field {name} is not UTF-8")]
    NotUtf8 { name: &'static str },
    /// The timestamp's nanoseconds are not below 10⁹, or the time does not fit u64 ns.
    #[error("the timestamp ({seconds} s, {nanos} ns) is not a time after 1970 in u64 ns")]
    Timestamp { seconds: u64, nanos: u64 },
}

/// Reads protobuf fields one by one.
struct Fields<'a> {
    bytes: &'a [u8],
    at: usize,
    /// Where `bytes` start in the whole message (for the offsets of errors).
    base: usize,
}

enum Value<'a> {
    Varint(u64),
    Fixed32(u32),
    /// The bytes and where they start in the whole message.
    Len(&'a [u8], usize),
    Fixed64,
}

impl<'a> Fields<'a> {
    fn varint(&mut self, field: u32) -> Result<u64, RawImageDecodeError> {
        let start = self.at;
        let mut value = 0u64;
        for shift in 0..10 {
            let Some(&byte) = self.bytes.get(self.at) else {
                return Err(RawImageDecodeError::Truncated {
                    field,
                    at: self.base + self.at,
                });
            };
            self.at += 1;
            value |= u64::from(byte & 0x7f) << (7 * shift);
            if byte & 0x80 == 0 {
                return Ok(value);
            }
        }
        Err(RawImageDecodeError::LongVarint {
            at: self.base + start,
        })
    }

    fn take(&mut self, field: u32, len: usize) -> Result<&'a [u8], RawImageDecodeError> {
        let end = self
            .at
            .checked_add(len)
            .filter(|&end| end <= self.bytes.len())
            .ok_or(RawImageDecodeError::Truncated {
                field,
                at: self.base + self.at,
            })?;
        let bytes = &self.bytes[self.at..end];
        self.at = end;
        Ok(bytes)
    }

    /// The next field number and value; `None` at the end.
    fn next(&mut self) -> Result<Option<(u32, u8, Value<'a>)>, RawImageDecodeError> {
        if self.at == self.bytes.len() {
            return Ok(None);
        }
        let key = self.varint(0)?;
        let field = u32::try_from(key >> 3).unwrap_or(u32::MAX);
        let wire_type = (key & 7) as u8;
        let value = match wire_type {
            VARINT => Value::Varint(self.varint(field)?),
            FIXED64 => {
                self.take(field, 8)?;
                Value::Fixed64
            }
            LEN => {
                let len = self.varint(field)?;
                let len = usize::try_from(len).unwrap_or(usize::MAX);
                let start = self.base + self.at;
                Value::Len(self.take(field, len)?, start)
            }
            FIXED32 => {
                let bytes = self.take(field, 4)?;
                Value::Fixed32(u32::from_le_bytes(bytes.try_into().expect("4 bytes")))
            }
            _ => return Err(RawImageDecodeError::WireType { field, wire_type }),
        };
        Ok(Some((field, wire_type, value)))
    }
}

fn wrong_type(field: u32, name: &'static str, wire_type: u8, expected: u8) -> RawImageDecodeError {
    RawImageDecodeError::FieldType {
        field,
        name,
        wire_type,
        expected,
    }
}

fn utf8<'a>(bytes: &'a [u8], name: &'static str) -> Result<&'a str, RawImageDecodeError> {
    std::str::from_utf8(bytes).map_err(|_| RawImageDecodeError::NotUtf8 { name })
}

impl<'a> RawImage<'a> {
    /// Reads a `RawImage` message; absent fields take proto3's defaults (0, empty), unknown
    /// fields are skipped, and a field given twice keeps its last value, as protobuf says.
    pub fn decode(bytes: &'a [u8]) -> Result<RawImage<'a>, RawImageDecodeError> {
        let mut image = RawImage {
            timestamp_ns: 0,
            frame_id: "",
            width: 0,
            height: 0,
            encoding: "",
            step: 0,
            data: &[],
        };
        let mut fields = Fields {
            bytes,
            at: 0,
            base: 0,
        };
        while let Some((field, wire_type, value)) = fields.next()? {
            match (field, value) {
                (1, Value::Len(timestamp, base)) => {
                    image.timestamp_ns = decode_timestamp(timestamp, base)?;
                }
                (1, _) => return Err(wrong_type(1, "timestamp", wire_type, LEN)),
                (2, Value::Fixed32(v)) => image.width = v,
                (2, _) => return Err(wrong_type(2, "width", wire_type, FIXED32)),
                (3, Value::Fixed32(v)) => image.height = v,
                (3, _) => return Err(wrong_type(3, "height", wire_type, FIXED32)),
                (4, Value::Len(v, _)) => image.encoding = utf8(v, "encoding")?,
                (4, _) => return Err(wrong_type(4, "encoding", wire_type, LEN)),
                (5, Value::Fixed32(v)) => image.step = v,
                (5, _) => return Err(wrong_type(5, "step", wire_type, FIXED32)),
                (6, Value::Len(v, _)) => image.data = v,
                (6, _) => return Err(wrong_type(6, "data", wire_type, LEN)),
                (7, Value::Len(v, _)) => image.frame_id = utf8(v, "frame_id")?,
                (7, _) => return Err(wrong_type(7, "frame_id", wire_type, LEN)),
                _ => {}
            }
        }
        Ok(image)
    }
}

/// `google.protobuf.Timestamp` → ns since the epoch of the recorded clock.
fn decode_timestamp(bytes: &[u8], base: usize) -> Result<u64, RawImageDecodeError> {
    let (mut seconds, mut nanos) = (0u64, 0u64);
    let mut fields = Fields { bytes, at: 0, base };
    while let Some((field, wire_type, value)) = fields.next()? {
        match (field, value) {
            (1, Value::Varint(v)) => seconds = v,
            (1, _) => return Err(wrong_type(1, "timestamp.seconds", wire_type, VARINT)),
            (2, Value::Varint(v)) => nanos = v,
            (2, _) => return Err(wrong_type(2, "timestamp.nanos", wire_type, VARINT)),
            _ => {}
        }
    }
    if nanos >= 1_000_000_000 {
        return Err(RawImageDecodeError::Timestamp { seconds, nanos });
    }
    seconds
        .checked_mul(1_000_000_000)
        .and_then(|ns| ns.checked_add(nanos))
        .ok_or(RawImageDecodeError::Timestamp { seconds, nanos })
}

// descriptor.proto's numbers: FieldDescriptorProto.Label and .Type.
const LABEL_OPTIONAL: u64 = 1;
const TYPE_INT64: u64 = 3;
const TYPE_INT32: u64 = 5;
const TYPE_FIXED32: u64 = 7;
const TYPE_STRING: u64 = 9;
const TYPE_MESSAGE: u64 = 11;
const TYPE_BYTES: u64 = 12;

/// One field of a `DescriptorProto`: name, number, type, message type name, JSON name.
type FieldSpec = (&'static str, u64, u64, &'static str, &'static str);

/// A `FileDescriptorProto` (proto3) with one message.
fn file_descriptor(
    out: &mut Vec<u8>,
    name: &str,
    package: &str,
    dependencies: &[&str],
    message: &str,
    fields: &[FieldSpec],
) {
    put_message(out, 1, |file| {
        put_bytes(file, 1, name.as_bytes());
        put_bytes(file, 2, package.as_bytes());
        for dependency in dependencies {
            put_bytes(file, 3, dependency.as_bytes());
        }
        put_message(file, 4, |descriptor| {
            put_bytes(descriptor, 1, message.as_bytes());
            for &(field_name, number, kind, type_name, json_name) in fields {
                put_message(descriptor, 2, |field| {
                    put_bytes(field, 1, field_name.as_bytes());
                    put_uint(field, 3, number);
                    put_uint(field, 4, LABEL_OPTIONAL);
                    put_uint(field, 5, kind);
                    if !type_name.is_empty() {
                        put_bytes(field, 6, type_name.as_bytes());
                    }
                    put_bytes(field, 10, json_name.as_bytes());
                });
            }
        });
        put_bytes(file, 12, b"proto3");
    });
}

/// The `FileDescriptorSet` of `foxglove.RawImage` and its dependency
/// `google/protobuf/timestamp.proto`: the schema data of MCAP's `protobuf` encoding.
pub fn raw_image_descriptor_set() -> Vec<u8> {
    let mut set = Vec::new();
    file_descriptor(
        &mut set,
        "google/protobuf/timestamp.proto",
        "google.protobuf",
        &[],
        "Timestamp",
        &[
            ("seconds", 1, TYPE_INT64, "", "seconds"),
            ("nanos", 2, TYPE_INT32, "", "nanos"),
        ],
    );
    file_descriptor(
        &mut set,
        "foxglove/RawImage.proto",
        "foxglove",
        &["google/protobuf/timestamp.proto"],
        "RawImage",
        &[
            (
                "timestamp",
                1,
                TYPE_MESSAGE,
                ".google.protobuf.Timestamp",
                "timestamp",
            ),
            ("frame_id", 7, TYPE_STRING, "", "frameId"),
            ("width", 2, TYPE_FIXED32, "", "width"),
            ("height", 3, TYPE_FIXED32, "", "height"),
            ("encoding", 4, TYPE_STRING, "", "encoding"),
            ("step", 5, TYPE_FIXED32, "", "step"),
            ("data", 6, TYPE_BYTES, "", "data"),
        ],
    );
    set
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(data: &[u8]) -> RawImage<'_> {
        RawImage {
            timestamp_ns: 12_345_678_901_234,
            frame_id: "cam60",
            width: 3,
            height: 2,
            encoding: "rgb8",
            step: 9,
            data,
        }
    }

    #[test]
    fn encode_then_decode_is_the_identity() {
        let data: Vec<u8> = (0..18).collect();
        let mut bytes = Vec::new();
        sample(&data).encode(&mut bytes);
        assert_eq!(RawImage::decode(&bytes).unwrap(), sample(&data));
    }

    #[test]
    fn the_wire_form_is_protobufs() {
        // Hand-encoded: timestamp {seconds: 1, nanos: 2}, width 3 (fixed32), data "ab".
        let mut bytes = Vec::new();
        RawImage {
            timestamp_ns: 1_000_000_002,
            frame_id: "",
            width: 3,
            height: 0,
            encoding: "",
            step: 0,
            data: b"ab",
        }
        .encode(&mut bytes);
        let expected: &[u8] = &[
            0x0a, 4, 0x08, 1, 0x10, 2, // timestamp
            0x15, 3, 0, 0, 0, // width
            0x1d, 0, 0, 0, 0, // height
            0x22, 0, // encoding
            0x2d, 0, 0, 0, 0, // step
            0x32, 2, b'a', b'b', // data
            0x3a, 0, // frame_id
        ];
        assert_eq!(bytes, expected);
    }

    #[test]
    fn unknown_fields_are_skipped_and_defaults_apply() {
        // Field 9 (varint), field 10 (fixed64), field 11 (fixed32), then width.
        let bytes = [
            0x48, 0x96, 0x01, 0x51, 1, 2, 3, 4, 5, 6, 7, 8, 0x5d, 0, 0, 0, 0, 0x15, 7, 0, 0, 0,
        ];
        let image = RawImage::decode(&bytes).unwrap();
        assert_eq!(image.width, 7);
        assert_eq!(image.height, 0);
        assert!(image.data.is_empty());
    }

    #[test]
    fn malformed_messages_are_named_errors() {
        let mut bytes = Vec::new();
        sample(&[1, 2, 3]).encode(&mut bytes);
        // A cut between two fields is a shorter valid message; one inside a field is not.
        for cut in 1..bytes.len() {
            let result = RawImage::decode(&bytes[..cut]);
            assert!(
                matches!(result, Ok(_) | Err(RawImageDecodeError::Truncated { .. })),
                "cut at {cut}: {result:?}"
            );
        }
        assert!(matches!(
            RawImage::decode(&bytes[..bytes.len() - 1]),
            Err(RawImageDecodeError::Truncated { field: 7, .. })
        ));
        assert_eq!(
            RawImage::decode(&[0x10, 5]),
            Err(RawImageDecodeError::FieldType {
                field: 2,
                name: "width",
                wire_type: VARINT,
                expected: FIXED32
            })
        );
        assert_eq!(
            RawImage::decode(&[0x0b]),
            Err(RawImageDecodeError::WireType {
                field: 1,
                wire_type: 3
            })
        );
        assert_eq!(
            RawImage::decode(&[0x22, 1, 0xff]),
            Err(RawImageDecodeError::NotUtf8 { name: "encoding" })
        );
        assert_eq!(
            RawImage::decode(&[0x0a, 3, 0x10, 0x80, 0x94]),
            Err(RawImageDecodeError::Truncated { field: 2, at: 5 })
        );
        assert_eq!(
            RawImage::decode(&[0x0a, 5, 0x10, 0x80, 0x94, 0xeb, 0xdc]),
            Err(RawImageDecodeError::Truncated { field: 2, at: 7 })
        );
        assert!(matches!(
            RawImage::decode(&[0x0a, 6, 0x10, 0x80, 0x94, 0xeb, 0xdc, 0x03]),
            Err(RawImageDecodeError::Timestamp { .. })
        ));
        assert_eq!(
            RawImage::decode(&[
                0x08, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff
            ]),
            Err(RawImageDecodeError::LongVarint { at: 1 })
        );
    }

    #[test]
    fn the_descriptor_set_names_both_files() {
        let set = raw_image_descriptor_set();
        let mut fields = Fields {
            bytes: &set,
            at: 0,
            base: 0,
        };
        let mut names = Vec::new();
        while let Some((field, _, value)) = fields.next().unwrap() {
            assert_eq!(field, 1, "FileDescriptorSet has only `file`");
            let Value::Len(file, base) = value else {
                panic!("file is a message")
            };
            let mut file_fields = Fields {
                bytes: file,
                at: 0,
                base,
            };
            while let Some((field, _, value)) = file_fields.next().unwrap() {
                if let (1, Value::Len(name, _)) = (field, value) {
                    names.push(std::str::from_utf8(name).unwrap().to_owned());
                }
            }
        }
        assert_eq!(
            names,
            ["google/protobuf/timestamp.proto", "foxglove/RawImage.proto"]
        );
    }
}
