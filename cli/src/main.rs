//! `urs`: the demo, and every node of a cell behind one binary.

use std::path::PathBuf;

use clap::{Parser, Subcommand};
use urs_bus::BusConfig;

/// Unsupervised robotic sorting over Zenoh.
#[derive(Debug, Parser)]
#[command(name = "urs", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// The whole cell in one process on the bundled sample: camera-edge, two inference
    /// workers, consensus, the arm-bridge and the recorder, over in-process Zenoh sessions.
    Demo(urs::demo::DemoArgs),
    /// Runs one node of a cell.
    Node {
        #[command(subcommand)]
        node: Node,
    },
    /// Records every urs message to MCAP until Ctrl-C (the recorder node); or, with
    /// `--recover FILE`, rewrites what can be read of a damaged recording into `--output`.
    Record {
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::args::recorder::RecorderArgs,
        /// A recording whose recorder died (e.g. kill -9): save its complete chunks to --output.
        #[arg(long, value_name = "FILE")]
        recover: Option<PathBuf>,
    },
    /// Measures sorting quality on an image dataset the way the paper does (single view, MVEC,
    /// brightness; or one clustering of a class-folder dataset).
    Eval {
        #[command(flatten)]
        args: urs_eval::EvalArgs,
    },
    /// Follows a cell or one session from any host: one line per event (features, decision,
    /// arm commands and states, errors) until the session completes.
    Watch {
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::watch::WatchArgs,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        bench: Bench,
    },
    /// What a recording holds: duration, channels, rates, sizes, schemas, sessions and decisions.
    Info {
        /// The recording.
        file: PathBuf,
        /// One JSON object instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Republishes a recording to Zenoh in recorded order.
    Replay {
        /// The recording.
        file: PathBuf,
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::args::replay::ReplayArgs,
    },
    /// Re-runs each recording's manifests and frames through fresh inference, consensus and
    /// arm-bridge code and compares every output: exit 0 when identical, 1 with a diff otherwise.
    Verify {
        /// Recordings.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Largest absolute difference allowed per feature value.
        #[arg(long, default_value_t = 1e-4)]
        tolerance: f32,
        /// One JSON object per recording instead of text.
        #[arg(long)]
        json: bool,
        /// Feature space (model id and recipe, e.g. `efficientnet_lite0+flip+sqrt+l2`) to embed
        /// with (default: what each recording's workers published, else what its features name).
        #[arg(long)]
        model: Option<String>,
        /// Folder of model manifests (default: $URS_MODEL_DIR or ./models).
        #[arg(long)]
        model_dir: Option<PathBuf>,
        /// ONNX Runtime library (default: $ORT_DYLIB_PATH or the one in ./.venv).
        #[arg(long)]
        ort_lib: Option<PathBuf>,
    },
}

#[derive(Debug, Subcommand)]
enum Bench {
    /// Session throughput and latency for 1, 2, 4, 8 workers (synthetic or real inference).
    Scale(urs::scale::ScaleArgs),
    /// Zenoh throughput of frame-sized messages between two processes (run one per host).
    Transport(urs::transport::TransportArgs),
}

#[derive(Debug, Subcommand)]
enum Node {
    /// Publishes one session from a folder of images and dispatches its frames.
    CameraEdge {
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::args::camera::CameraArgs,
    },
    /// Runs the CNN on the frames assigned to it.
    InferenceWorker {
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::args::worker::WorkerArgs,
    },
    /// Decides the bins of each session.
    Consensus {
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::args::consensus::ConsensusArgs,
    },
    /// Executes decisions on the (simulated) arm.
    ArmBridge {
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::args::arm::ArmArgs,
    },
    /// Records every urs message to MCAP until Ctrl-C (what `urs record` runs).
    Recorder {
        #[command(flatten)]
        bus: BusConfig,
        #[command(flatten)]
        args: urs::args::recorder::RecorderArgs,
    },
    /// A Zenoh router (what zenohd does) for a site: the other nodes connect to it.
    Router {
        #[command(flatten)]
        bus: BusConfig,
    },
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Demo(args) => {
            // The demo narrates on stdout; node logs only when something goes wrong.
            urs_bus::init_tracing_with("warn,zenoh::net::runtime::orchestrator=error");
            let report = urs::demo::run(&args).await?;
            if args.json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                urs::demo::print_report(&report);
            }
        }
        Command::Node { node } => {
            urs_bus::init_tracing();
            match node {
                Node::CameraEdge { args, .. } if args.list_cameras => {
                    for camera in urs_camera::list_cameras() {
                        println!("{camera}");
                    }
                }
                Node::CameraEdge { bus, args } => {
                    let report = urs_camera_edge::serve(&bus, &args.into_config()?).await?;
                    println!("{}", serde_json::to_string(&report)?);
                }
                Node::InferenceWorker { bus, args } => {
                    urs_inference_worker::serve(
                        &bus,
                        args.into_config()?,
                        urs_bus::stop_on_signal(),
                    )
                    .await?
                }
                Node::Consensus { bus, args } => {
                    urs_consensus::serve(&bus, args.into_config()?, urs_bus::stop_on_signal())
                        .await?
                }
                Node::ArmBridge { bus, args } => {
                    urs_arm_bridge::serve(&bus, args.into_config()?, urs_bus::stop_on_signal())
                        .await?
                }
                Node::Recorder { bus, args } => {
                    let summary =
                        urs_recorder::serve(&bus, args.into_config()?, urs_bus::stop_on_signal())
                            .await?;
                    println!("{}", serde_json::to_string(&summary)?);
                }
                Node::Router { bus } => {
                    let bus = BusConfig {
                        mode: bus.mode.or(Some(urs_bus::Mode::Router)),
                        ..bus
                    };
                    let session = urs_bus::open(&bus).await?;
                    tracing::info!(listen = ?bus.listen, "router up");
                    urs_bus::stop_on_signal().wait().await;
                    session
                        .close()
                        .await
                        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
                }
            }
        }
        Command::Record { bus, args, recover } => {
            urs_bus::init_tracing();
            let config = args.into_config()?;
            if let Some(src) = recover {
                let report = urs_recording::recover(&src, &config.output)?;
                println!("{}", serde_json::to_string(&report)?);
                return Ok(());
            }
            let summary = urs_recorder::serve(&bus, config, urs_bus::stop_on_signal()).await?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Watch { bus, args } => {
            urs_bus::init_tracing_with("warn");
            match urs::watch::run(&bus, &args).await? {
                urs::watch::Ending::Complete | urs::watch::Ending::Stopped => {}
                urs::watch::Ending::Failed => std::process::exit(2),
                urs::watch::Ending::TimedOut => {
                    eprintln!("watch: timed out after {} s", args.timeout_s);
                    std::process::exit(3);
                }
            }
        }
        Command::Bench {
            bench: Bench::Scale(args),
        } => {
            urs_bus::init_tracing_with("warn,zenoh::net::runtime::orchestrator=error");
            let report = urs::scale::run(&args).await?;
            if args.json {
                println!("{}", serde_json::to_string(&report)?);
            }
        }
        Command::Bench {
            bench: Bench::Transport(args),
        } => {
            urs_bus::init_tracing_with("warn");
            let report = urs::transport::run(&args).await?;
            println!("{}", serde_json::to_string(&report)?);
            anyhow::ensure!(report.lost == 0, "{} messages lost", report.lost);
        }
        Command::Info { file, json } => {
            let rec = urs_recording::Recording::open(&file)?;
            let info = urs_replay::info(&rec);
            if json {
                println!("{}", serde_json::to_string(&info)?);
            } else {
                urs_replay::info::print(&info);
            }
        }
        Command::Replay { file, bus, args } => {
            urs_bus::init_tracing();
            let rec = urs_recording::Recording::open(&file)?;
            let session = urs_bus::open(&bus).await?;
            let report = urs_replay::replay(&session, &rec, &args.into_options()).await?;
            println!("{}", serde_json::to_string(&report)?);
            session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
        }
        Command::Verify {
            files,
            tolerance,
            json,
            model,
            model_dir,
            ort_lib,
        } => {
            urs_bus::init_tracing_with("warn");
            let opts = urs_replay::VerifyOptions {
                tolerance,
                ..urs_replay::VerifyOptions::default()
            };
            // One embedder per configuration, loaded again only when a recording needs another.
            let mut loaded: Option<(urs_embed::EmbedConfig, urs_embed::Embedder)> = None;
            let mut all_identical = true;
            for file in files {
                let rec = urs_recording::Recording::open(&file)?;
                let config = match &model {
                    Some(space) => {
                        urs_embed::EmbedConfig::from_feature_space(space).ok_or_else(|| {
                            anyhow::anyhow!("--model: unknown feature space {space:?}")
                        })?
                    }
                    None => urs_replay::embedding_for(&rec)?.0,
                };
                if loaded.as_ref().map(|(c, _)| c) != Some(&config) {
                    let dir = model_dir
                        .clone()
                        .unwrap_or_else(urs_embed::default_model_dir);
                    let embedder =
                        urs_embed::Embedder::from_config(&config, &dir, ort_lib.as_deref())?;
                    loaded = Some((config, embedder));
                }
                let Some((_, embedder)) = loaded.as_mut() else {
                    anyhow::bail!("no model loaded");
                };
                let verdict = urs_replay::verify(&rec, embedder, &opts)?;
                all_identical &= verdict.identical();
                if json {
                    println!("{}", serde_json::to_string(&verdict)?);
                } else {
                    urs_replay::verify::print(&verdict);
                }
            }
            if !all_identical {
                eprintln!("verification failed: the replay diverged from the recording");
                std::process::exit(1);
            }
        }
        Command::Eval { args } => {
            urs_bus::init_tracing_with("warn");
            let (report, heat) = urs_eval::run(&args)?;
            if let Some(dir) = &args.report {
                urs_eval::report::write(dir, &report, heat.as_ref())?;
            }
            if args.json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                print!("{}", urs_eval::report::markdown(&report));
            }
        }
    }
    Ok(())
}
