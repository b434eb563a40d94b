//! `urs view`: serves a cell live to Foxglove over its WebSocket protocol (the `foxglove`
//! crate's server): it joins the cell like `urs watch`, turns every message into its viewable
//! copies (`urs_recording::viewable`: the same topics and types a recording holds) and publishes
//! them. Open Foxglove, "Open connection", `ws://<host>:8765`.
//!
//! Every topic of the cell is advertised from the start (camera, scene, tf, log and one JSON topic
//! per message kind), so a panel can be set up before the first session.

use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use foxglove::{ChannelBuilder, Context, PartialMetadata, RawChannel, Schema, WebSocketServer};
use urs_bus::BusConfig;
use urs_recording::viewable::{all_schemas, json_topic_kind, view_topic, ViewSchema, Viewables};

/// Options of `urs view`.
#[derive(Debug, Clone, clap::Args)]
pub struct ViewArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// Address the WebSocket server listens on.
    #[arg(long, default_value = "0.0.0.0")]
    pub host: String,
    /// Port of the WebSocket server (0: any free port, printed on start).
    #[arg(long, default_value_t = 8765)]
    pub port: u16,
}

/// The stream word of a viewable schema's topic (`camera`, `scene`, ..., or the JSON kind).
fn stream_of(schema: ViewSchema) -> &'static str {
    match schema {
        ViewSchema::CompressedImage => "camera",
        ViewSchema::FrameTransform => "tf",
        ViewSchema::SceneUpdate => "scene",
        ViewSchema::Log => "log",
        ViewSchema::Json(kind) => json_topic_kind(kind),
    }
}

fn channel(ctx: &Arc<Context>, topic: &str, schema: ViewSchema) -> anyhow::Result<Arc<RawChannel>> {
    ChannelBuilder::new(topic)
        .context(ctx)
        .message_encoding(schema.message_encoding())
        .schema(Schema::new(
            schema.name().into_owned(),
            schema.encoding(),
            schema.data(),
        ))
        .build_raw()
        .map_err(|e| anyhow::anyhow!("view: channel {topic}: {e}"))
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// Runs `urs view` until Ctrl-C.
pub async fn run(bus: &BusConfig, args: &ViewArgs) -> anyhow::Result<()> {
    let ctx = Context::new();
    let server = WebSocketServer::new()
        .name(format!("urs view {}", args.cell))
        .bind(args.host.clone(), args.port)
        .context(&ctx)
        .start()
        .await
        .map_err(|e| {
            anyhow::anyhow!("view: WebSocket server on {}:{}: {e}", args.host, args.port)
        })?;
    let mut channels: BTreeMap<(String, ViewSchema), Arc<RawChannel>> = BTreeMap::new();
    for schema in all_schemas() {
        let topic = view_topic(&args.cell, stream_of(schema));
        let ch = channel(&ctx, &topic, schema)?;
        channels.insert((topic, schema), ch);
    }
    let session = urs_bus::open(bus).await?;
    let sub = session
        .declare_subscriber(format!("urs/{}/**", args.cell))
        .await
        .map_err(|e| anyhow::anyhow!("view subscribe: {e}"))?;
    let _presence = urs_bus::announce(&session, &args.cell, "observer", "view").await?;
    // The line tests and operators read: the port (useful with --port 0).
    println!(
        "urs view: cell {} on ws://{}:{} (Foxglove: Open connection)",
        args.cell,
        args.host,
        server.port()
    );
    let mut shutdown = urs_bus::stop_on_signal();
    let mut viewables = Viewables::new();
    loop {
        let sample = tokio::select! {
            _ = shutdown.wait() => break,
            s = sub.recv_async() => match s {
                Ok(s) => s,
                Err(e) => anyhow::bail!("view: {e}"),
            },
        };
        let bytes = sample.payload().to_bytes();
        let log_time = now_ns();
        for copy in viewables.copies_of_payload(sample.key_expr().as_str(), &bytes, log_time) {
            // A topic of another cell's name cannot come (the subscription is the cell's), but
            // a channel is made on first use all the same.
            let ch = match channels.get(&(copy.topic.clone(), copy.schema)) {
                Some(ch) => ch.clone(),
                None => {
                    let ch = channel(&ctx, &copy.topic, copy.schema)?;
                    channels.insert((copy.topic.clone(), copy.schema), ch.clone());
                    ch
                }
            };
            ch.log_with_meta(
                &copy.data,
                PartialMetadata {
                    log_time: Some(log_time),
                },
            );
        }
    }
    server.stop().wait().await;
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("view: closing the session: {e}"))?;
    Ok(())
}
