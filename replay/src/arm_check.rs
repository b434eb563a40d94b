//! The arm half of `urs verify`: every recorded arm command against the plan from the joints the
//! arm really started it at, as the recording shows them.
//!
//! The arm-bridge plans each command from where the arm is (`read_joints()`), not from where the
//! previous plan ended: after a halt, a failure or a restart the two differ, and a recording file
//! may start in the middle of a shift. So each command is re-planned from its own start joints:
//! - the joints of its `started` status (the bridge reports them right after sending the command,
//!   before any motion: exactly what it planned from);
//! - when that status was not recorded (lost while the router or the recorder was down), the first
//!   of these that reproduces the command bit for bit: the end of the arm's previous recorded
//!   command, the joints of its latest recorded status, home.
//!
//! A command recorded twice (same session and seq) is a re-send: legitimate when the recording
//! shows why between the two (a `failed` or `emergency_stop` status of the arm, or a restarted
//! arm-bridge: a configuration with a new start time), and counted as re-planned; a divergence
//! when the first send was reported done (a double pick); incomplete when the recording shows
//! neither (the interruption's messages lost). Each send is compared with its own plan. Commands the recording lacks (and a missing `session_complete`) make the session
//! incomplete, not diverged.

use std::collections::{BTreeMap, BTreeSet};

use urs_arm::{Joints, Planner};
use urs_protocol::{encode, ArmCommand, ArmState, ArmStatus, Inbound, Key};

use crate::configs::ARM_ROLE;

/// One arm event, in recording order.
#[derive(Debug, Clone)]
pub(crate) enum Event {
    /// A command the bridge sent.
    Command(ArmCommand),
    /// A status it reported.
    Status(ArmStatus),
    /// The bridge published its configuration: a bridge that started at `started_ns`.
    Bridge {
        /// When that bridge started (its own clock).
        started_ns: u64,
    },
}

/// Every arm's events, in recording order.
#[derive(Debug, Clone, Default)]
pub(crate) struct Timeline {
    /// By arm id.
    pub(crate) arms: BTreeMap<String, Vec<Event>>,
}

impl Timeline {
    /// Adds a message, if it is an arm event (decoded through `decode_keyed`, as everything
    /// else).
    pub(crate) fn push(&mut self, key: &Key, message: &Inbound) {
        match (key, message) {
            (Key::ArmCommand { arm, .. }, Inbound::ArmCommand(c)) => {
                self.arms
                    .entry(arm.clone())
                    .or_default()
                    .push(Event::Command(c.clone()));
            }
            (Key::ArmStatus { arm, .. }, Inbound::ArmStatus(s)) => {
                self.arms
                    .entry(arm.clone())
                    .or_default()
                    .push(Event::Status(s.clone()));
            }
            (_, Inbound::NodeConfig(c)) if c.role == ARM_ROLE => {
                self.arms
                    .entry(c.id.clone())
                    .or_default()
                    .push(Event::Bridge {
                        started_ns: c.started_ns,
                    });
            }
            _ => {}
        }
    }

    /// Forgets the events no session still to be checked can need, keeping the memory of a long
    /// recording bounded: of each arm's events before the first one of a session for which
    /// `open` holds, only the bridge starts, the last command and the last status are kept
    /// (what [`check_session`] looks back at: the joints a command may have started from, the
    /// bridges known before a re-send), in order. A session not yet begun has all its events
    /// after the cut.
    pub(crate) fn trim(&mut self, open: impl Fn(&str) -> bool) {
        for events in self.arms.values_mut() {
            let cut = events
                .iter()
                .position(|e| match e {
                    Event::Command(c) => open(&c.session),
                    Event::Status(s) => open(&s.session),
                    Event::Bridge { .. } => false,
                })
                .unwrap_or(events.len());
            let last_command = events[..cut]
                .iter()
                .rposition(|e| matches!(e, Event::Command(_)));
            let last_status = events[..cut]
                .iter()
                .rposition(|e| matches!(e, Event::Status(_)));
            let kept_before = events[..cut]
                .iter()
                .enumerate()
                .filter(|(i, e)| {
                    matches!(e, Event::Bridge { .. })
                        || Some(*i) == last_command
                        || Some(*i) == last_status
                })
                .count();
            if kept_before == cut {
                continue;
            }
            let rest = events.split_off(cut);
            let mut kept: Vec<Event> = std::mem::take(events)
                .into_iter()
                .enumerate()
                .filter(|(i, e)| {
                    matches!(e, Event::Bridge { .. })
                        || Some(*i) == last_command
                        || Some(*i) == last_status
                })
                .map(|(_, e)| e)
                .collect();
            kept.extend(rest);
            *events = kept;
        }
    }

    /// Events held, over every arm.
    #[cfg(test)]
    pub(crate) fn len(&self) -> usize {
        self.arms.values().map(Vec::len).sum()
    }
}

/// What the arm check of one session found.
#[derive(Debug, Clone, Default)]
pub(crate) struct ArmCheck {
    /// Recorded commands compared with their plan.
    pub(crate) compared: usize,
    /// Commands sent again after an interruption, each compared with its own plan.
    pub(crate) replanned: usize,
    /// Divergences.
    pub(crate) divergences: Vec<String>,
    /// What the recording lacks.
    pub(crate) incomplete: Vec<String>,
    /// Remarks.
    pub(crate) notes: Vec<String>,
}

/// Where a command's start joints came from.
#[derive(Debug, Clone, Copy, PartialEq)]
enum StartFrom {
    Started,
    PreviousCommand,
    LastStatus,
    Home,
}

impl StartFrom {
    fn describe(self) -> &'static str {
        match self {
            Self::Started => "its started status",
            Self::PreviousCommand => "the end of the previous command",
            Self::LastStatus => "the arm's last status",
            Self::Home => "home",
        }
    }
}

fn same_bytes(a: &ArmCommand, b: &ArmCommand) -> bool {
    matches!((encode(a), encode(b)), (Ok(x), Ok(y)) if x == y)
}

/// The candidate start joints of the command at `i`: its own `started` status alone when it was
/// recorded, else the fallbacks, in order.
fn start_candidates(
    events: &[Event],
    i: usize,
    cmd: &ArmCommand,
    home: Joints,
) -> Vec<(StartFrom, Joints)> {
    for e in &events[i + 1..] {
        match e {
            Event::Command(_) => break,
            Event::Status(s)
                if s.state == ArmState::Started && s.session == cmd.session && s.seq == cmd.seq =>
            {
                return vec![(StartFrom::Started, s.joints)];
            }
            _ => {}
        }
    }
    let mut out = Vec::new();
    let before = &events[..i];
    if let Some(end) = before.iter().rev().find_map(|e| match e {
        Event::Command(c) => Some(c.joints.last().copied()),
        _ => None,
    }) {
        out.extend(end.map(|q| (StartFrom::PreviousCommand, q)));
    }
    if let Some(q) = before.iter().rev().find_map(|e| match e {
        Event::Status(s) => Some(s.joints),
        _ => None,
    }) {
        out.push((StartFrom::LastStatus, q));
    }
    out.push((StartFrom::Home, home));
    out
}

/// Whether the events between two sends of one command show why it was sent again.
fn interrupted(events: &[Event], first: usize, again: usize) -> Option<&'static str> {
    let known: BTreeSet<u64> = events[..first]
        .iter()
        .filter_map(|e| match e {
            Event::Bridge { started_ns } => Some(*started_ns),
            _ => None,
        })
        .collect();
    events[first + 1..again].iter().find_map(|e| match e {
        Event::Status(s) if s.state == ArmState::Failed => Some("a failed status"),
        Event::Status(s) if s.state == ArmState::EmergencyStop => Some("an emergency stop"),
        Event::Bridge { started_ns } if !known.contains(started_ns) => {
            Some("a restarted arm-bridge")
        }
        _ => None,
    })
}

/// Checks the recorded commands of session `sid` on one arm's `events`.
///
/// `expected`: the session's commands as planned from the decision (`urs_arm::plan`: which
/// object, which bin, without joints), when the recording holds the manifest and a decision;
/// without it each command is re-planned from its own recorded pick and place. `failed`: the
/// recording holds an arm-bridge error for the session (missing commands are then its failure,
/// not a gap in the recording).
pub(crate) fn check_session(
    events: &[Event],
    sid: &str,
    planner: &Planner,
    expected: Option<&[ArmCommand]>,
    failed: bool,
) -> ArmCheck {
    let mut out = ArmCheck::default();
    let home = planner.home();
    let by_seq: BTreeMap<u32, &ArmCommand> = expected
        .unwrap_or_default()
        .iter()
        .map(|c| (c.seq, c))
        .collect();
    let mut sent: BTreeMap<u32, usize> = BTreeMap::new();
    let mut rejected: BTreeMap<u32, Joints> = BTreeMap::new();
    let mut bin_full: std::collections::BTreeSet<u32> = std::collections::BTreeSet::new();
    let mut complete = false;
    let mut inferred = 0usize;
    for (i, e) in events.iter().enumerate() {
        let cmd = match e {
            Event::Command(c) if c.session == sid => c,
            Event::Status(s) if s.session == sid => {
                match s.state {
                    ArmState::SessionComplete => complete = true,
                    ArmState::Rejected => {
                        // A pick refused as its bin was full: the arm-bridge's count (its
                        // journal, across sessions), not something the replay re-computes.
                        if s.bin_full() {
                            bin_full.insert(s.seq);
                        }
                        rejected.entry(s.seq).or_insert(s.joints);
                    }
                    _ => {}
                }
                continue;
            }
            _ => continue,
        };
        out.compared += 1;
        if let Some(first) = sent.insert(cmd.seq, i) {
            let done_before = events[first + 1..i].iter().any(|e| {
                matches!(e, Event::Status(s) if s.state == ArmState::Done && s.session == sid && s.seq == cmd.seq)
            });
            match interrupted(events, first, i) {
                // The bridge journals a command done before it reports it: sent after that, it
                // is picked twice.
                _ if done_before => out.divergences.push(format!(
                    "arm command {}: sent again after it was reported done (a double pick)",
                    cmd.seq
                )),
                Some(_) => out.replanned += 1,
                // Re-sent, but what interrupted the first send was not recorded (lost with the
                // router or the recorder down): its plan is still checked below.
                None => out.incomplete.push(format!(
                    "arm command {} sent again with no interruption recorded in between (no failed or emergency_stop status, no arm-bridge restart)",
                    cmd.seq
                )),
            }
        }
        // What the command should be, but for its joints: from the decision, or as recorded.
        let template = match (expected, by_seq.get(&cmd.seq)) {
            (Some(_), Some(p)) => (*p).clone(),
            (Some(_), None) => {
                out.divergences.push(format!(
                    "arm command {}: recorded (object {}), but the replayed plan has no command {}",
                    cmd.seq, cmd.object, cmd.seq
                ));
                continue;
            }
            (None, _) => ArmCommand {
                joints: Vec::new(),
                motion_ms: 0,
                ..cmd.clone()
            },
        };
        let candidates = start_candidates(events, i, cmd, home);
        let mut first_try: Option<Result<ArmCommand, String>> = None;
        let mut matched = None;
        for (from, start) in &candidates {
            let fresh = planner
                .plan(&template.pick, &template.place, start)
                .map(|m| ArmCommand {
                    joints: m.joint_targets(),
                    motion_ms: m.duration_ms(),
                    ..template.clone()
                })
                .map_err(|e| e.to_string());
            if matches!(&fresh, Ok(f) if same_bytes(cmd, f)) {
                matched = Some(*from);
                break;
            }
            first_try.get_or_insert(fresh);
        }
        match matched {
            Some(StartFrom::Started) => {}
            Some(_) => inferred += 1,
            None => {
                let from = candidates.first().map_or("home", |(f, _)| f.describe());
                let what = match first_try {
                    Some(Ok(b))
                        if b.object == cmd.object && b.bin == cmd.bin && b.place == cmd.place =>
                    {
                        format!(
                            "recorded joints/motion differ from the plan from {from}: {}",
                            differences(cmd, &b)
                        )
                    }
                    Some(Ok(b)) => format!(
                        "recorded object {} -> bin {} at {:?}, replayed object {} -> bin {} at {:?}",
                        cmd.object, cmd.bin, cmd.place, b.object, b.bin, b.place
                    ),
                    Some(Err(e)) => format!("the replay refuses it from {from}: {e}"),
                    None => "no plan".into(),
                };
                out.divergences
                    .push(format!("arm command {}: {what}", cmd.seq));
            }
        }
    }
    if inferred > 0 {
        out.notes.push(format!(
            "{inferred} arm commands without a recorded started status: start joints taken from the previous command, the last status or home"
        ));
    }
    // A command refused before motion is reported, not sent: the replay must refuse it too.
    if !bin_full.is_empty() {
        out.notes.push(format!(
            "{} picks rejected as their bin was full (seq {}): the arm-bridge's count, not re-computed",
            bin_full.len(),
            list(&bin_full.iter().copied().collect::<Vec<_>>())
        ));
    }
    for (seq, joints) in &rejected {
        if sent.contains_key(seq) || bin_full.contains(seq) {
            continue;
        }
        if let Some(p) = by_seq.get(seq) {
            if planner.plan(&p.pick, &p.place, joints).is_ok() {
                out.divergences.push(format!(
                    "arm command {seq}: rejected in the recording, planned by the replay from the joints it reports"
                ));
            }
        }
    }
    if let Some(expected) = expected {
        let missing: Vec<u32> = expected
            .iter()
            .map(|c| c.seq)
            .filter(|s| !sent.contains_key(s) && !rejected.contains_key(s))
            .collect();
        let accounted = expected.len() - missing.len();
        if failed && !complete {
            if !missing.is_empty() {
                out.notes.push(format!(
                    "the arm did not finish the session in the recording: {accounted} of {} commands sent or rejected",
                    expected.len()
                ));
            }
        } else if !missing.is_empty() || !complete {
            let mut what = format!("{accounted} of {} commands recorded", expected.len());
            if !missing.is_empty() {
                what.push_str(&format!(" (missing seq {})", list(&missing)));
            }
            if !complete {
                what.push_str(", no session_complete");
            }
            out.incomplete.push(what);
        }
    } else if !sent.is_empty() && !complete && !failed {
        out.incomplete.push("no session_complete".into());
    }
    out
}

/// What differs between a recorded command and its plan (same object, bin and place).
fn differences(recorded: &ArmCommand, fresh: &ArmCommand) -> String {
    let mut out = Vec::new();
    if recorded.pick != fresh.pick {
        out.push(format!(
            "pick {:?}, replayed {:?}",
            recorded.pick, fresh.pick
        ));
    }
    if recorded.motion_ms != fresh.motion_ms {
        out.push(format!(
            "motion {} ms, replayed {} ms",
            recorded.motion_ms, fresh.motion_ms
        ));
    }
    if recorded.joints.len() != fresh.joints.len() {
        out.push(format!(
            "{} joint targets, replayed {}",
            recorded.joints.len(),
            fresh.joints.len()
        ));
    }
    for (i, (a, b)) in recorded.joints.iter().zip(&fresh.joints).enumerate() {
        if a != b {
            let d = a
                .iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f64, f64::max);
            out.push(format!("joint target {i} off by up to {d:e} rad"));
        }
    }
    if out.is_empty() {
        out.push(format!(
            "a field not listed here (session {:?}/{:?}, arm {:?}/{:?})",
            recorded.session, fresh.session, recorded.arm, fresh.arm
        ));
    }
    out.join(", ")
}

/// `1, 2, 5`, at most 10 items.
fn list(seqs: &[u32]) -> String {
    let mut s: Vec<String> = seqs.iter().take(10).map(u32::to_string).collect();
    if seqs.len() > 10 {
        s.push(format!("... {} in all", seqs.len()));
    }
    s.join(", ")
}

#[cfg(test)]
mod tests {
    use urs_protocol::Pose;

    use super::*;

    fn pose(x: f64, y: f64, z: f64) -> Pose {
        Pose {
            x_m: x,
            y_m: y,
            z_m: z,
            yaw_rad: 0.0,
        }
    }

    /// Three commands of session `s`, without joints (as `urs_arm::plan` gives them).
    fn templates() -> Vec<ArmCommand> {
        (0..3u32)
            .map(|seq| ArmCommand {
                session: "s".into(),
                arm: "arm0".into(),
                seq,
                object: seq,
                bin: seq,
                pick: pose(0.40 + 0.03 * f64::from(seq), -0.2, 0.0),
                place: pose(0.3, 0.40 + 0.02 * f64::from(seq), 0.1),
                joints: Vec::new(),
                motion_ms: 0,
            })
            .collect()
    }

    fn status(cmd: &ArmCommand, state: ArmState, joints: Joints) -> Event {
        Event::Status(ArmStatus {
            session: cmd.session.clone(),
            arm: cmd.arm.clone(),
            seq: cmd.seq,
            object: cmd.object,
            state,
            sim_time_ms: 0,
            detail: String::new(),
            joints,
        })
    }

    /// What a bridge sends for `template` with the arm at `at`: the command and its started status.
    fn send(p: &Planner, template: &ArmCommand, at: Joints, events: &mut Vec<Event>) -> ArmCommand {
        let m = p.plan(&template.pick, &template.place, &at).unwrap();
        let cmd = ArmCommand {
            joints: m.joint_targets(),
            motion_ms: m.duration_ms(),
            ..template.clone()
        };
        events.push(Event::Command(cmd.clone()));
        events.push(status(&cmd, ArmState::Started, at));
        cmd
    }

    fn end(cmd: &ArmCommand) -> Joints {
        *cmd.joints.last().unwrap()
    }

    /// A whole session from `start`: every command executed, then session_complete.
    fn session_from(p: &Planner, start: Joints) -> Vec<Event> {
        let mut events = Vec::new();
        let mut at = start;
        let t = templates();
        for tpl in &t {
            let c = send(p, tpl, at, &mut events);
            at = end(&c);
            events.push(status(&c, ArmState::Done, at));
        }
        events.push(status(&t[2], ArmState::SessionComplete, at));
        events
    }

    /// Joints away from home: where the arm ends a pick elsewhere.
    fn away(p: &Planner) -> Joints {
        let m = p
            .plan(&pose(0.5, 0.1, 0.0), &pose(0.25, -0.4, 0.1), &p.home())
            .unwrap();
        m.final_joints().unwrap()
    }

    #[test]
    fn trimming_the_timeline_keeps_what_a_later_session_is_checked_with() {
        let p = Planner::default();
        let renamed = |events: Vec<Event>, sid: &str| -> Vec<Event> {
            events
                .into_iter()
                .map(|e| match e {
                    Event::Command(c) => Event::Command(ArmCommand {
                        session: sid.into(),
                        ..c
                    }),
                    Event::Status(s) => Event::Status(ArmStatus {
                        session: sid.into(),
                        ..s
                    }),
                    e => e,
                })
                .collect()
        };
        // Session a, a bridge start, then session s without its started statuses: its first
        // command starts where a ended (the previous command's end, a's last status).
        let mut timeline = Timeline::default();
        let first = renamed(session_from(&p, away(&p)), "a");
        let a_end = first.iter().rev().find_map(|e| match e {
            Event::Status(s) => Some(s.joints),
            _ => None,
        });
        let mut events = first;
        events.push(Event::Bridge { started_ns: 7 });
        events.extend(
            session_from(&p, a_end.unwrap())
                .into_iter()
                .filter(|e| !matches!(e, Event::Status(s) if s.state == ArmState::Started)),
        );
        timeline.arms.insert("arm0".into(), events.clone());
        let whole = check_session(&events, "s", &p, Some(&templates()), false);
        assert!(whole.divergences.is_empty(), "{:?}", whole.divergences);
        let before = timeline.len();
        timeline.trim(|sid| sid == "s");
        let trimmed = &timeline.arms["arm0"];
        // a's 10 events become its last command and last status; the bridge start stays.
        assert_eq!(before - timeline.len(), 8);
        let c = check_session(trimmed, "s", &p, Some(&templates()), false);
        assert_eq!(
            (
                c.compared,
                c.replanned,
                &c.divergences,
                &c.incomplete,
                &c.notes
            ),
            (
                whole.compared,
                whole.replanned,
                &whole.divergences,
                &whole.incomplete,
                &whole.notes
            )
        );
        // Nothing open: only what a later session could look back at is left.
        timeline.trim(|_| false);
        assert_eq!(timeline.len(), 3);
    }

    #[test]
    fn a_session_that_starts_away_from_home_matches_its_plans() {
        let p = Planner::default();
        let events = session_from(&p, away(&p));
        let c = check_session(&events, "s", &p, Some(&templates()), false);
        assert!(c.divergences.is_empty(), "{:?}", c.divergences);
        assert!(c.incomplete.is_empty(), "{:?}", c.incomplete);
        assert_eq!((c.compared, c.replanned), (3, 0));
        assert!(c.notes.is_empty(), "{:?}", c.notes);
        // Without the started statuses (lost), the first command's start is nowhere in this
        // recording: it diverges from home, the others follow from the previous command's end.
        let lossy: Vec<Event> = events
            .iter()
            .filter(|e| !matches!(e, Event::Status(s) if s.state == ArmState::Started))
            .cloned()
            .collect();
        let c = check_session(&lossy, "s", &p, Some(&templates()), false);
        assert_eq!(c.divergences.len(), 1, "{:?}", c.divergences);
        assert!(
            c.divergences[0].starts_with("arm command 0: recorded joints/motion"),
            "{:?}",
            c.divergences
        );
        // Planned from home, without started statuses (the older recordings): home is tried.
        let from_home: Vec<Event> = session_from(&p, p.home())
            .into_iter()
            .filter(|e| !matches!(e, Event::Status(s) if s.state == ArmState::Started))
            .collect();
        let c = check_session(&from_home, "s", &p, Some(&templates()), false);
        assert!(c.divergences.is_empty(), "{:?}", c.divergences);
        assert_eq!(c.notes.len(), 1, "{:?}", c.notes);
    }

    #[test]
    fn a_command_sent_again_after_an_interruption_is_compared_with_its_own_plan() {
        let p = Planner::default();
        let t = templates();
        for interruption in ["failed", "estop", "restart"] {
            let mut events = vec![Event::Bridge { started_ns: 1 }];
            let c0 = send(&p, &t[0], p.home(), &mut events);
            events.push(status(&c0, ArmState::Done, end(&c0)));
            let c1 = send(&p, &t[1], end(&c0), &mut events);
            // Halted above the pick: not where any plan ends.
            let halted = c1.joints[0];
            match interruption {
                "failed" => events.push(status(&c1, ArmState::Failed, halted)),
                "estop" => events.push(status(&c1, ArmState::EmergencyStop, halted)),
                _ => {
                    events.push(Event::Bridge { started_ns: 1 }); // served again: not a restart
                    events.push(Event::Bridge { started_ns: 2 });
                }
            }
            let again = send(&p, &t[1], halted, &mut events);
            assert_ne!(
                again.motion_ms, c1.motion_ms,
                "the re-plan starts elsewhere"
            );
            events.push(status(&again, ArmState::Done, end(&again)));
            let c2 = send(&p, &t[2], end(&again), &mut events);
            events.push(status(&c2, ArmState::Done, end(&c2)));
            events.push(status(&c2, ArmState::SessionComplete, end(&c2)));
            let c = check_session(&events, "s", &p, Some(&t), false);
            assert!(
                c.divergences.is_empty(),
                "{interruption}: {:?}",
                c.divergences
            );
            assert!(
                c.incomplete.is_empty(),
                "{interruption}: {:?}",
                c.incomplete
            );
            assert_eq!((c.compared, c.replanned), (4, 1), "{interruption}");

            // The same re-send with no interruption recorded is a divergence; so is a re-sent
            // command that is not the plan from where it started.
            let quiet: Vec<Event> = events
                .iter()
                .filter(|e| {
                    !matches!(e, Event::Status(s) if matches!(s.state, ArmState::Failed | ArmState::EmergencyStop))
                        && !matches!(e, Event::Bridge { started_ns: 2 })
                })
                .cloned()
                .collect();
            let c = check_session(&quiet, "s", &p, Some(&t), false);
            assert!(
                c.divergences.is_empty(),
                "{interruption}: {:?}",
                c.divergences
            );
            assert_eq!(c.incomplete.len(), 1, "{interruption}: {:?}", c.incomplete);
            assert!(c.incomplete[0].contains("sent again with no interruption recorded"));
            // Sent again after it was done: a double pick.
            let mut twice = events.clone();
            let at = twice
                .iter()
                .rposition(|e| matches!(e, Event::Command(c) if c.seq == 1))
                .unwrap();
            twice.insert(at, status(&c1, ArmState::Done, halted));
            let c = check_session(&twice, "s", &p, Some(&t), false);
            assert_eq!(
                c.divergences.len(),
                1,
                "{interruption}: {:?}",
                c.divergences
            );
            assert!(
                c.divergences[0].contains("a double pick"),
                "{:?}",
                c.divergences
            );
        }
    }

    #[test]
    fn a_pick_refused_as_its_bin_was_full_is_noted_not_a_divergence() {
        let p = Planner::default();
        let t = templates();
        // Command 1 is refused before motion: a plannable pick the replay cannot refuse.
        let refused = |detail: &str| -> Vec<Event> {
            let mut events = Vec::new();
            let c0 = send(&p, &t[0], p.home(), &mut events);
            let at = end(&c0);
            events.push(status(&c0, ArmState::Done, at));
            if let Event::Status(mut s) = status(&t[1], ArmState::Rejected, at) {
                s.detail = detail.into();
                events.push(Event::Status(s));
            }
            let c2 = send(&p, &t[2], at, &mut events);
            events.push(status(&c2, ArmState::Done, end(&c2)));
            events.push(status(&t[2], ArmState::SessionComplete, end(&c2)));
            events
        };
        let full = format!("{}bin 1 holds 2 objects", urs_protocol::BIN_FULL_PREFIX);
        let c = check_session(&refused(&full), "s", &p, Some(&t), false);
        assert!(c.divergences.is_empty(), "{:?}", c.divergences);
        assert!(c.incomplete.is_empty(), "{:?}", c.incomplete);
        assert!(
            c.notes.iter().any(|n| n.contains("bin was full (seq 1)")),
            "{:?}",
            c.notes
        );
        // Any other refusal of a plannable pick still diverges.
        let c = check_session(&refused("outside the workspace"), "s", &p, Some(&t), false);
        assert_eq!(c.divergences.len(), 1, "{:?}", c.divergences);
    }

    #[test]
    fn missing_commands_make_the_session_incomplete_and_an_edited_one_diverges() {
        let p = Planner::default();
        let events = session_from(&p, p.home());
        let dropped: Vec<Event> = events
            .iter()
            .filter(|e| !matches!(e, Event::Command(c) if c.seq == 1))
            .filter(|e| !matches!(e, Event::Status(s) if s.state == ArmState::SessionComplete))
            .cloned()
            .collect();
        let c = check_session(&dropped, "s", &p, Some(&templates()), false);
        assert!(c.divergences.is_empty(), "{:?}", c.divergences);
        assert_eq!(
            c.incomplete,
            vec!["2 of 3 commands recorded (missing seq 1), no session_complete".to_string()]
        );
        assert_eq!(c.compared, 2);
        // A session the arm failed: the missing commands are its failure, not a gap.
        let c = check_session(&dropped, "s", &p, Some(&templates()), true);
        assert!(c.incomplete.is_empty() && c.divergences.is_empty());
        // Without a decision, each command is still checked against its own pick and place.
        let c = check_session(&events, "s", &p, None, false);
        assert!(c.divergences.is_empty() && c.incomplete.is_empty());
        assert_eq!(c.compared, 3);

        let mut edited = events.clone();
        for e in &mut edited {
            if let Event::Command(c) = e {
                if c.seq == 2 {
                    c.joints[3][0] += 1e-9;
                }
            }
        }
        let c = check_session(&edited, "s", &p, Some(&templates()), false);
        assert_eq!(c.divergences.len(), 1, "{:?}", c.divergences);
        assert!(c.divergences[0].starts_with("arm command 2: recorded joints/motion"));
        let mut moved = events;
        for e in &mut moved {
            if let Event::Command(c) = e {
                if c.seq == 0 {
                    c.bin = 2;
                }
            }
        }
        let c = check_session(&moved, "s", &p, Some(&templates()), false);
        assert!(
            c.divergences[0].starts_with("arm command 0: recorded object 0 -> bin 2"),
            "{:?}",
            c.divergences
        );
    }
}
