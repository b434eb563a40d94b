//! MJPEG frames as webcams send them, made into standalone JPEG files.
//!
//! Many UVC webcams omit the Huffman tables (no DHT segment): the MJPEG format (AVI1) says the
//! decoder uses the standard tables of JPEG Annex K.3, and most still-image decoders refuse such
//! a frame. A frame's buffer can also hold padding after its end-of-image marker, or be cut
//! short when the USB transfer failed. [`fix_frame`] checks the frame's structure, cuts it at
//! its EOI, and inserts the standard tables before the first SOS when no DHT precedes it.

use crate::CameraError;

const SOI: u8 = 0xD8;
const EOI: u8 = 0xD9;
const SOS: u8 = 0xDA;
const DHT: u8 = 0xC4;

/// JPEG Annex K.3, table K.3: luminance DC code lengths (number of codes of 1..16 bits).
const LUMA_DC_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
/// Table K.4: chrominance DC code lengths.
const CHROMA_DC_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
/// DC values (categories 0-11), both tables.
const DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
/// Table K.5: luminance AC code lengths.
const LUMA_AC_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
/// Table K.5: luminance AC values (run/size), in code order.
const LUMA_AC_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52, 0xd1, 0xf0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7,
    0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5,
    0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2,
    0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];
/// Table K.6: chrominance AC code lengths.
const CHROMA_AC_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
/// Table K.6: chrominance AC values, in code order.
const CHROMA_AC_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33, 0x52, 0xf0,
    0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26,
    0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5,
    0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
    0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda,
    0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];

/// The DHT segment (marker included) with the four standard tables: DC 0, AC 0 (luminance),
/// DC 1, AC 1 (chrominance).
pub fn standard_dht_segment() -> Vec<u8> {
    let tables: [(u8, &[u8; 16], &[u8]); 4] = [
        (0x00, &LUMA_DC_BITS, &DC_VALUES),
        (0x10, &LUMA_AC_BITS, &LUMA_AC_VALUES),
        (0x01, &CHROMA_DC_BITS, &DC_VALUES),
        (0x11, &CHROMA_AC_BITS, &CHROMA_AC_VALUES),
    ];
    let body: usize = tables.iter().map(|(_, _, v)| 17 + v.len()).sum();
    let length = (body + 2) as u16;
    let mut out = Vec::with_capacity(body + 4);
    out.extend_from_slice(&[0xFF, DHT]);
    out.extend_from_slice(&length.to_be_bytes());
    for (class_id, bits, values) in tables {
        out.push(class_id);
        out.extend_from_slice(bits);
        out.extend_from_slice(values);
    }
    out
}

/// One marker segment of a JPEG header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Segment {
    /// The marker byte (after 0xFF).
    pub marker: u8,
    /// Offset of the 0xFF that starts it.
    pub start: usize,
    /// Offset just past it (its length field included; for SOS, past its header only).
    pub end: usize,
}

fn bad(reason: impl Into<String>) -> CameraError {
    CameraError::Jpeg(reason.into())
}

/// The header segments of a JPEG, from SOI up to and including the first SOS.
pub fn header_segments(frame: &[u8]) -> Result<Vec<Segment>, CameraError> {
    if frame.len() < 4 || frame[0] != 0xFF || frame[1] != SOI {
        return Err(bad("the frame does not start with SOI (FF D8)"));
    }
    let mut segments = vec![Segment {
        marker: SOI,
        start: 0,
        end: 2,
    }];
    let mut pos = 2;
    loop {
        let start = pos;
        if frame.get(pos) != Some(&0xFF) {
            return Err(bad(format!("no marker at byte {pos} of the header")));
        }
        // Markers may be preceded by any number of 0xFF fill bytes.
        while frame.get(pos) == Some(&0xFF) {
            pos += 1;
        }
        let marker = *frame
            .get(pos)
            .ok_or_else(|| bad("the frame ends inside its header"))?;
        pos += 1;
        match marker {
            // Standalone markers: TEM, RST0-7.
            0x01 | 0xD0..=0xD7 => {
                segments.push(Segment {
                    marker,
                    start,
                    end: pos,
                });
                continue;
            }
            SOI | EOI | 0x00 => {
                return Err(bad(format!("marker FF {marker:02X} inside the header")));
            }
            _ => {}
        }
        let len_bytes = frame
            .get(pos..pos + 2)
            .ok_or_else(|| bad("the frame ends inside a segment length"))?;
        let len = usize::from(u16::from_be_bytes([len_bytes[0], len_bytes[1]]));
        if len < 2 || pos + len > frame.len() {
            return Err(bad(format!(
                "segment FF {marker:02X} at byte {start} claims {len} bytes, past the frame's end"
            )));
        }
        pos += len;
        segments.push(Segment {
            marker,
            start,
            end: pos,
        });
        if marker == SOS {
            return Ok(segments);
        }
    }
}

/// Whether a DHT segment precedes the first SOS.
pub fn has_huffman_tables(frame: &[u8]) -> Result<bool, CameraError> {
    Ok(header_segments(frame)?.iter().any(|s| s.marker == DHT))
}

/// A standalone JPEG from an MJPEG frame: checked (SOI, well-formed header segments, an SOS, an
/// EOI after it), cut after its EOI (buffers are often padded), with the standard Huffman
/// tables inserted before the SOS when the frame has none.
pub fn fix_frame(frame: &[u8]) -> Result<Vec<u8>, CameraError> {
    let segments = header_segments(frame)?;
    let sos = segments
        .last()
        .filter(|s| s.marker == SOS)
        .ok_or_else(|| bad("no SOS segment"))?;
    // In entropy-coded data 0xFF is stuffed as FF 00 and only RSTn follow it, so the last
    // FF D9 is the EOI.
    let scan = &frame[sos.end..];
    let eoi = scan
        .windows(2)
        .rposition(|w| w == [0xFF, EOI])
        .ok_or_else(|| bad("no EOI (FF D9) after the scan: the frame is truncated"))?;
    let end = sos.end + eoi + 2;
    if segments.iter().any(|s| s.marker == DHT) {
        return Ok(frame[..end].to_vec());
    }
    let dht = standard_dht_segment();
    let mut out = Vec::with_capacity(end + dht.len());
    out.extend_from_slice(&frame[..sos.start]);
    out.extend_from_slice(&dht);
    out.extend_from_slice(&frame[sos.start..end]);
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pixel::{decode_jpeg, encode_jpeg};

    fn sample_jpeg() -> Vec<u8> {
        let img = image::RgbImage::from_fn(96, 64, |x, y| {
            image::Rgb([
                (x * 2 + y) as u8,
                ((x ^ y) * 3) as u8,
                if (x / 8 + y / 8) % 2 == 0 { 220 } else { 30 },
            ])
        });
        encode_jpeg(&img, 85).unwrap()
    }

    /// The frame without its DHT segments, as a UVC webcam sends it.
    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let segments = header_segments(jpeg).unwrap();
        let mut out = Vec::new();
        let mut pos = 0;
        for s in segments.iter().filter(|s| s.marker == DHT) {
            out.extend_from_slice(&jpeg[pos..s.start]);
            pos = s.end;
        }
        out.extend_from_slice(&jpeg[pos..]);
        out
    }

    #[test]
    fn standard_tables_are_well_formed() {
        let dht = standard_dht_segment();
        assert_eq!(dht.len(), 420);
        assert_eq!(&dht[..4], &[0xFF, 0xC4, 0x01, 0xA2]);
        for (bits, n) in [
            (LUMA_DC_BITS, 12),
            (CHROMA_DC_BITS, 12),
            (LUMA_AC_BITS, 162),
            (CHROMA_AC_BITS, 162),
        ] {
            assert_eq!(bits.iter().map(|&b| usize::from(b)).sum::<usize>(), n);
        }
    }

    #[test]
    fn frame_without_dht_gets_the_standard_tables_and_decodes_to_the_same_pixels() {
        let jpeg = sample_jpeg();
        assert!(has_huffman_tables(&jpeg).unwrap());
        let stripped = strip_dht(&jpeg);
        assert!(stripped.len() < jpeg.len());
        assert!(!has_huffman_tables(&stripped).unwrap());
        let fixed = fix_frame(&stripped).unwrap();
        assert!(has_huffman_tables(&fixed).unwrap());
        assert_eq!(decode_jpeg(&fixed).unwrap(), decode_jpeg(&jpeg).unwrap());
        // A frame that has its tables is only cut at its EOI, not changed.
        assert_eq!(fix_frame(&jpeg).unwrap(), jpeg);
    }

    #[test]
    fn padding_after_eoi_is_cut() {
        let jpeg = sample_jpeg();
        let mut padded = strip_dht(&jpeg);
        padded.extend_from_slice(&[0u8; 1000]);
        let fixed = fix_frame(&padded).unwrap();
        assert_eq!(&fixed[fixed.len() - 2..], &[0xFF, 0xD9]);
        assert_eq!(decode_jpeg(&fixed).unwrap(), decode_jpeg(&jpeg).unwrap());
    }

    #[test]
    fn broken_frames_are_errors() {
        let jpeg = strip_dht(&sample_jpeg());
        let cut = &jpeg[..jpeg.len() - 40];
        assert!(fix_frame(cut)
            .unwrap_err()
            .to_string()
            .contains("truncated"));
        assert!(fix_frame(&jpeg[2..]).is_err());
        assert!(fix_frame(&[]).is_err());
        assert!(fix_frame(&[0xFF, 0xD8, 0xFF, 0xDB, 0xFF, 0xFF]).is_err());
        assert!(fix_frame(&[0xFF, 0xD8, 0x12, 0x34]).is_err());
        // A header cut before its SOS.
        let sos = header_segments(&jpeg).unwrap().last().unwrap().start;
        assert!(fix_frame(&jpeg[..sos]).is_err());
        // Every prefix is refused or fixed, never a panic.
        for n in 0..jpeg.len() {
            let _ = fix_frame(&jpeg[..n]);
        }
    }
}
