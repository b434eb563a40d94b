//! urs-vision: the pure image work of a cell, shared by camera-edge, the inference worker and
//! the offline tools (no bus, no runtime, no camera driver).
//!
//! - [`decode`]: encoded bytes to pixels ([`decode_rgb`], with the protocol's limits) and the one
//!   mapping of `ImageEncoding` to the `image` crate's formats ([`image_format`]);
//! - [`region`]: regions as the protocol's `Roi` ([`RoiExt`]: corners, overlap, crops) and the
//!   square crop around an object ([`square_region`]);
//! - [`locate`]: where the object of a view lies (segmentation against the table, connected
//!   components, moments), or every object of an overhead capture;
//! - [`object_box`]: the inference worker's quick object box (its `object` crop);
//! - [`calibration`]: camera-to-table homography, pick poses of located objects;
//! - [`source`]: views of objects from a folder of images (the sessions' and eval's datasets).

pub mod calibration;
pub mod decode;
pub mod locate;
pub mod object_box;
pub mod region;
pub mod source;

pub use calibration::{Calibration, CalibrationError, PointPair};
pub use decode::{decode_rgb, header_size, image_format, DecodeError, MAX_DECODE_PIXELS};
pub use locate::{
    locate, locate_all, median_background, object_region, object_regions, Background, LocateError,
    LocateParams, Located,
};
pub use object_box::object_box;
pub use region::{crop_rgb, iou, square_region, RoiExt, CROP_MARGIN};
pub use source::{
    bundled_sample_dir, fit_within, load_folder, read_view, Layout, SourceError, SourceObject,
    UnknownName, ViewImage, IMAGE_EXTENSIONS,
};
