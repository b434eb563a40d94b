//! Where views come from: a folder of images in one of two layouts.
//!
//! - tool layout (the URS paper's dataset): `<class>/<i><j>.jpg`, object i of the class, view j;
//!   the class becomes the object's (evaluation-only) label;
//! - object layout: `<object>/<any>.jpg|png`, one folder per object, its images its views, no label.
//!
//! Objects are numbered in sorted (class, i) or folder-name order, views in j or file-name order,
//! so the same folder always gives the same session.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use urs_protocol::{limits, ImageEncoding};

use crate::decode::{decode_rgb, header_size, DecodeError};

/// Why a folder or an image file gives no views.
#[derive(Debug, thiserror::Error)]
pub enum SourceError {
    /// A file or folder cannot be read.
    #[error("{}: {source}", .path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: std::io::Error,
    },
    /// The source is not a folder.
    #[error("{} is not a folder", .0.display())]
    NotAFolder(PathBuf),
    /// The folder holds no object sub-folder with images.
    #[error("{} holds no sub-folder with images (.jpg/.png/.pgm/.ppm/.bmp/.tif/.webp)", .0.display())]
    NoImages(PathBuf),
    /// The tool layout was asked for, and the folder is not in it.
    #[error("{} is not in the tool layout (<class>/<i><j>.jpg)", .0.display())]
    NotToolLayout(PathBuf),
    /// A file that is not one of [`IMAGE_EXTENSIONS`].
    #[error("{}: not an image file (.jpg/.jpeg/.png/.pgm/.ppm/.pnm/.pbm/.bmp/.tif/.tiff/.webp)", .0.display())]
    NotAnImage(PathBuf),
    /// A file larger than a frame may carry.
    #[error("{}: {bytes} bytes, more than the {max} a frame may carry", .path.display())]
    TooLarge {
        /// The file.
        path: PathBuf,
        /// Its size.
        bytes: u64,
        /// The limit.
        max: usize,
    },
    /// The image cannot be decoded (or its header read).
    #[error("{}: {source}", .path.display())]
    Decode {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: DecodeError,
    },
    /// Re-encoding a shrunk view failed, or a PGM/PPM/BMP/TIFF/WebP file could not be decoded
    /// and re-encoded as PNG.
    #[error("{}: {source}", .path.display())]
    Encode {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        #[source]
        source: image::ImageError,
    },
    /// More objects than a session may hold.
    #[error("{count} objects, more than the {max} of a session")]
    TooManyObjects {
        /// Objects found.
        count: usize,
        /// The limit.
        max: usize,
    },
    /// An object with more views than a session allows.
    #[error("object {object} has {views} views, more than {max}")]
    TooManyViews {
        /// The object's name.
        object: String,
        /// Its views.
        views: usize,
        /// The limit.
        max: u32,
    },
}

/// Folder layouts.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Layout {
    /// Tool layout when every image is named `<i><j>` with digits, object layout otherwise.
    #[default]
    Auto,
    /// `<class>/<i><j>.jpg`.
    Tool,
    /// `<object>/<image>`.
    Objects,
}

impl Layout {
    /// The names [`Layout`] parses from (and displays as).
    pub const NAMES: [&'static str; 3] = ["auto", "tool", "objects"];
}

impl std::fmt::Display for Layout {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Layout::Auto => "auto",
            Layout::Tool => "tool",
            Layout::Objects => "objects",
        })
    }
}

/// A name that is none of an option's values.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{value:?} is not one of {expected}")]
pub struct UnknownName {
    /// What was given.
    pub value: String,
    /// The accepted names, comma-separated.
    pub expected: String,
}

impl UnknownName {
    /// `value` is none of `names`.
    pub fn new(value: &str, names: &[&str]) -> Self {
        UnknownName {
            value: value.to_string(),
            expected: names.join(", "),
        }
    }
}

impl std::str::FromStr for Layout {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "auto" => Ok(Layout::Auto),
            "tool" => Ok(Layout::Tool),
            "objects" => Ok(Layout::Objects),
            _ => Err(UnknownName::new(s, &Self::NAMES)),
        }
    }
}

/// One encoded view as read from disk.
#[derive(Debug, Clone)]
pub struct ViewImage {
    /// Where it was read from.
    pub path: PathBuf,
    /// Encoding (from the extension, checked against the header).
    pub encoding: ImageEncoding,
    /// Width from the image header.
    pub width: u32,
    /// Height from the image header.
    pub height: u32,
    /// The encoded bytes, sent as they are.
    pub data: Vec<u8>,
}

/// One object with its views.
#[derive(Debug, Clone)]
pub struct SourceObject {
    /// A readable name (`driver/3`, or the folder name).
    pub name: String,
    /// The true class when the layout gives it.
    pub label: Option<String>,
    /// Its views, in order.
    pub views: Vec<ViewImage>,
}

/// The file extensions a folder source reads (any case). JPEG and PNG are sent as they are; the
/// others (PGM/PPM/PNM/PBM, BMP, TIFF, WebP) are decoded when read and sent as lossless PNG.
pub const IMAGE_EXTENSIONS: [&str; 11] = [
    "jpg", "jpeg", "png", "pgm", "ppm", "pnm", "pbm", "bmp", "tif", "tiff", "webp",
];

/// The `image` crate's format of an extension that is sent transcoded to PNG.
fn transcoded_format(ext: &str) -> Option<image::ImageFormat> {
    match ext {
        "pgm" | "ppm" | "pnm" | "pbm" => Some(image::ImageFormat::Pnm),
        "bmp" => Some(image::ImageFormat::Bmp),
        "tif" | "tiff" => Some(image::ImageFormat::Tiff),
        "webp" => Some(image::ImageFormat::WebP),
        _ => None,
    }
}

fn extension(path: &Path) -> Option<String> {
    Some(path.extension()?.to_str()?.to_ascii_lowercase())
}

fn encoding_of(path: &Path) -> Option<ImageEncoding> {
    let ext = extension(path)?;
    match ext.as_str() {
        "jpg" | "jpeg" => Some(ImageEncoding::Jpeg),
        "png" => Some(ImageEncoding::Png),
        other => transcoded_format(other).map(|_| ImageEncoding::Png),
    }
}

fn sorted_entries(dir: &Path) -> Result<Vec<PathBuf>, SourceError> {
    let io = |source| SourceError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let mut entries: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<_, _>>()
        .map_err(io)?;
    entries.sort();
    Ok(entries)
}

fn image_files(dir: &Path) -> Result<Vec<PathBuf>, SourceError> {
    Ok(sorted_entries(dir)?
        .into_iter()
        .filter(|p| p.is_file() && encoding_of(p).is_some())
        .collect())
}

/// `<i><j>` with digits: object i, view j (j is the last digit).
fn tool_name(path: &Path) -> Option<(u32, u32)> {
    let stem = path.file_stem()?.to_str()?;
    if stem.len() < 2 || !stem.bytes().all(|b| b.is_ascii_digit()) {
        return None;
    }
    let (i, j) = stem.split_at(stem.len() - 1);
    Some((i.parse().ok()?, j.parse().ok()?))
}

/// Reads one image file and its header.
pub fn read_view(path: &Path) -> Result<ViewImage, SourceError> {
    let io = |source| SourceError::Io {
        path: path.to_path_buf(),
        source,
    };
    let encoding = encoding_of(path).ok_or_else(|| SourceError::NotAnImage(path.to_path_buf()))?;
    let size = std::fs::metadata(path).map_err(io)?.len();
    if size as usize > limits::MAX_IMAGE_BYTES {
        return Err(SourceError::TooLarge {
            path: path.to_path_buf(),
            bytes: size,
            max: limits::MAX_IMAGE_BYTES,
        });
    }
    let mut data = std::fs::read(path).map_err(io)?;
    if let Some(format) = extension(path).as_deref().and_then(transcoded_format) {
        data = to_png(&data, format).map_err(|source| SourceError::Encode {
            path: path.to_path_buf(),
            source,
        })?;
        if data.len() > limits::MAX_IMAGE_BYTES {
            return Err(SourceError::TooLarge {
                path: path.to_path_buf(),
                bytes: data.len() as u64,
                max: limits::MAX_IMAGE_BYTES,
            });
        }
    }
    let (width, height) = header_size(&data, encoding).map_err(|source| SourceError::Decode {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(ViewImage {
        path: path.to_path_buf(),
        encoding,
        width,
        height,
        data,
    })
}

/// Decodes an image of `format` and encodes its RGB pixels as PNG.
fn to_png(data: &[u8], format: image::ImageFormat) -> Result<Vec<u8>, image::ImageError> {
    let rgb = image::load_from_memory_with_format(data, format)?.into_rgb8();
    let mut out = Vec::new();
    rgb.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)?;
    Ok(out)
}

impl ViewImage {
    /// The view's pixels.
    pub fn decode(&self) -> Result<image::RgbImage, SourceError> {
        decode_rgb(&self.data, self.encoding).map_err(|source| SourceError::Decode {
            path: self.path.clone(),
            source,
        })
    }
}

/// Shrinks a view so that its longer side is at most `max_side` pixels, re-encoded as JPEG
/// (quality 90); smaller views are kept as they are. Edge devices do this to save bandwidth.
pub fn fit_within(v: &ViewImage, max_side: u32) -> Result<ViewImage, SourceError> {
    if v.width.max(v.height) <= max_side || max_side == 0 {
        return Ok(v.clone());
    }
    let img = image::DynamicImage::ImageRgb8(v.decode()?);
    let small = img
        .resize(max_side, max_side, image::imageops::FilterType::Triangle)
        .into_rgb8();
    let mut data = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut data, 90)
        .encode_image(&small)
        .map_err(|source| SourceError::Encode {
            path: v.path.clone(),
            source,
        })?;
    Ok(ViewImage {
        path: v.path.clone(),
        encoding: ImageEncoding::Jpeg,
        width: small.width(),
        height: small.height(),
        data,
    })
}

/// Loads the objects of a folder. `max_views` keeps the first views of each object only.
pub fn load_folder(
    dir: &Path,
    layout: Layout,
    max_views: Option<usize>,
) -> Result<Vec<SourceObject>, SourceError> {
    if !dir.is_dir() {
        return Err(SourceError::NotAFolder(dir.to_path_buf()));
    }
    let subdirs: Vec<PathBuf> = sorted_entries(dir)?
        .into_iter()
        .filter(|p| p.is_dir())
        .collect();
    let mut per_dir = Vec::new();
    for sub in &subdirs {
        let files = image_files(sub)?;
        if !files.is_empty() {
            per_dir.push((sub.clone(), files));
        }
    }
    if per_dir.is_empty() {
        return Err(SourceError::NoImages(dir.to_path_buf()));
    }
    let is_tool = per_dir
        .iter()
        .all(|(_, files)| files.iter().all(|f| tool_name(f).is_some()));
    let layout = match layout {
        Layout::Auto if is_tool => Layout::Tool,
        Layout::Auto => Layout::Objects,
        Layout::Tool if !is_tool => return Err(SourceError::NotToolLayout(dir.to_path_buf())),
        l => l,
    };
    let keep = |mut views: Vec<PathBuf>| {
        if let Some(m) = max_views {
            views.truncate(m.max(1));
        }
        views
    };
    let mut objects = Vec::new();
    for (sub, files) in per_dir {
        let folder = sub
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("?")
            .to_string();
        if layout == Layout::Tool {
            let mut by_object: BTreeMap<u32, BTreeMap<u32, PathBuf>> = BTreeMap::new();
            for f in files {
                if let Some((i, j)) = tool_name(&f) {
                    by_object.entry(i).or_default().insert(j, f);
                }
            }
            for (i, views) in by_object {
                let paths = keep(views.into_values().collect());
                objects.push(SourceObject {
                    name: format!("{folder}/{i}"),
                    label: Some(folder.clone()),
                    views: paths
                        .iter()
                        .map(|p| read_view(p))
                        .collect::<Result<_, _>>()?,
                });
            }
        } else {
            let paths = keep(files);
            objects.push(SourceObject {
                name: folder,
                label: None,
                views: paths
                    .iter()
                    .map(|p| read_view(p))
                    .collect::<Result<_, _>>()?,
            });
        }
    }
    if objects.len() > limits::MAX_OBJECTS {
        return Err(SourceError::TooManyObjects {
            count: objects.len(),
            max: limits::MAX_OBJECTS,
        });
    }
    if let Some(o) = objects
        .iter()
        .find(|o| o.views.len() > limits::MAX_VIEWS as usize)
    {
        return Err(SourceError::TooManyViews {
            object: o.name.clone(),
            views: o.views.len(),
            max: limits::MAX_VIEWS,
        });
    }
    Ok(objects)
}

/// The bundled sample session: `$URS_SAMPLE_DIR`, else `samples/tools-blc2` under the current
/// directory (the repository root).
pub fn bundled_sample_dir() -> PathBuf {
    std::env::var_os("URS_SAMPLE_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("samples/tools-blc2"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tool_names_parse() {
        assert_eq!(tool_name(Path::new("a/34.jpg")), Some((3, 4)));
        assert_eq!(tool_name(Path::new("a/104.jpg")), Some((10, 4)));
        assert_eq!(tool_name(Path::new("a/4.jpg")), None);
        assert_eq!(tool_name(Path::new("a/x4.jpg")), None);
    }

    #[test]
    fn other_still_formats_are_read_as_png() {
        let dir = std::env::temp_dir().join(format!("urs-vision-formats-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        // A 3x2 grey PGM (P5), the format face datasets ship in.
        let pgm = dir.join("face.PGM");
        let mut bytes = b"P5\n3 2\n255\n".to_vec();
        bytes.extend_from_slice(&[0, 50, 100, 150, 200, 250]);
        std::fs::write(&pgm, &bytes).unwrap();
        let v = read_view(&pgm).unwrap();
        assert_eq!((v.encoding, v.width, v.height), (ImageEncoding::Png, 3, 2));
        let rgb = v.decode().unwrap();
        assert_eq!(rgb.get_pixel(1, 0).0, [50, 50, 50]);
        assert_eq!(rgb.get_pixel(2, 1).0, [250, 250, 250]);
        // BMP, TIFF and WebP (lossless) through the image crate's own encoders.
        let img =
            image::RgbImage::from_fn(4, 3, |x, y| image::Rgb([x as u8 * 60, y as u8 * 80, 7]));
        for (name, format) in [
            ("a.bmp", image::ImageFormat::Bmp),
            ("a.tif", image::ImageFormat::Tiff),
            ("a.webp", image::ImageFormat::WebP),
        ] {
            let path = dir.join(name);
            img.save_with_format(&path, format).unwrap();
            let v = read_view(&path).unwrap();
            assert_eq!(v.encoding, ImageEncoding::Png, "{name}");
            assert_eq!(v.decode().unwrap(), img, "{name}");
        }
        // A broken PGM is a clear error, not a panic.
        let bad = dir.join("bad.pgm");
        std::fs::write(&bad, b"P5\n3 2\n255\n\x00").unwrap();
        assert!(matches!(read_view(&bad), Err(SourceError::Encode { .. })));
        assert!(matches!(
            read_view(&dir.join("x.gif")),
            Err(SourceError::NotAnImage(_))
        ));
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
