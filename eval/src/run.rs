//! Running an evaluation: the model, the features, the paper's protocols over them.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};
use urs_cluster::MvecResult;
use urs_embed::{default_model_dir, find_onnxruntime, ResolvedModel};

use crate::dataset::{ClassDataset, Dataset, ToolDataset};
use crate::features::{Extractor, FeatureOptions};
use crate::protocol::{Clusterer, MvecStats, SingleViewStats};
use crate::results::*;
use crate::{dataset, protocol, EvalArgs, EvalError, BRIGHTNESS_LEVELS};

/// Resolves `lite0`/`lite1`/`lite2`, a manifest id or a manifest path.
pub fn resolve_model(model: &str, model_dir: Option<&Path>) -> Result<ResolvedModel, EvalError> {
    if model.ends_with(".json") {
        return Ok(ResolvedModel::load(Path::new(model))?);
    }
    let dir = model_dir.map_or_else(default_model_dir, Path::to_path_buf);
    let id = match model {
        "lite0" | "lite1" | "lite2" | "lite3" | "lite4" => format!("efficientnet_{model}"),
        other => other.to_string(),
    };
    Ok(ResolvedModel::find(&dir, &id)?)
}

fn progress_bar(len: usize, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len as u64);
    bar.set_style(
        ProgressStyle::with_template("{msg:>28} [{bar:30}] {pos}/{len}, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}

impl EvalArgs {
    fn config(&self) -> EvalConfig {
        EvalConfig {
            linkage: self.linkage,
            consensus_linkage: self.consensus_linkage,
            crop: self.crop,
            flip: self.flip,
            locate: self.locate,
            sqrt: self.sqrt,
            l2: self.l2,
            problems: self.problems,
            partitions: self.partitions,
            seeds: self.seeds,
            seed: self.seed,
            kmeans_n_init: self.kmeans.then_some(self.n_init),
        }
    }

    fn options(&self, brightness: f32) -> FeatureOptions {
        FeatureOptions {
            crop: self.crop,
            flip: self.flip,
            brightness,
            locate: self.locate,
        }
    }
}

/// Runs the evaluation `args` describe; also returns the heatmap run (tool layout).
pub fn run(args: &EvalArgs) -> Result<(Report, Option<Heatmap>), EvalError> {
    let model = resolve_model(&args.model, args.model_dir.as_deref())?;
    let ort = find_onnxruntime(args.ort_lib.as_deref())?;
    let threads = args.threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let info = ModelInfo {
        name: model.spec.id.clone(),
        sha256: model.spec.sha256.clone(),
        input_size: model.spec.input_size,
        feature_dim: model.spec.feature_dim,
    };
    let mut extractor = Extractor::new(model, &ort, threads, args.cache_dir.clone())?;
    match dataset::load(&args.dataset)? {
        Dataset::Tool(data) => {
            let (report, heat) = run_tool(args, &data, &mut extractor, info)?;
            Ok((Report::Tool(report), heat))
        }
        Dataset::Classes(data) => Ok((
            Report::Classes(run_classes(args, &data, &mut extractor, info)?),
            None,
        )),
    }
}

/// The worker's normalisation steps (`--sqrt`, `--l2`) on cached, flip-averaged features.
fn prepare(mut features: Vec<Vec<f32>>, args: &EvalArgs) -> Vec<Vec<f32>> {
    let recipe = urs_embed::Recipe {
        flip: args.flip,
        sqrt: args.sqrt,
        l2: args.l2,
    };
    for v in &mut features {
        recipe.normalise(v);
    }
    features
}

/// Single view and MVEC on one condition's features (flat, object by object).
fn study(
    args: &EvalArgs,
    flat: &[Vec<f32>],
    counts: &[usize],
    truth: &[usize],
    k: usize,
    what: &str,
) -> Result<
    (
        SingleViewStats,
        MvecStats,
        MvecResult,
        Option<SingleViewStats>,
    ),
    EvalError,
> {
    let mut objects: Vec<Vec<&[f32]>> = Vec::with_capacity(counts.len());
    let mut start = 0;
    for &c in counts {
        objects.push(flat[start..start + c].iter().map(Vec::as_slice).collect());
        start += c;
    }
    let bar = progress_bar(args.problems, &format!("{what} single view"));
    let single = protocol::single_view_study(
        &objects,
        truth,
        k,
        Clusterer::Agglomerative {
            linkage: args.linkage,
        },
        args.problems,
        args.seed,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    let kmeans = if args.kmeans {
        let bar = progress_bar(args.problems, &format!("{what} kmeans"));
        let s = protocol::single_view_study(
            &objects,
            truth,
            k,
            Clusterer::KMeans {
                n_init: args.n_init,
            },
            args.problems,
            args.seed,
            &|| bar.inc(1),
        )?;
        bar.finish_and_clear();
        Some(s)
    } else {
        None
    };
    let bar = progress_bar(args.seeds, &format!("{what} mvec"));
    let (mvec, first) = protocol::mvec_study(
        &objects,
        truth,
        k,
        args.partitions,
        args.seeds,
        args.seed,
        args.linkage,
        args.consensus_linkage,
        &|| bar.inc(1),
    )?;
    bar.finish_and_clear();
    Ok((single, mvec, first, kmeans))
}

/// The stream study of `--stream` (objects' views flat, `counts` views per object).
fn stream_of(
    args: &EvalArgs,
    flat: &[Vec<f32>],
    counts: &[usize],
    truth: &[usize],
    k: usize,
) -> Result<Option<crate::stream::StreamStats>, EvalError> {
    if !args.stream {
        return Ok(None);
    }
    let mut objects: Vec<Vec<&[f32]>> = Vec::with_capacity(counts.len());
    let mut start = 0;
    for &c in counts {
        objects.push(flat[start..start + c].iter().map(Vec::as_slice).collect());
        start += c;
    }
    let cfg = crate::stream::StreamConfig {
        session_objects: args.session_objects,
        memory_size: args.bin_memory_size,
        new_kind_distance: args.new_kind_distance,
        partitions: args.partitions,
        seeds: args.seeds,
        seed: args.seed,
        method: args.stream_method,
        linkage: args.linkage,
        consensus_linkage: args.consensus_linkage,
        param: args.stream_param,
        hold: args.stream_hold,
        first_by_class: args.stream_oracle_first,
    };
    Ok(Some(crate::stream::stream_study(&objects, truth, k, &cfg)?))
}

fn run_tool(
    args: &EvalArgs,
    data: &ToolDataset,
    extractor: &mut Extractor,
    model: ModelInfo,
) -> Result<(ToolReport, Option<Heatmap>), EvalError> {
    let k = data.classes.len();
    let mut conditions = BTreeMap::new();
    let mut timings = BTreeMap::new();
    let mut heat = None;
    let (mut t_features, mut t_protocols) = (0u64, 0u64);
    for cond in &data.conditions {
        if !args.conditions.is_empty() && !args.conditions.contains(&cond.name) {
            continue;
        }
        let images: Vec<_> = cond.views.iter().flatten().collect();
        let counts: Vec<usize> = cond.views.iter().map(Vec::len).collect();
        let t = Instant::now();
        let flat = prepare(
            extractor.features(&images, &args.options(1.0), &cond.name)?,
            args,
        );
        t_features += t.elapsed().as_millis() as u64;
        let t = Instant::now();
        let (single, mvec, first, kmeans) =
            study(args, &flat, &counts, &cond.labels, k, &cond.name)?;
        let fused = if args.fuse {
            let mut objects: Vec<Vec<&[f32]>> = Vec::new();
            let mut start = 0;
            for &c in &counts {
                objects.push(flat[start..start + c].iter().map(Vec::as_slice).collect());
                start += c;
            }
            Some(protocol::fused_views(
                &objects,
                &cond.labels,
                k,
                Clusterer::Agglomerative {
                    linkage: args.linkage,
                },
                args.seed,
            )?)
        } else {
            None
        };
        t_protocols += t.elapsed().as_millis() as u64;
        if cond.name == args.heatmap_condition || heat.is_none() {
            heat = Some(Heatmap {
                condition: cond.name.clone(),
                run: first,
                truth: cond.labels.clone(),
            });
        }
        conditions.insert(
            cond.name.clone(),
            ConditionReport {
                objects: counts.len(),
                views: images.len(),
                k,
                single_view: single,
                mvec,
                single_view_kmeans: kmeans,
                fused,
                stream: stream_of(args, &flat, &counts, &cond.labels, k)?,
            },
        );
    }
    if conditions.is_empty() {
        return Err(EvalError::Config(format!(
            "none of the conditions {:?} is in the dataset",
            args.conditions
        )));
    }
    let brightness = match data
        .conditions
        .iter()
        .find(|c| c.name == args.brightness_condition)
    {
        None => None,
        Some(cond) => {
            let images: Vec<_> = cond.views.iter().flatten().collect();
            let counts: Vec<usize> = cond.views.iter().map(Vec::len).collect();
            let mut levels = Vec::new();
            for (name, factor) in BRIGHTNESS_LEVELS {
                let t = Instant::now();
                let flat = prepare(
                    extractor.features(&images, &args.options(factor), &cond.name)?,
                    args,
                );
                t_features += t.elapsed().as_millis() as u64;
                let t = Instant::now();
                let mut quick = args.clone();
                quick.kmeans = false;
                let (single, mvec, _, _) = study(
                    &quick,
                    &flat,
                    &counts,
                    &cond.labels,
                    k,
                    &format!("{} {name}", cond.name),
                )?;
                t_protocols += t.elapsed().as_millis() as u64;
                levels.push(BrightnessLevel {
                    name: name.to_string(),
                    factor,
                    single_view: single,
                    mvec,
                });
            }
            Some(BrightnessReport {
                condition: cond.name.clone(),
                levels,
            })
        }
    };
    timings.insert("features".to_string(), t_features);
    timings.insert("protocols".to_string(), t_protocols);
    Ok((
        ToolReport {
            dataset: args.dataset.display().to_string(),
            layout: "tool".into(),
            model,
            config: args.config(),
            conditions,
            brightness,
            timings_ms: timings,
        },
        heat,
    ))
}

fn run_classes(
    args: &EvalArgs,
    data: &ClassDataset,
    extractor: &mut Extractor,
    model: ModelInfo,
) -> Result<ClassReport, EvalError> {
    let k = data.classes.len();
    let images: Vec<_> = data.images.iter().collect();
    let t = Instant::now();
    let flat = prepare(
        extractor.features(&images, &args.options(1.0), "images")?,
        args,
    );
    let t_features = t.elapsed().as_millis() as u64;
    let refs: Vec<&[f32]> = flat.iter().map(Vec::as_slice).collect();
    let t = Instant::now();
    let scores = protocol::whole_dataset(
        &refs,
        &data.labels,
        k,
        Clusterer::Agglomerative {
            linkage: args.linkage,
        },
        args.seed,
    )?;
    let kmeans = if args.kmeans {
        Some(protocol::whole_dataset(
            &refs,
            &data.labels,
            k,
            Clusterer::KMeans {
                n_init: args.n_init,
            },
            args.seed,
        )?)
    } else {
        None
    };
    let mut timings = BTreeMap::new();
    timings.insert("features".to_string(), t_features);
    timings.insert("protocols".to_string(), t.elapsed().as_millis() as u64);
    Ok(ClassReport {
        dataset: args.dataset.display().to_string(),
        layout: "classes".into(),
        model,
        config: args.config(),
        images: images.len(),
        k,
        nmi: scores.nmi,
        purity: scores.purity,
        ari: scores.ari,
        kmeans,
        stream: stream_of(args, &flat, &vec![1; flat.len()], &data.labels, k)?,
        timings_ms: timings,
    })
}
