//! The configurations a recording holds (what each node published when it started) and which
//! of them `urs verify` re-runs with: the arm-bridge's [`ArmConfig`] for its arm's commands, the
//! inference workers' [`EmbedConfig`] for the features; the defaults where none was recorded.

use std::collections::BTreeMap;

use serde::Serialize;
use urs_arm::ArmConfig;
use urs_embed::{EmbedConfig, WorkerEmbedding};
use urs_protocol::NodeConfig;

use crate::scan::Source;
use crate::verify::VerifyError;

/// Role of the arm-bridge's published configuration.
pub(crate) const ARM_ROLE: &str = "arm-bridge";
/// Role of an inference worker's published configuration.
pub(crate) const WORKER_ROLE: &str = "inference-worker";

/// A configuration the replay ran with, and where it came from.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct ConfigUsed {
    /// The node whose recorded configuration it is (`arm-bridge/arm0`), or `None`: not in the
    /// recording, the defaults were used.
    pub recorded_by: Option<String>,
    /// The fields that differ from the defaults, `name=value`, by name.
    pub non_default: Vec<String>,
}

impl ConfigUsed {
    /// One line for a person: `recorded by arm-bridge/arm0 (tool_m=0.2)`, `not recorded: the
    /// defaults`.
    pub fn describe(&self) -> String {
        let fields = if self.non_default.is_empty() {
            String::new()
        } else {
            format!(" ({})", self.non_default.join(", "))
        };
        match &self.recorded_by {
            Some(node) if fields.is_empty() => format!("recorded by {node} (all defaults)"),
            Some(node) => format!("recorded by {node}{fields}"),
            None => format!("not recorded: the defaults{fields}"),
        }
    }
}

/// One arm-bridge configuration in a recording.
#[derive(Debug, Clone)]
pub(crate) struct RecordedArm {
    /// Log time of the configuration.
    at_ns: u64,
    /// The node that published it.
    node: String,
    config: ArmConfig,
}

/// The node configurations of a recording that verification re-runs with.
#[derive(Debug, Clone, Default)]
pub(crate) struct RecordedConfigs {
    /// Workers' embeddings, in recording order, one per (worker, embedding).
    pub(crate) workers: Vec<(String, WorkerEmbedding)>,
    /// Arm-bridge configurations by arm id, in recording order.
    pub(crate) arms: BTreeMap<String, Vec<RecordedArm>>,
}

#[cfg(test)]
pub(crate) fn recorded_configs<S: Source + ?Sized>(
    rec: &S,
) -> Result<RecordedConfigs, VerifyError> {
    configs_from(rec.scan().configs.iter())
}

/// The configurations of node configuration messages (with their log times), in recording
/// order.
pub(crate) fn configs_from<'a>(
    messages: impl Iterator<Item = &'a (u64, NodeConfig)>,
) -> Result<RecordedConfigs, VerifyError> {
    let mut out = RecordedConfigs::default();
    for (at_ns, c) in messages {
        let NodeConfig {
            role,
            id,
            config_json,
            ..
        } = c.clone();
        match role.as_str() {
            ARM_ROLE => {
                let config: ArmConfig = serde_json::from_str(&config_json).map_err(|source| {
                    VerifyError::ArmConfig {
                        id: id.clone(),
                        source,
                    }
                })?;
                let list = out.arms.entry(config.arm.clone()).or_default();
                // A configuration is published once and served to late recorders: the same one
                // may be recorded twice.
                if !list.iter().any(|a| a.node == id && a.config == config) {
                    list.push(RecordedArm {
                        at_ns: *at_ns,
                        node: id,
                        config,
                    });
                }
            }
            WORKER_ROLE => {
                let e = WorkerEmbedding::from_config_json(&config_json).map_err(|source| {
                    VerifyError::WorkerConfig {
                        id: id.clone(),
                        source,
                    }
                })?;
                if !out.workers.iter().any(|(w, x)| *w == id && *x == e) {
                    out.workers.push((id, e));
                }
            }
            _ => {}
        }
    }
    Ok(out)
}

/// The fields of `config` that differ from `default`, `name=value`; a list of poses as its length.
pub(crate) fn non_default<T: Serialize>(config: &T, default: &T) -> Vec<String> {
    let (Ok(serde_json::Value::Object(a)), Ok(serde_json::Value::Object(b))) =
        (serde_json::to_value(config), serde_json::to_value(default))
    else {
        return Vec::new();
    };
    let mut out: Vec<String> = a
        .iter()
        .filter(|(k, v)| b.get(*k) != Some(*v))
        .map(|(k, v)| match v {
            serde_json::Value::Array(items) => format!("{k}=[{} entries]", items.len()),
            serde_json::Value::String(s) => format!("{k}={s}"),
            v => format!("{k}={v}"),
        })
        .collect();
    out.sort();
    out
}

/// The configuration to re-plan arm `arm` with for a session whose first command was recorded
/// at `at_ns`: the last configuration the arm-bridge published before it (the first one for a
/// session without commands), or the defaults for a recording without any.
pub(crate) fn arm_config_for(
    configs: &RecordedConfigs,
    cell: &str,
    arm: &str,
    at_ns: Option<u64>,
) -> (ArmConfig, ConfigUsed) {
    let default = ArmConfig {
        cell: cell.to_string(),
        arm: arm.to_string(),
        ..ArmConfig::default()
    };
    let recorded = configs.arms.get(arm).and_then(|list| {
        at_ns
            .and_then(|t| list.iter().rev().find(|a| a.at_ns <= t))
            .or_else(|| list.first())
    });
    match recorded {
        Some(a) => (
            a.config.clone(),
            ConfigUsed {
                recorded_by: Some(format!("{ARM_ROLE}/{}", a.node)),
                non_default: non_default(&a.config, &default),
            },
        ),
        None => (default, ConfigUsed::default()),
    }
}

/// The embedding to verify a recording with, and where it came from: the configuration its
/// inference workers published (the first one), or, for a recording without one, the default
/// configuration in the feature space its features name (default model and recipe when it holds
/// no features). Load it with `Embedder::from_config`.
pub fn embedding_for<S: Source + ?Sized>(
    rec: &S,
) -> Result<(EmbedConfig, ConfigUsed), VerifyError> {
    let scan = rec.scan();
    let configs = configs_from(scan.configs.iter())?;
    if let Some((worker, e)) = configs.workers.first() {
        return Ok((
            e.embed.clone(),
            ConfigUsed {
                recorded_by: Some(format!("{WORKER_ROLE}/{worker}")),
                non_default: non_default(&e.embed, &EmbedConfig::default()),
            },
        ));
    }
    let config = match scan.feature_space() {
        Some(space) => EmbedConfig::from_feature_space(&space)
            .ok_or(VerifyError::UnknownFeatureSpace(space))?,
        None => EmbedConfig::default(),
    };
    let used = ConfigUsed {
        recorded_by: None,
        non_default: non_default(&config, &EmbedConfig::default()),
    };
    Ok((config, used))
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;
    use std::path::Path;

    use urs_protocol::{encode, Key, NodeConfig, Pose};
    use urs_recording::{McapSink, Recording};

    use super::*;
    use crate::verify::recorded_feature_space;

    fn node_config(role: &str, id: &str, json: String) -> (String, Vec<u8>) {
        let c = NodeConfig {
            cell: "c".into(),
            role: role.into(),
            id: id.into(),
            started_ns: 1,
            version: "0.1.0".into(),
            config_json: json,
        };
        let key = Key::NodeConfig {
            cell: "c".into(),
            role: role.into(),
            id: id.into(),
        };
        (key.to_string(), encode(&c).unwrap())
    }

    fn recording_of(dir: &Path, messages: &[(u64, (String, Vec<u8>))]) -> Recording {
        // A new file per call: the sink refuses to overwrite one.
        let n = std::fs::read_dir(dir).map(|d| d.count()).unwrap_or(0);
        let path = dir.join(format!("r{n}.mcap"));
        let mut sink = McapSink::create(&path, BTreeMap::new()).unwrap();
        for (t, (key, bytes)) in messages {
            sink.write(key, bytes, *t, *t).unwrap();
        }
        sink.finish().unwrap();
        Recording::open(&path).unwrap()
    }

    fn arm(tool_m: f64) -> ArmConfig {
        ArmConfig {
            cell: "c".into(),
            arm: "arm0".into(),
            tool_m,
            bins: Some(vec![Pose::default(); 3]),
            ..ArmConfig::default()
        }
    }

    #[test]
    fn recorded_configurations_are_what_the_replay_runs() {
        let dir = tempfile::tempdir().unwrap();
        let worker = serde_json::json!({
            "cell": "c", "id": "w0", "batch": 4, "backend": "onnx",
            "embed": {"model": "efficientnet_lite0", "flip": true, "sqrt": true, "l2": true, "threads": 2},
            "model_id": "efficientnet_lite0+flip+sqrt+l2", "model_sha256": "ab",
        });
        let a1 = node_config(ARM_ROLE, "arm0", serde_json::to_string(&arm(0.2)).unwrap());
        let a2 = node_config(ARM_ROLE, "arm0", serde_json::to_string(&arm(0.3)).unwrap());
        let w = node_config(WORKER_ROLE, "w0", worker.to_string());
        let rec = recording_of(
            dir.path(),
            // The first arm configuration twice: published, then served to the recorder.
            &[
                (10, a1.clone()),
                (11, w.clone()),
                (12, a1),
                (50, a2),
                (51, w),
            ],
        );
        let configs = recorded_configs(&rec).unwrap();
        assert_eq!(configs.workers.len(), 1);
        assert_eq!(configs.arms["arm0"].len(), 2);

        let (embed, used) = embedding_for(&rec).unwrap();
        assert_eq!(embed.model, "efficientnet_lite0");
        assert_eq!(embed.threads, 2);
        assert_eq!(used.recorded_by.as_deref(), Some("inference-worker/w0"));
        assert_eq!(used.non_default, ["model=efficientnet_lite0", "threads=2"]);

        // The configuration in force when the session reached the arm.
        let (c, used) = arm_config_for(&configs, "c", "arm0", Some(30));
        assert_eq!(c.tool_m, 0.2);
        assert_eq!(used.recorded_by.as_deref(), Some("arm-bridge/arm0"));
        assert_eq!(used.non_default, ["bins=[3 entries]", "tool_m=0.2"]);
        assert_eq!(
            used.describe(),
            "recorded by arm-bridge/arm0 (bins=[3 entries], tool_m=0.2)"
        );
        assert_eq!(
            arm_config_for(&configs, "c", "arm0", Some(60)).0.tool_m,
            0.3
        );
        assert_eq!(arm_config_for(&configs, "c", "arm0", None).0.tool_m, 0.2);
        // Another arm of the cell published nothing: the defaults, for that arm.
        let (c, used) = arm_config_for(&configs, "c", "arm1", Some(30));
        assert_eq!(
            (c.cell.as_str(), c.arm.as_str(), c.tool_m),
            ("c", "arm1", 0.15)
        );
        assert_eq!(used, ConfigUsed::default());
        assert_eq!(used.describe(), "not recorded: the defaults");
    }

    #[test]
    fn a_broken_recorded_configuration_stops_the_verification() {
        let dir = tempfile::tempdir().unwrap();
        let bad = node_config(ARM_ROLE, "arm0", r#"{"tool_m": "long"}"#.into());
        let rec = recording_of(dir.path(), &[(1, bad)]);
        assert!(matches!(
            recorded_configs(&rec),
            Err(VerifyError::ArmConfig { .. })
        ));
        let bad = node_config(WORKER_ROLE, "w", "{}".into());
        let rec = recording_of(dir.path(), &[(1, bad)]);
        assert!(matches!(
            embedding_for(&rec),
            Err(VerifyError::WorkerConfig { .. })
        ));
    }

    #[test]
    fn a_recording_without_configurations_embeds_in_the_space_of_its_features() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../recordings/single-view.mcap");
        let rec = Recording::open(&path).unwrap();
        let (embed, used) = embedding_for(&rec).unwrap();
        assert_eq!(embed.feature_space(), recorded_feature_space(&rec).unwrap());
        assert_eq!(used.recorded_by, None);
        assert!(recorded_configs(&rec).unwrap().arms.is_empty());
    }
}
