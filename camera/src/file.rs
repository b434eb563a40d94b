//! A camera that plays still images from disk: one file, or a folder whose images (`.jpg`,
//! `.jpeg`, `.png`) are returned in sorted file-name order, cycling.

use std::path::{Path, PathBuf};

use crate::{now_ns, Camera, CameraError, CameraInfo, CameraKind, CapturedFrame, FramePixels};

/// Still images as a [`Camera`].
#[derive(Debug, Clone)]
pub struct FileCamera {
    source: PathBuf,
    files: Vec<PathBuf>,
    next: usize,
    frame_id: u64,
    passthrough_jpeg: bool,
}

fn is_image(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
        .unwrap_or(false)
}

fn io_error(path: &Path) -> impl Fn(std::io::Error) -> CameraError + '_ {
    move |source| CameraError::Io {
        path: path.display().to_string(),
        source,
    }
}

fn file_error(path: &Path, reason: impl ToString) -> CameraError {
    CameraError::File {
        path: path.display().to_string(),
        reason: reason.to_string(),
    }
}

impl FileCamera {
    /// A camera over one image file, or over the images of a folder (sorted by name; at least
    /// one).
    pub fn open(path: impl AsRef<Path>) -> Result<Self, CameraError> {
        let path = path.as_ref();
        let meta = std::fs::metadata(path).map_err(io_error(path))?;
        let files = if meta.is_dir() {
            let mut files = Vec::new();
            for entry in std::fs::read_dir(path).map_err(io_error(path))? {
                let p = entry.map_err(io_error(path))?.path();
                if p.is_file() && is_image(&p) {
                    files.push(p);
                }
            }
            files.sort();
            if files.is_empty() {
                return Err(file_error(
                    path,
                    "no .jpg, .jpeg or .png image in the folder",
                ));
            }
            files
        } else {
            vec![path.to_path_buf()]
        };
        Ok(Self {
            source: path.to_path_buf(),
            files,
            next: 0,
            frame_id: 0,
            passthrough_jpeg: false,
        })
    }

    /// Returns JPEG files as they are ([`FramePixels::Jpeg`]) instead of decoding them.
    pub fn with_jpeg_passthrough(mut self, on: bool) -> Self {
        self.passthrough_jpeg = on;
        self
    }

    /// The images it cycles through, in order.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }
}

impl Camera for FileCamera {
    fn info(&self) -> CameraInfo {
        let name = self
            .source
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        CameraInfo {
            id: self.source.display().to_string(),
            vendor: "file".into(),
            model: name,
            kind: CameraKind::File,
            address: self.source.display().to_string(),
        }
    }

    fn capture(&mut self) -> Result<CapturedFrame, CameraError> {
        let path = self.files[self.next % self.files.len()].clone();
        self.next = (self.next + 1) % self.files.len();
        let bytes = std::fs::read(&path).map_err(io_error(&path))?;
        let received_ns = now_ns();
        let format = image::guess_format(&bytes).map_err(|e| file_error(&path, e))?;
        let (pixels, width, height) = if self.passthrough_jpeg && format == image::ImageFormat::Jpeg
        {
            // Decode once anyway: a passthrough frame must be a JPEG that decodes.
            let (w, h) = crate::pixel::decode_jpeg(&bytes)
                .map_err(|e| file_error(&path, e))?
                .dimensions();
            (FramePixels::Jpeg(bytes), w, h)
        } else {
            let encoding = urs_vision::decode::encoding_of(format)
                .ok_or_else(|| file_error(&path, format!("unsupported format {format:?}")))?;
            let img = urs_vision::decode_rgb(&bytes, encoding).map_err(|e| file_error(&path, e))?;
            let (w, h) = img.dimensions();
            (FramePixels::Rgb(img), w, h)
        };
        let frame_id = self.frame_id;
        self.frame_id += 1;
        Ok(CapturedFrame {
            pixels,
            width,
            height,
            timestamp_ns: received_ns,
            timestamp_from_camera: false,
            received_ns,
            frame_id,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cycles_a_folder_in_sorted_order() {
        let dir = tempfile::tempdir().unwrap();
        for (name, v) in [("b.png", 20u8), ("a.png", 10), ("c.jpg", 30)] {
            let img = image::RgbImage::from_pixel(4 + u32::from(v) / 10, 3, image::Rgb([v; 3]));
            img.save(dir.path().join(name)).unwrap();
        }
        std::fs::write(dir.path().join("notes.txt"), "not an image").unwrap();
        let mut cam = FileCamera::open(dir.path()).unwrap();
        assert_eq!(cam.files().len(), 3);
        let widths: Vec<u32> = (0..4).map(|_| cam.capture().unwrap().width).collect();
        assert_eq!(widths, vec![5, 6, 7, 5]);
        let frame = cam.capture().unwrap();
        assert_eq!(frame.frame_id, 4);
        assert_eq!(frame.to_rgb().unwrap().get_pixel(0, 0).0, [20; 3]);
        assert_eq!(cam.info().kind, CameraKind::File);
    }

    #[test]
    fn jpeg_passthrough_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.jpg");
        image::RgbImage::from_pixel(16, 8, image::Rgb([1, 2, 3]))
            .save(&path)
            .unwrap();
        let mut cam = FileCamera::open(&path).unwrap().with_jpeg_passthrough(true);
        let frame = cam.capture().unwrap();
        assert!(matches!(frame.pixels, FramePixels::Jpeg(_)));
        assert_eq!((frame.width, frame.height), (16, 8));
        assert_eq!(frame.to_jpeg(90).unwrap(), std::fs::read(&path).unwrap());

        std::fs::write(&path, b"\xff\xd8 broken").unwrap();
        assert!(cam.capture().is_err());
        assert!(FileCamera::open(dir.path().join("missing")).is_err());
        let empty = tempfile::tempdir().unwrap();
        assert!(FileCamera::open(empty.path()).is_err());
    }
}
