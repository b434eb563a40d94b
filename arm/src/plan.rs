//! From a decision to arm commands: which object goes to which bin, in which order, and the joint
//! targets the bridge sends for each. Pure: the bridge executes these and `urs verify` re-plans a
//! recording with them.

use urs_protocol::{ArmCommand, Decision, Pose, SessionManifest};

use crate::config::{ArmConfig, ConfigError};
use crate::kinematics::Joints;
use crate::motion::Planner;

/// Why a decision cannot be planned.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// The decision assigns more or fewer objects than the manifest lists.
    #[error("decision assigns {assigned} objects, the manifest lists {listed}")]
    Count {
        /// Objects the decision assigns.
        assigned: usize,
        /// Objects the manifest lists.
        listed: usize,
    },
    /// The decision names an object the manifest does not list.
    #[error("decision names object {object} which is not in the manifest")]
    UnknownObject {
        /// The object id.
        object: u32,
    },
    /// An object goes to a bin the cell does not have.
    #[error("object {object} goes to bin {bin} but the cell has {bins} bins")]
    NoSuchBin {
        /// The object id.
        object: u32,
        /// The bin it is assigned to.
        bin: u32,
        /// Bins the cell has.
        bins: usize,
    },
    /// The decision sorts into another number of bins than its manifest asks for.
    #[error("decision sorts into {decided} bins, the manifest asks for {asked}")]
    Bins {
        /// Bins of the decision.
        decided: u32,
        /// Bins of the manifest.
        asked: u32,
    },
    /// The decision is for another session or cell than the manifest.
    #[error("decision for session {decision}, manifest of session {manifest}")]
    Session {
        /// Session (and cell) of the decision.
        decision: String,
        /// Session (and cell) of the manifest.
        manifest: String,
    },
    /// The configuration cannot plan (limits, bins).
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// Checks that a decision fits its manifest before anything is computed from its numbers: the
/// same session and cell, the manifest's number of bins, one assignment per listed object. The
/// bridge calls it before it allocates per-bin state ([`ArmConfig::bin_poses`]); [`plan`] calls
/// it too.
pub fn check_fits(decision: &Decision, manifest: &SessionManifest) -> Result<(), PlanError> {
    if decision.session != manifest.session || decision.cell != manifest.cell {
        return Err(PlanError::Session {
            decision: format!("{}/{}", decision.cell, decision.session),
            manifest: format!("{}/{}", manifest.cell, manifest.session),
        });
    }
    if decision.bins != manifest.bins {
        return Err(PlanError::Bins {
            decided: decision.bins,
            asked: manifest.bins,
        });
    }
    if decision.assignments.len() != manifest.objects.len() {
        return Err(PlanError::Count {
            assigned: decision.assignments.len(),
            listed: manifest.objects.len(),
        });
    }
    Ok(())
}

/// Plans the commands of a decision, ordered by object id (without joint targets: those depend on
/// where the arm is). Refuses a decision that names an object the manifest does not list or leaves
/// one out, or that does not [fit](check_fits) it.
pub fn plan(
    decision: &Decision,
    manifest: &SessionManifest,
    arm: &str,
    bins: &[Pose],
) -> Result<Vec<ArmCommand>, PlanError> {
    check_fits(decision, manifest)?;
    let mut assignments = decision.assignments.clone();
    assignments.sort_by_key(|a| a.object);
    assignments
        .iter()
        .enumerate()
        .map(|(seq, a)| {
            let object = manifest
                .object(a.object)
                .ok_or(PlanError::UnknownObject { object: a.object })?;
            let place = *bins.get(a.bin as usize).ok_or(PlanError::NoSuchBin {
                object: a.object,
                bin: a.bin,
                bins: bins.len(),
            })?;
            Ok(ArmCommand {
                session: decision.session.clone(),
                arm: arm.to_string(),
                seq: seq as u32,
                object: a.object,
                bin: a.bin,
                pick: object.pose,
                place,
                joints: Vec::new(),
                motion_ms: 0,
            })
        })
        .collect()
}

/// The commands the bridge sends for `decision` on an arm that starts at `start` and is not
/// interrupted: each planned from where the previous one ended, with its joint targets and
/// duration; a command the planner refuses is left out (the bridge reports it and sends nothing).
/// Returns the commands and the joints the arm ends at. `urs verify` checks recordings with it
/// (or with [`expected_commands_for`], from a recorded configuration).
pub fn expected_commands(
    planner: &Planner,
    decision: &Decision,
    manifest: &SessionManifest,
    arm: &str,
    bins: &[Pose],
    start: Joints,
) -> Result<(Vec<ArmCommand>, Joints), PlanError> {
    let mut current = start;
    let mut sent = Vec::new();
    for cmd in plan(decision, manifest, arm, bins)? {
        if let Ok(motion) = planner.plan(&cmd.pick, &cmd.place, &current) {
            current = motion.final_joints().unwrap_or(current);
            sent.push(ArmCommand {
                joints: motion.joint_targets(),
                motion_ms: motion.duration_ms(),
                ..cmd
            });
        }
    }
    Ok((sent, current))
}

/// [`expected_commands`] with the planner and bins of a configuration (the one an arm-bridge
/// published), for arm `config.arm`; `start` defaults to the planner's home.
pub fn expected_commands_for(
    config: &ArmConfig,
    decision: &Decision,
    manifest: &SessionManifest,
    start: Option<Joints>,
) -> Result<(Vec<ArmCommand>, Joints), PlanError> {
    check_fits(decision, manifest)?;
    let planner = config.planner()?;
    let bins = config.bin_poses(decision.bins)?;
    let start = start.unwrap_or_else(|| planner.home());
    expected_commands(&planner, decision, manifest, &config.arm, &bins, start)
}

#[cfg(test)]
mod tests {
    use super::*;
    use urs_protocol::{Assignment, ClusteringSpec, Method, ObjectSpec};

    fn manifest(bins: u32) -> SessionManifest {
        SessionManifest {
            session: "s".into(),
            cell: "c".into(),
            created_ns: 1,
            source: "test".into(),
            bins,
            seed: 1,
            clustering: ClusteringSpec::default(),
            objects: (0..3)
                .map(|id| ObjectSpec {
                    id,
                    views: 1,
                    pose: Pose::default(),
                    label: None,
                })
                .collect(),
            feature_space: None,
        }
    }

    fn decision(bins: u32) -> Decision {
        Decision {
            memory: None,
            session: "s".into(),
            cell: "c".into(),
            method: Method::SingleView,
            clustering: ClusteringSpec::default(),
            bins,
            seed: 1,
            model_sha256: "m".into(),
            features_used: 3,
            assignments: (0..3)
                .map(|object| Assignment {
                    object,
                    bin: object % bins,
                    confidence: 1.0,
                })
                .collect(),
        }
    }

    #[test]
    fn a_decision_must_sort_into_the_manifests_bins() {
        assert!(check_fits(&decision(2), &manifest(2)).is_ok());
        assert!(matches!(
            check_fits(&decision(3), &manifest(2)),
            Err(PlanError::Bins {
                decided: 3,
                asked: 2
            })
        ));
        let mut other = decision(2);
        other.session = "t".into();
        assert!(matches!(
            check_fits(&other, &manifest(2)),
            Err(PlanError::Session { .. })
        ));
        let bins = vec![Pose::default(); 8];
        assert!(matches!(
            plan(&decision(3), &manifest(2), "a", &bins),
            Err(PlanError::Bins { .. })
        ));
    }
}
