//! `urs`: the demo, and every node of a cell behind one binary.

use std::path::PathBuf;

use clap::{CommandFactory, Parser, Subcommand};
use urs::args::bus::BusArgs;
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
    ///
    /// Prints the sort (each object's bin, the NMI and purity against the true classes) and
    /// writes the MCAP recording (`--recording`, default out/demo.mcap) and, next to it, a
    /// contact sheet (out/demo.png: one row per bin, each object's first view with its true
    /// class and confidence).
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
        bus: BusArgs,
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
        bus: BusArgs,
        #[command(flatten)]
        args: urs::watch::WatchArgs,
    },
    /// What each bin of a cell holds (consensus's bin memory), and `urs bins empty <bin>|--all`
    /// when the operator has emptied bins.
    Bins {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        args: urs::bins::BinsArgs,
    },
    /// Serves a cell live to Foxglove over its WebSocket protocol (camera frames, bins, arm
    /// pose, session progress): open `ws://<host>:8765` in Foxglove.
    View {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        args: urs::view::ViewArgs,
    },
    /// A cell's certificates (CA, one per role and identity) and its router's ACL.
    Pki {
        #[command(subcommand)]
        command: urs::pki::PkiCommand,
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
        bus: BusArgs,
        #[command(flatten)]
        args: urs::args::replay::ReplayArgs,
    },
    /// Prints a shell completion script: `urs completions bash > ~/.local/share/bash-completion/completions/urs`,
    /// `urs completions zsh > ~/.zfunc/_urs`, `urs completions fish > ~/.config/fish/completions/urs.fish`.
    Completions {
        /// The shell (bash, zsh, fish, elvish, powershell).
        shell: clap_complete::Shell,
    },
    /// Re-runs each recording's manifests and frames through fresh inference, consensus and
    /// arm-bridge code and compares every output.
    ///
    /// Each arm command is re-planned from the joints the recording shows the arm started it at
    /// (its `started` status), and a command sent again after a recorded interruption (a failed
    /// or emergency_stop status, a restarted arm-bridge) is compared with its own plan and counted
    /// as re-planned. A session the recording does not hold whole (messages published while the
    /// router or the recorder was down, or before the file began) is INCOMPLETE, with what is
    /// missing; what is there is still compared.
    ///
    /// Files given together are verified as one stream (the files of a shift: split parts, a
    /// restarted recorder), in log-time order, so a session spanning two files is whole; a file
    /// that records other keys, or was recorded at the same time as the previous one, starts a
    /// stream of its own (said on stderr). `--separately` verifies each file on its own.
    ///
    /// Exit status: 0 every session identical; 1 a session diverged; 3 no divergence, but a
    /// session is incomplete (0 with `--allow-incomplete`); 2 verification could not run (an
    /// unreadable file, a missing model).
    #[command(verbatim_doc_comment)]
    Verify {
        /// Recordings.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Exit 0, not 3, when sessions are incomplete but nothing diverged.
        #[arg(long)]
        allow_incomplete: bool,
        /// Verify each file on its own, not the files given together as one stream.
        #[arg(long)]
        separately: bool,
        /// Largest absolute difference allowed per feature value.
        #[arg(long, default_value_t = 1e-4)]
        tolerance: f32,
        /// Fresh features kept by frame digest, so that a frame whose bytes come again (a shift
        /// that sorts the same objects again) is embedded once; 0 embeds every frame.
        #[arg(long, default_value_t = urs_replay::cache::DEFAULT_FRAME_CACHE)]
        frame_cache: usize,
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

/// Writes the completion script of `shell` for the whole `urs` command line.
fn completions(shell: clap_complete::Shell, out: &mut dyn std::io::Write) {
    clap_complete::generate(shell, &mut Cli::command(), "urs", out);
}

#[derive(Debug, Subcommand)]
enum Bench {
    /// Session throughput and latency for 1, 2, 4, 8 workers (synthetic or real inference).
    Scale(urs::scale::ScaleArgs),
    /// Zenoh throughput of frame-sized messages between two processes (run one per host).
    Transport(urs::transport::TransportArgs),
    /// Manifest-to-decision latency of the sample's session through the multi-process cell (every
    /// node its own process), for 1 and 2 workers: p50/p99 and each stage's share.
    Session(urs::bench_session::SessionBenchArgs),
}

#[derive(Debug, Subcommand)]
enum Node {
    /// Runs one sorting session: takes its views, publishes the manifest, dispatches the
    /// frames to the workers and waits until the arm-bridge executed the decision.
    ///
    /// The views come from a folder of images (`--plan folder`, default: the bundled sample),
    /// one overhead capture segmented into its objects (`--plan overhead`), or a camera on the
    /// arm taken to every viewpoint (`--plan arm-mounted`). Cameras: image files always;
    /// GigE Vision and V4L2 when `urs` is built with `--features gige` / `--features v4l2`.
    /// Frames not acknowledged go to another worker; a restart after a crash settles the
    /// sessions the dead process left open (`--state-dir`). Exit status: 0 executed, 2 failed,
    /// 3 timed out, 1 could not run.
    CameraEdge {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        args: urs::args::camera::CameraArgs,
    },
    /// Embeds the frames dispatched to it with the CNN (ONNX Runtime; or a synthetic backend
    /// for benchmarks) and publishes one feature vector per view; a damaged frame is asked for
    /// again, then rejected.
    InferenceWorker {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        args: urs::args::worker::WorkerArgs,
    },
    /// Gathers each session's features and decides the bin of every object (single-view
    /// clustering or MVEC), serving the decision again to an arm-bridge that missed it.
    Consensus {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        args: urs::args::consensus::ConsensusArgs,
    },
    /// Executes decisions: plans every pick-and-place and runs it on the simulated arm or a
    /// Universal Robots controller (`--driver ur`), exactly once across restarts with
    /// `--journal`; holds an emergency stop until it is reset; takes an arm-mounted camera to
    /// camera-edge's viewpoints.
    ArmBridge {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        args: urs::args::arm::ArmArgs,
    },
    /// Records every urs message to MCAP until Ctrl-C (what `urs record` runs).
    Recorder {
        #[command(flatten)]
        bus: BusArgs,
        #[command(flatten)]
        args: urs::args::recorder::RecorderArgs,
    },
    /// A Zenoh router (what zenohd does) for a site: the other nodes connect to it.
    Router {
        #[command(flatten)]
        bus: BusArgs,
    },
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Demo(args) => {
            // The demo narrates on stdout; node logs only when something goes wrong.
            urs_bus::init_tracing_with("warn,zenoh::net::runtime::orchestrator=error");
            if args.sessions > 1 {
                let report = urs::demo_shift::run(&args, args.sessions).await?;
                if args.json {
                    println!("{}", serde_json::to_string(&report)?);
                }
                return Ok(());
            }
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
                    // Exit 0 only when the arm-bridge executed the session; 2 failed, 3 timed
                    // out (urs_camera_edge::exit_code); 1 when it could not run.
                    let report =
                        urs_camera_edge::serve(&bus.into_config(), &args.into_config()?).await?;
                    println!("{}", serde_json::to_string(&report)?);
                    // The sessions it settled are reported now: their records can go.
                    report.close_settled();
                    let code = urs_camera_edge::exit_code(&report);
                    if code != 0 {
                        eprintln!(
                            "camera-edge: session {} {}: {}",
                            report.session,
                            if code == urs_camera_edge::EXIT_TIMED_OUT {
                                "timed out"
                            } else {
                                "failed"
                            },
                            report.reason
                        );
                        std::process::exit(code);
                    }
                }
                Node::InferenceWorker { bus, args } => {
                    urs_inference_worker::serve(
                        &bus.into_config(),
                        args.into_config()?,
                        urs_bus::stop_on_signal(),
                    )
                    .await?
                }
                Node::Consensus { bus, args } => {
                    urs_consensus::serve(
                        &bus.into_config(),
                        args.into_config()?,
                        urs_bus::stop_on_signal(),
                    )
                    .await?
                }
                Node::ArmBridge { bus, args } => {
                    urs_arm_bridge::serve(
                        &bus.into_config(),
                        args.into_config()?,
                        urs_bus::stop_on_signal(),
                    )
                    .await?
                }
                Node::Recorder { bus, args } => {
                    let summary = urs_recorder::serve(
                        &bus.into_config(),
                        args.into_config()?,
                        urs_bus::stop_on_signal(),
                    )
                    .await?;
                    println!("{}", serde_json::to_string(&summary)?);
                }
                Node::Router { bus } => {
                    let bus = bus.into_config();
                    let bus = BusConfig {
                        mode: bus.mode.or(Some(urs_bus::Mode::Router)),
                        ..bus
                    };
                    let session = urs_bus::open(&bus).await?;
                    tracing::info!(listen = ?bus.listen, "router up");
                    urs_bus::stop_on_signal().wait().await;
                    tracing::info!("router stopping");
                    urs_bus::close_within(session, urs_bus::CLOSE_WITHIN)
                        .await
                        .map_err(|e| anyhow::anyhow!("closing the router: {e}"))?;
                    tracing::info!("router stopped");
                    // Not through the runtime's drop: it waits for every blocking task, and
                    // Zenoh's may still be busy with what a flood left (a router under 100 000
                    // messages per key kind once did not exit within 5 s of SIGINT).
                    std::process::exit(0);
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
            let summary =
                urs_recorder::serve(&bus.into_config(), config, urs_bus::stop_on_signal()).await?;
            println!("{}", serde_json::to_string(&summary)?);
        }
        Command::Watch { bus, args } => {
            urs_bus::init_tracing_with("warn");
            match urs::watch::run(&bus.into_config(), &args).await? {
                urs::watch::Ending::Complete | urs::watch::Ending::Stopped => {}
                urs::watch::Ending::Failed => std::process::exit(2),
                urs::watch::Ending::TimedOut => {
                    eprintln!("watch: timed out after {} s", args.timeout_s);
                    std::process::exit(3);
                }
            }
        }
        Command::Bins { bus, args } => {
            urs_bus::init_tracing_with("warn");
            urs::bins::run(&bus.into_config(), &args).await?;
        }
        Command::View { bus, args } => {
            urs_bus::init_tracing_with("warn");
            urs::view::run(&bus.into_config(), &args).await?;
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
            bench: Bench::Session(args),
        } => {
            urs_bus::init_tracing_with("warn,zenoh::net::runtime::orchestrator=error");
            let report = urs::bench_session::run(&args).await?;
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
        Command::Pki { command } => urs::pki::run(command)?,
        Command::Info { file, json } => {
            // Streamed: memory holds one chunk, whatever the file's size.
            let info = urs_replay::info_file(&file)?;
            if json {
                println!("{}", serde_json::to_string(&info)?);
            } else {
                urs_replay::info::print(&info);
            }
        }
        Command::Replay { file, bus, args } => {
            urs_bus::init_tracing();
            // Opened first, so that an unreadable file fails before the bus is joined.
            drop(urs_recording::Recording::stream(&file)?);
            let session = urs_bus::open(&bus.into_config()).await?;
            let report = urs_replay::replay_file(&session, &file, &args.into_options()).await?;
            println!("{}", serde_json::to_string(&report)?);
            session
                .close()
                .await
                .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
        }
        Command::Verify {
            files,
            allow_incomplete,
            separately,
            tolerance,
            frame_cache,
            json,
            model,
            model_dir,
            ort_lib,
        } => {
            urs_bus::init_tracing_with("warn");
            let opts = urs_replay::VerifyOptions {
                tolerance,
                frame_cache,
                ..urs_replay::VerifyOptions::default()
            };
            let verify = || -> anyhow::Result<urs_replay::Outcome> {
                // The embedding of each file; `None` when the file does not say (no worker
                // configuration, no features): it embeds with whatever its stream does.
                let config_of = |rec: &urs_replay::Scanned| -> anyhow::Result<_> {
                    if let Some(space) = &model {
                        let c =
                            urs_embed::EmbedConfig::from_feature_space(space).ok_or_else(|| {
                                anyhow::anyhow!("--model: unknown feature space {space:?}")
                            })?;
                        return Ok(Some(c));
                    }
                    let (config, used) = urs_replay::embedding_for(rec)?;
                    let says = used.recorded_by.is_some()
                        || urs_replay::recorded_feature_space(rec).is_some();
                    Ok(says.then_some(config))
                };
                let mut recs = Vec::new();
                for file in &files {
                    // The first of two streaming passes (the second verifies): memory holds
                    // a few numbers per session, whatever the file's size.
                    let rec = urs_replay::Scanned::file(file)?;
                    let config = config_of(&rec)?;
                    recs.push((rec, config));
                }
                if !separately {
                    recs.sort_by_key(|(r, _)| r.min_log_ns);
                }
                // The files of each stream, in log-time order, and the stream's embedding.
                type Stream = (Vec<urs_replay::Scanned>, Option<urs_embed::EmbedConfig>);
                let mut streams: Vec<Stream> = Vec::new();
                for (rec, config) in recs {
                    let why_not = match streams.last() {
                        _ if separately => Some(String::new()),
                        None => Some(String::new()),
                        Some((files, stream_config)) => {
                            let prev = files.last().map_or(&rec, |p| p);
                            match (stream_config, &config) {
                                (Some(a), Some(b)) if a != b => Some(format!(
                                    "{} embeds with another configuration than {}",
                                    rec.path.display(),
                                    prev.path.display()
                                )),
                                _ => urs_replay::joinable(prev, &rec),
                            }
                        }
                    };
                    match (why_not, streams.last_mut()) {
                        (None, Some((files, stream_config))) => {
                            if stream_config.is_none() {
                                *stream_config = config;
                            }
                            files.push(rec);
                        }
                        (why, _) => {
                            if let Some(why) = why.filter(|w| !w.is_empty()) {
                                eprintln!("verified apart from the file before it: {why}");
                            }
                            streams.push((vec![rec], config));
                        }
                    }
                }
                // One embedder per configuration, loaded again only when a stream needs another.
                let mut loaded: Option<(urs_embed::EmbedConfig, urs_embed::Embedder)> = None;
                let mut worst = urs_replay::Outcome::Identical;
                for (recs, config) in streams {
                    let config = match (config, recs.first()) {
                        (Some(c), _) => c,
                        (None, Some(first)) => urs_replay::embedding_for(first)?.0,
                        (None, None) => continue,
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
                    let verdict = urs_replay::verify_joined(&recs, embedder, &opts)?;
                    worst = worst.max(verdict.outcome());
                    if json {
                        println!("{}", verdict.to_json());
                    } else {
                        urs_replay::verify::print(&verdict);
                    }
                }
                Ok(worst)
            };
            match verify() {
                Ok(urs_replay::Outcome::Identical) => {}
                Ok(urs_replay::Outcome::Incomplete) if allow_incomplete => {
                    eprintln!("verification passed: nothing diverged, some sessions are incomplete (--allow-incomplete)");
                }
                Ok(urs_replay::Outcome::Incomplete) => {
                    eprintln!("verification incomplete: nothing diverged, but the recordings do not hold every session whole (exit 3; --allow-incomplete to accept)");
                    std::process::exit(3);
                }
                Ok(urs_replay::Outcome::Diverged) => {
                    eprintln!("verification failed: the replay diverged from the recording");
                    std::process::exit(1);
                }
                Err(e) => {
                    eprintln!("verification could not run: {e:#}");
                    std::process::exit(2);
                }
            }
        }
        Command::Completions { shell } => completions(shell, &mut std::io::stdout()),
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn completions_cover_the_subcommands() {
        for shell in [
            clap_complete::Shell::Bash,
            clap_complete::Shell::Zsh,
            clap_complete::Shell::Fish,
        ] {
            let mut out = Vec::new();
            completions(shell, &mut out);
            let script = String::from_utf8(out).unwrap_or_default();
            assert!(script.len() > 1000, "{shell}: {} bytes", script.len());
            for word in ["camera-edge", "inference-worker", "verify", "completions"] {
                assert!(script.contains(word), "{shell} completions lack {word}");
            }
        }
    }

    #[test]
    fn the_command_line_is_consistent() {
        Cli::command().debug_assert();
    }
}
