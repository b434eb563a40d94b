//! A frame stored once: one message that is both Foxglove's `foxglove.CompressedImage` (protobuf)
//! and the urs frame, byte for byte.
//!
//! A frame's JPEG is most of a recording. Written as a urs message and again as a viewable image
//! it is stored twice; here the image's `data` field holds it once, and two fields Foxglove's type
//! does not declare (protobuf readers skip them: Foxglove, Rerun, Python's `mcap-protobuf-support`)
//! hold the rest of the urs message around it:
//!
//! - field [`HEAD_FIELD`] (bytes): the envelope up to the image (`u16` key length, the Zenoh
//!   key, the urs message up to its image bytes: header, session, object, view, ..., the image's
//!   length);
//! - field [`TAIL_FIELD`] (bytes): the urs message after the image (the region of interest).
//!
//! head + `data` + tail is the envelope exactly as [`crate::layout`] writes it, so readers
//! ([`open`]) give the same urs message, bit for bit. The channel (`/urs/<cell>/camera`, schema
//! `foxglove.CompressedImage`) says so in its metadata ([`CHANNEL_META`]). A frame whose body does
//! not parse, or whose key names another session, object or view, is not stored this way (it goes
//! on the kind's channel as it came, [`crate::layout`]).

use prost::bytes::Buf;
use prost::encoding::{decode_key, decode_varint, encode_key, encode_varint, WireType};
use urs_protocol::{ImageEncoding, Key, MessageKind};

#[cfg(test)]
use crate::viewable::fox;
use crate::viewable::stamp;

/// Bytes before a urs message's bincode body: `b"URS"`, the format version, the kind.
const HEADER_LEN: usize = 5;

/// Channel metadata key that marks a camera channel whose images carry urs frames.
pub const CHANNEL_META: &str = "urs_frame";
/// What the channel metadata says about it.
pub const CHANNEL_DOC: &str = "each foxglove.CompressedImage also holds a urs frame: field 1000 (bytes) is the envelope up to the image (u16 little-endian key length, the Zenoh key, the urs message up to its image bytes), field 2 (data) the image, field 1001 (bytes) the urs message after the image";
/// Protobuf field of the envelope before the image.
pub const HEAD_FIELD: u32 = 1000;
/// Protobuf field of the urs message after the image.
pub const TAIL_FIELD: u32 = 1001;

/// The fields of a frame body up to its image, borrowed (bincode 2, as `urs_protocol` encodes).
#[derive(serde::Deserialize)]
struct FrameHead<'a> {
    #[serde(borrow)]
    session: &'a str,
    object: u32,
    view: u32,
    capture_ns: u64,
    encoding: ImageEncoding,
    _width: u32,
    _height: u32,
    #[serde(borrow)]
    data: &'a [u8],
}

fn bytes_field(tag: u32, bytes: &[u8], out: &mut Vec<u8>) {
    encode_key(tag, WireType::LengthDelimited, out);
    encode_varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

/// Writes the image message of a frame `payload` received on `key` into `out` (cleared first);
/// `None` when it is not a frame whose key agrees with its body, or the key is too long for the
/// envelope. Reads the body in place: nothing is decoded but the few fields before the image, and
/// the image is copied once, into `out`.
pub fn encode(key: &str, payload: &[u8], out: &mut Vec<u8>) -> Option<()> {
    let header = urs_protocol::peek_header(payload).ok()?;
    if header.kind != MessageKind::Frame {
        return None;
    }
    let body = payload.get(HEADER_LEN..)?;
    let config = bincode::config::standard();
    let (head, _): (FrameHead<'_>, usize) =
        bincode::serde::borrow_decode_from_slice(body, config).ok()?;
    match Key::parse(key).ok()? {
        Key::Frame {
            session,
            object,
            view,
            ..
        } if session == head.session && object == head.object && view == head.view => {}
        _ => return None,
    }
    // Where the image lies in the payload (a subslice of it: borrowed).
    let start = (head.data.as_ptr() as usize).checked_sub(payload.as_ptr() as usize)?;
    let end = start.checked_add(head.data.len())?;
    if end > payload.len() {
        return None;
    }
    let key_len = u16::try_from(key.len()).ok()?;
    out.clear();
    out.reserve(payload.len() + key.len() + 128);
    encode_key(HEAD_FIELD, WireType::LengthDelimited, out);
    encode_varint((2 + key.len() + start) as u64, out);
    out.extend_from_slice(&key_len.to_le_bytes());
    out.extend_from_slice(key.as_bytes());
    out.extend_from_slice(&payload[..start]);
    bytes_field(TAIL_FIELD, &payload[end..], out);
    if let Some(ts) = stamp(head.capture_ns) {
        prost::encoding::message::encode(1, &ts, out);
    }
    let frame_id = format!("{}/object-{}/view-{}", head.session, head.object, head.view);
    bytes_field(4, frame_id.as_bytes(), out);
    bytes_field(3, head.encoding.as_str().as_bytes(), out);
    bytes_field(2, head.data, out);
    Some(())
}

/// The key and the urs message of an image written by [`encode`]; `None` for an image without
/// them (a plain viewable copy) or one that does not parse.
pub fn open(message: &[u8]) -> Option<(String, Vec<u8>)> {
    let mut buf = message;
    let (mut head, mut tail, mut data) = (None, None, None);
    while buf.has_remaining() {
        let (tag, wire) = decode_key(&mut buf).ok()?;
        match wire {
            WireType::LengthDelimited => {
                let len = usize::try_from(decode_varint(&mut buf).ok()?).ok()?;
                let bytes = buf.get(..len)?;
                buf = &buf[len..];
                match tag {
                    HEAD_FIELD => head = Some(bytes),
                    TAIL_FIELD => tail = Some(bytes),
                    2 => data = Some(bytes),
                    _ => {}
                }
            }
            WireType::Varint => {
                decode_varint(&mut buf).ok()?;
            }
            WireType::SixtyFourBit => buf = buf.get(8..)?,
            WireType::ThirtyTwoBit => buf = buf.get(4..)?,
            _ => return None,
        }
    }
    let (head, tail, data) = (head?, tail?, data.unwrap_or_default());
    let key_len = usize::from(u16::from_le_bytes([*head.first()?, *head.get(1)?]));
    let key = std::str::from_utf8(head.get(2..2 + key_len)?).ok()?;
    let before = &head[2 + key_len..];
    let mut payload = Vec::with_capacity(before.len() + data.len() + tail.len());
    payload.extend_from_slice(before);
    payload.extend_from_slice(data);
    payload.extend_from_slice(tail);
    Some((key.to_string(), payload))
}

/// The image of a message written by [`encode`], as Foxglove reads it: (frame id, format, data).
#[cfg(test)]
fn as_foxglove(message: &[u8]) -> (String, String, Vec<u8>, Option<fox::Timestamp>) {
    let img: fox::CompressedImage = prost::Message::decode(message).unwrap_or_default();
    (img.frame_id, img.format, img.data, img.timestamp)
}

#[cfg(test)]
mod tests {
    use urs_protocol::{encode as encode_message, Frame, Roi};

    use super::*;

    fn frame(roi: Option<Roi>) -> (String, Vec<u8>) {
        let f = Frame {
            session: "s1".into(),
            object: 3,
            view: 1,
            capture_ns: 1_500_000_000,
            encoding: ImageEncoding::Jpeg,
            width: 640,
            height: 480,
            data: (0..5000u32).map(|i| (i % 251) as u8).collect(),
            roi,
        };
        let key = Key::Frame {
            cell: "c".into(),
            session: "s1".into(),
            worker: "w0".into(),
            object: 3,
            view: 1,
        };
        (key.to_string(), encode_message(&f).unwrap())
    }

    #[test]
    fn a_frame_is_an_image_and_gives_back_its_urs_message_bit_for_bit() {
        for roi in [
            None,
            Some(Roi {
                x: 1,
                y: 2,
                width: 300,
                height: 200,
            }),
        ] {
            let (key, payload) = frame(roi);
            let mut out = Vec::new();
            encode(&key, &payload, &mut out).unwrap();
            // One copy of the image: the message is the payload plus a few dozen bytes.
            assert!(out.len() < payload.len() + key.len() + 100, "{}", out.len());
            let (id, format, data, ts) = as_foxglove(&out);
            assert_eq!(id, "s1/object-3/view-1");
            assert_eq!(format, "jpeg");
            assert_eq!(data.len(), 5000);
            assert_eq!(ts.map(|t| (t.seconds, t.nanos)), Some((1, 500_000_000)));
            assert_eq!(open(&out), Some((key.clone(), payload.clone())));
        }
    }

    #[test]
    fn what_is_not_a_frame_of_its_key_is_not_stored_as_an_image() {
        let (key, payload) = frame(None);
        let mut out = Vec::new();
        let other = key.replace("/s1/", "/s2/");
        assert_eq!(encode(&other, &payload, &mut out), None);
        assert_eq!(encode(&key, &payload[..40], &mut out), None);
        assert_eq!(encode(&key, b"URS garbage", &mut out), None);
        // A plain image (an older recording's viewable copy) carries no urs message.
        let plain = prost::Message::encode_to_vec(&fox::CompressedImage {
            timestamp: None,
            frame_id: "x".into(),
            data: vec![1, 2, 3],
            format: "jpeg".into(),
        });
        assert_eq!(open(&plain), None);
        assert_eq!(open(&[0xFF, 0xFF]), None);
    }
}
