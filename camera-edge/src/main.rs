//! camera-edge as its own process: publishes one session from a folder of images.

use clap::Parser;
use urs_bus::BusConfig;
use urs_camera_edge::CameraArgs;

/// Publishes a sorting session (manifest and frames) and dispatches its frames to the workers.
#[derive(Debug, Parser)]
#[command(name = "urs-camera-edge", version)]
struct Cli {
    #[command(flatten)]
    bus: BusConfig,
    #[command(flatten)]
    camera: CameraArgs,
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    urs_bus::init_tracing();
    let cli = Cli::parse();
    if cli.camera.list_cameras {
        for camera in urs_camera_edge::camera::list_cameras() {
            println!("{camera}");
        }
        return Ok(());
    }
    let report = urs_camera_edge::serve(&cli.bus, &cli.camera).await?;
    println!("{}", serde_json::to_string(&report)?);
    Ok(())
}
