//! The channel layout of a recording: one channel per cell and message kind, each message wrapped
//! in a small envelope that carries the Zenoh key it arrived on; and the names of a recorder's
//! files in a directory.
//!
//! Envelope (message encodings [`KEYED_ENCODING`] and [`KEYED_RAW_ENCODING`]): a little-endian
//! `u16` key length, the key (UTF-8), then the payload exactly as it arrived (for
//! [`KEYED_ENCODING`] a urs message: `b"URS"`, version, kind, bincode body). The key travels with
//! each message because the body alone does not always say it (a frame's key names the worker it
//! was dispatched to; a payload that is not a urs message has no body to read it from).

use std::path::{Path, PathBuf};

use urs_protocol::MessageKind;

/// Message encoding of a urs channel: the envelope, then a urs message (`x-urs-bincode`).
pub const KEYED_ENCODING: &str = "x-urs-keyed-bincode";
/// Message encoding of the channel of payloads that are not urs messages: the envelope, then the
/// payload's bytes.
pub const KEYED_RAW_ENCODING: &str = "x-urs-keyed-octet-stream";
/// What a channel's metadata says about the envelope (key `envelope`).
pub const ENVELOPE_DOC: &str = "u16 little-endian key length, the Zenoh key (UTF-8), the payload";

/// The cell a key belongs to (`urs/<cell>/...`), `_` for keys outside `urs/`.
pub fn cell_of(key: &str) -> &str {
    let mut parts = key.split('/');
    match (parts.next(), parts.next()) {
        (Some("urs"), Some(cell)) if !cell.is_empty() => cell,
        _ => "_",
    }
}

/// The channel topic of a message on `key`: `urs/<cell>/<Kind>` (`urs/line1/Frame`,
/// `urs/line1/ArmStatus`, ...), or `urs/<cell>/unparsed` for a payload that is not a urs message.
pub fn channel_topic(key: &str, kind: Option<MessageKind>) -> String {
    let cell = cell_of(key);
    match kind {
        Some(k) => format!("urs/{cell}/{}", k.schema_name().trim_start_matches("urs.")),
        None => format!("urs/{cell}/unparsed"),
    }
}

/// Writes the envelope of `payload` on `key` into `out` (cleared first); `None` for a key longer
/// than 65535 bytes.
pub fn envelope_into(key: &str, payload: &[u8], out: &mut Vec<u8>) -> Option<()> {
    let len = u16::try_from(key.len()).ok()?;
    out.clear();
    out.reserve(2 + key.len() + payload.len());
    out.extend_from_slice(&len.to_le_bytes());
    out.extend_from_slice(key.as_bytes());
    out.extend_from_slice(payload);
    Some(())
}

/// The key and payload of an envelope; `None` when it is not one.
pub fn open_envelope(data: &[u8]) -> Option<(&str, &[u8])> {
    let len = usize::from(u16::from_le_bytes([*data.first()?, *data.get(1)?]));
    let key = data.get(2..2 + len)?;
    let key = std::str::from_utf8(key).ok()?;
    Some((key, &data[2 + len..]))
}

/// The name of file number `n` of a recorder writing into a directory:
/// `<prefix>-<nnnnnn>-<YYYYMMDDTHHMMSSZ>.mcap`, the time being when the file starts (UTC).
pub fn dir_file_name(prefix: &str, n: u64, start_ns: u64) -> String {
    format!("{prefix}-{n:06}-{}.mcap", utc_stamp(start_ns))
}

/// The number of a file named by [`dir_file_name`] with this prefix, if it is one.
pub fn dir_file_number(prefix: &str, name: &str) -> Option<u64> {
    let rest = name.strip_prefix(prefix)?.strip_prefix('-')?;
    let (n, rest) = rest.split_once('-')?;
    if !rest.ends_with(".mcap") || n.len() < 6 || !n.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    n.parse().ok()
}

/// The files of a recorder's directory with this prefix (any extension after `.mcap`, e.g. a
/// recovered `...mcap`), by number: (number, path, size).
pub fn dir_files(dir: &Path, prefix: &str) -> std::io::Result<Vec<(u64, PathBuf, u64)>> {
    let mut out = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(out),
        Err(e) => return Err(e),
    };
    for entry in entries {
        let entry = entry?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(n) = dir_file_number(prefix, name) {
            out.push((n, entry.path(), entry.metadata()?.len()));
        }
    }
    out.sort();
    Ok(out)
}

/// `YYYYMMDDTHHMMSSZ` of a time in ns since the Unix epoch (UTC, proleptic Gregorian).
pub fn utc_stamp(ns: u64) -> String {
    let secs = ns / 1_000_000_000;
    let days = (secs / 86_400) as i64;
    let rem = secs % 86_400;
    // Howard Hinnant's civil_from_days.
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!(
        "{y:04}{m:02}{d:02}T{:02}{:02}{:02}Z",
        rem / 3600,
        (rem / 60) % 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn envelopes_round_trip_and_garbage_is_not_one() {
        let mut buf = Vec::new();
        envelope_into("urs/c/session/s/decision", b"URS..", &mut buf).unwrap();
        assert_eq!(
            open_envelope(&buf),
            Some(("urs/c/session/s/decision", &b"URS.."[..]))
        );
        assert_eq!(open_envelope(&[5, 0, b'a']), None);
        assert_eq!(open_envelope(&[]), None);
        assert!(envelope_into(&"k".repeat(70_000), b"", &mut buf).is_none());
    }

    #[test]
    fn channels_are_per_cell_and_kind() {
        let key = "urs/line1/session/s9/frame/w/3/1";
        assert_eq!(
            channel_topic(key, Some(MessageKind::Frame)),
            "urs/line1/Frame"
        );
        assert_eq!(channel_topic("other/x", None), "urs/_/unparsed");
    }

    #[test]
    fn file_names_sort_by_number_and_carry_the_start_time() {
        // 2026-12-16 18:15:10 UTC.
        let ns = 1_797_444_910u64 * 1_000_000_000;
        let name = dir_file_name("line1", 42, ns);
        assert_eq!(name, "line1-000042-20261216T181510Z.mcap");
        assert_eq!(dir_file_number("line1", &name), Some(42));
        assert_eq!(dir_file_number("line1", "line1-000042-x.mcap.tmp"), None);
        assert_eq!(dir_file_number("line", &name), None);
        assert_eq!(utc_stamp(0), "19700101T000000Z");
    }
}
