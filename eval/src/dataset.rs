//! The two dataset layouts of `urs eval`.
//!
//! - tool layout: `<root>/conditionsB/<class>/<i><j>.jpg` (or a single `<class>/<i><j>.jpg`
//!   folder), read with the camera-edge loader the pipeline uses;
//! - class-folder layout: `<root>/<class>/<image>`, every image one object labelled by its folder.

use std::path::{Path, PathBuf};

use urs_vision::{load_folder, read_view, Layout, ViewImage};

use crate::EvalError;

/// One condition of the tool layout.
#[derive(Debug, Clone)]
pub struct Condition {
    /// Folder name, e.g. `conditions1`.
    pub name: String,
    /// Objects in loader order; `views[i]` are the images of object `i`.
    pub views: Vec<Vec<ViewImage>>,
    /// Object names (`driver/3`).
    pub names: Vec<String>,
    /// Class index of each object (into [`ToolDataset::classes`]).
    pub labels: Vec<usize>,
}

/// The tool layout: conditions of multi-view objects.
#[derive(Debug, Clone)]
pub struct ToolDataset {
    /// Sorted class names (union over conditions).
    pub classes: Vec<String>,
    /// Conditions in folder order.
    pub conditions: Vec<Condition>,
}

/// The class-folder layout: single images labelled by folder.
#[derive(Debug, Clone)]
pub struct ClassDataset {
    /// Sorted class names.
    pub classes: Vec<String>,
    /// Every image, class by class, in file-name order.
    pub images: Vec<ViewImage>,
    /// Class index of each image.
    pub labels: Vec<usize>,
}

/// A dataset in either layout.
#[derive(Debug, Clone)]
pub enum Dataset {
    /// `conditionsB/<class>/<i><j>.jpg`.
    Tool(ToolDataset),
    /// `<class>/<image>`.
    Classes(ClassDataset),
}

fn subdirs(dir: &Path) -> Result<Vec<PathBuf>, EvalError> {
    let io = |source: std::io::Error| EvalError::DatasetIo {
        path: dir.to_path_buf(),
        source,
    };
    let mut out: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(io)?
        .map(|e| e.map(|e| e.path()))
        .collect::<Result<Vec<_>, _>>()
        .map_err(io)?
        .into_iter()
        .filter(|p| p.is_dir())
        .collect();
    out.sort();
    Ok(out)
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .and_then(|n| n.to_str())
        .unwrap_or("?")
        .to_string()
}

fn load_condition(dir: &Path) -> Result<(String, Vec<urs_vision::SourceObject>), EvalError> {
    let objects =
        load_folder(dir, Layout::Tool, None).map_err(|e| EvalError::Dataset(e.to_string()))?;
    Ok((file_name(dir), objects))
}

/// Loads `root`, recognising the layout: sub-folders named `conditions*` (or `<class>/<i><j>`
/// files directly) make the tool layout, anything else the class-folder layout.
pub fn load(root: &Path) -> Result<Dataset, EvalError> {
    if !root.is_dir() {
        return Err(EvalError::Dataset(format!(
            "{} is not a folder",
            root.display()
        )));
    }
    let dirs = subdirs(root)?;
    let condition_dirs: Vec<&PathBuf> = dirs
        .iter()
        .filter(|d| file_name(d).starts_with("conditions"))
        .collect();
    let raw = if !condition_dirs.is_empty() {
        condition_dirs
            .iter()
            .map(|d| load_condition(d))
            .collect::<Result<Vec<_>, _>>()?
    } else if let Ok(c) = load_condition(root) {
        vec![c]
    } else {
        return load_classes(root, &dirs).map(Dataset::Classes);
    };
    let mut classes: Vec<String> = raw
        .iter()
        .flat_map(|(_, objs)| objs.iter().filter_map(|o| o.label.clone()))
        .collect();
    classes.sort();
    classes.dedup();
    let conditions = raw
        .into_iter()
        .map(|(name, objs)| {
            let labels = objs
                .iter()
                .map(|o| {
                    o.label
                        .as_ref()
                        .and_then(|l| classes.iter().position(|c| c == l))
                        .unwrap_or(0)
                })
                .collect();
            Condition {
                name,
                names: objs.iter().map(|o| o.name.clone()).collect(),
                labels,
                views: objs.into_iter().map(|o| o.views).collect(),
            }
        })
        .collect();
    Ok(Dataset::Tool(ToolDataset {
        classes,
        conditions,
    }))
}

fn load_classes(root: &Path, dirs: &[PathBuf]) -> Result<ClassDataset, EvalError> {
    let mut classes = Vec::new();
    let mut images = Vec::new();
    let mut labels = Vec::new();
    for dir in dirs {
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|source| EvalError::DatasetIo {
                path: dir.to_path_buf(),
                source,
            })?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_file()
                    && p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                        urs_vision::IMAGE_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str())
                    })
            })
            .collect();
        if files.is_empty() {
            continue;
        }
        files.sort();
        let class = classes.len();
        classes.push(file_name(dir));
        for f in files {
            images.push(read_view(&f).map_err(|e| EvalError::Dataset(e.to_string()))?);
            labels.push(class);
        }
    }
    if classes.len() < 2 {
        return Err(EvalError::Dataset(format!(
            "{}: neither conditions*/ sub-folders (tool layout) nor at least two class folders of images",
            root.display()
        )));
    }
    Ok(ClassDataset {
        classes,
        images,
        labels,
    })
}
