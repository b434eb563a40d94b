//! Capture plans: how captures of the workspace become the views of the objects to sort.
//!
//! - **Overhead** ([`overhead_objects`]): one fixed camera looks down on the whole table. One
//!   capture is segmented against the table (a learned picture of the empty table, or the
//!   uniform colour of its border), every object found is cropped with a margin
//!   ([`urs_vision::CROP_MARGIN`]) into its own view, and its pick pose comes from its centroid and
//!   principal axis through the camera's calibration. One view per object: a single-view
//!   session.
//! - **Arm-mounted** (camera-edge's `viewpoints`, which talks to the arm over the bus): the
//!   camera rides on the arm; for every object the arm goes to each viewpoint of the
//!   configuration and camera-edge captures a view there, so every object gets several views
//!   (the multi-view case of MVEC).

use image::RgbImage;
use urs_protocol::{ImageEncoding, Pose, Roi};
use urs_vision::{
    locate_all, square_region, Background, Calibration, LocateParams, Located, RoiExt,
    SourceObject, ViewImage, CROP_MARGIN,
};

use crate::CameraError;

/// Options of the overhead plan.
#[derive(Debug, Clone)]
pub struct OverheadOptions {
    /// At most this many objects per capture.
    pub max_objects: usize,
    /// Skip objects that touch the frame (they may be cut off, and their pose is doubtful).
    pub skip_edge_objects: bool,
    /// JPEG quality of the object crops.
    pub jpeg_quality: u8,
    /// Height of the table surface in the arm's base frame, metres (the z of the poses).
    pub table_z_m: f64,
    /// Segmentation tuning.
    pub params: LocateParams,
}

impl Default for OverheadOptions {
    fn default() -> Self {
        OverheadOptions {
            max_objects: 64,
            skip_edge_objects: true,
            jpeg_quality: 92,
            table_z_m: 0.0,
            params: LocateParams::default(),
        }
    }
}

/// One object found in an overhead capture.
#[derive(Debug, Clone)]
pub struct OverheadObject {
    /// What segmentation measured, in the capture's pixels.
    pub located: Located,
    /// The square crop sent as the object's view.
    pub region: Roi,
    /// Its pick pose (with a calibration).
    pub pose: Option<Pose>,
    /// The crop, JPEG.
    pub view: ViewImage,
}

/// What the overhead plan made of one capture.
#[derive(Debug, Clone, Default)]
pub struct OverheadCapture {
    /// The objects, in reading order (rows of the table from the top, then left to right).
    pub objects: Vec<OverheadObject>,
    /// Objects left out because they touch the frame.
    pub skipped_at_edge: usize,
}

impl OverheadCapture {
    /// The objects as a session source (one view each, named `scene/<i>`) and their poses.
    pub fn into_session_parts(self) -> (Vec<SourceObject>, Vec<Option<Pose>>) {
        self.objects
            .into_iter()
            .enumerate()
            .map(|(i, o)| {
                (
                    SourceObject {
                        name: format!("scene/{i}"),
                        label: None,
                        views: vec![o.view],
                    },
                    o.pose,
                )
            })
            .unzip()
    }
}

/// Segments one capture of the table into its objects (see the module documentation).
/// `background`: a picture of the empty table from the same camera, or `None` for a uniform
/// table (modelled from the capture's border).
pub fn overhead_objects(
    capture: &RgbImage,
    background: Option<&RgbImage>,
    calibration: Option<&Calibration>,
    opts: &OverheadOptions,
) -> Result<OverheadCapture, CameraError> {
    let bg = match background {
        Some(b) => Background::Reference(b),
        None => Background::Border,
    };
    let found = locate_all(capture, bg, &opts.params, opts.max_objects)?;
    let (w, h) = capture.dimensions();
    let mut out = OverheadCapture::default();
    let mut kept: Vec<Located> = Vec::new();
    for l in found {
        if opts.skip_edge_objects && l.touches_edge {
            out.skipped_at_edge += 1;
            continue;
        }
        kept.push(l);
    }
    // Reading order: quantise rows to the median object height so that objects on one row
    // keep their left-to-right order despite small vertical offsets.
    let mut heights: Vec<u32> = kept.iter().map(|l| l.bbox_px.height).collect();
    heights.sort_unstable();
    let row = f64::from(heights.get(heights.len() / 2).copied().unwrap_or(1).max(1));
    kept.sort_by(|a, b| {
        let ra = (a.centroid_px.1 / row).floor();
        let rb = (b.centroid_px.1 / row).floor();
        ra.total_cmp(&rb)
            .then(a.centroid_px.0.total_cmp(&b.centroid_px.0))
    });
    for l in kept {
        let region = square_region(l.bbox_px, w, h, CROP_MARGIN);
        let crop = region.crop(capture);
        let mut data = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut data, opts.jpeg_quality)
            .encode_image(&crop)
            .map_err(|source| CameraError::Encode {
                what: "an object crop",
                source,
            })?;
        let pose = match calibration {
            Some(cal) => Some(cal.pick_pose(&l, (w, h), opts.table_z_m)?),
            None => None,
        };
        out.objects.push(OverheadObject {
            view: ViewImage {
                path: format!("capture@{},{}", region.x, region.y).into(),
                encoding: ImageEncoding::Jpeg,
                width: crop.width(),
                height: crop.height(),
                data,
            },
            located: l,
            region,
            pose,
        });
    }
    Ok(out)
}
