//! The chaos test of issue 13: a long run of sessions through the multi-process cell
//! ([`urs_tests::process_cell`]: every role its own OS process in its own network namespace), and
//! before a random half of them a kill -9 of a random role (router, consensus, a worker, the
//! arm-bridge, the recorder, or camera-edge mid-session) at a random moment of the session, then a
//! restart. Afterwards every session's end is checked from what the cell itself says (the
//! observer's events, the arm-bridge's journal, the recordings, camera-edge's exit status and
//! report):
//!
//! - every batch is executed exactly once: every object placed once (ArmStatus `done` on the wire,
//!   or every command finished in the journal), or its session failed loudly (camera-edge's exit
//!   status, or a SessionError) and was run again under a new session id;
//! - no silent loss: camera-edge never exits 0 for a session that is not executed;
//! - no double pick: no (session, object) is placed twice, by any account; a session that failed
//!   loudly is not executed later anyway (its batch would then be placed twice, by the re-run);
//! - the recordings are complete (a killed recorder's file recovered with `urs record
//!   --recover`; every executed session that no recorder or router downtime overlapped is in them
//!   whole) and `urs verify` finds them identical.
//!
//! Seeded: `URS_CHAOS_SEED` (default 13) picks the kills; the seed and every kill are printed.
//! Bounded by default (30 sessions, 15 kills: `.ci/run`); the long run is
//! `URS_CHAOS_SESSIONS=300 URS_CHAOS_KILLS=150 cargo test -p urs-tests --test chaos -- --nocapture`
//! (or the ignored `chaos_long_run`, 300 and 150 unless the variables say otherwise).
//! `URS_KEEP_LOGS=1` keeps every process's log after a passing run.
#![allow(clippy::unwrap_used)] // a test

use std::collections::{BTreeMap, BTreeSet};
use std::time::{Duration, Instant};

use urs_tests::process_cell::{read_recording, Cell, CellOptions, Role, SessionOutcome};

/// SplitMix64: the test's only source of randomness, from the seed.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    fn below(&mut self, n: u64) -> u64 {
        self.next() % n.max(1)
    }

    fn range_ms(&mut self, lo: u64, hi: u64) -> Duration {
        Duration::from_millis(lo + self.below(hi - lo + 1))
    }
}

fn env_u64(name: &str, default: u64) -> u64 {
    match std::env::var(name) {
        Ok(v) => v
            .parse()
            .unwrap_or_else(|e| panic!("{name}={v} is not a number: {e}")),
        Err(_) => default,
    }
}

/// One planned kill.
#[derive(Debug, Clone, Copy)]
struct Kill {
    role: Role,
    /// When, as a fraction (per mille) of the session's expected span: camera-edge's run for
    /// camera-edge, camera-edge's start to the session's end (every object placed) for the
    /// others, a little past it so that the gap between sessions is hit too. The span is the mean
    /// of the undisturbed sessions so far.
    at_per_mille: u64,
    /// From the kill to the restart.
    down: Duration,
}

/// How one attempt at a batch ended, from what the cell says.
#[derive(Debug, Clone, PartialEq, Eq)]
enum End {
    /// Every object placed.
    Executed,
    /// Failed loudly (the reason), to be run again.
    Failed(String),
    /// camera-edge exited 0 but the session was not executed.
    Silent(String),
}

#[derive(Debug, Clone)]
struct Attempt {
    batch: usize,
    session: String,
    outcome: SessionOutcome,
    kill: Option<String>,
    end: End,
    /// When the end was known, since the cell started.
    end_at: Duration,
}

/// The session's placed objects by the observer and by the journal; whether it is executed.
fn executed(cell: &Cell, session: &str) -> bool {
    let n = cell.objects();
    let obs = cell.observed();
    let on_wire = (0..n as u32)
        .filter(|o| obs.done.contains_key(&(session.to_string(), *o)))
        .count();
    if on_wire == n {
        return true;
    }
    let j = cell.journal();
    let in_journal = j.done.keys().filter(|(s, _)| s == session).count();
    j.accepted.get(session) == Some(&n) && in_journal == n
}

fn loud_error(cell: &Cell, session: &str) -> Option<String> {
    let obs = cell.observed();
    if let Some(e) = obs.errors.get(session) {
        return Some(format!("SessionError {e:?}"));
    }
    if let Some(e) = obs.arm_failures.get(session) {
        return Some(format!("arm {e:?}"));
    }
    None
}

/// Waits for the session's end as the cell tells it: executed, or a loud failure; `limit` bounds
/// the wait after camera-edge's exit.
fn settle(cell: &mut Cell, o: &SessionOutcome, limit: Duration) -> End {
    let deadline = Instant::now() + limit;
    loop {
        if executed(cell, &o.session) {
            return End::Executed;
        }
        if let Some(e) = loud_error(cell, &o.session) {
            // An error and nothing executed: failed loudly (a late execution is checked at the end).
            return End::Failed(e);
        }
        if Instant::now() > deadline {
            break;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    if o.claims_success() {
        End::Silent(format!(
            "camera-edge exited 0 (report {}) but after {:.0} s not every object is placed: {} of {} done on the wire, journal {:?}",
            o.report.clone().unwrap_or_default(),
            limit.as_secs_f64(),
            cell.observed()
                .done
                .keys()
                .filter(|(s, _)| *s == o.session)
                .count(),
            cell.objects(),
            cell.journal().accepted.get(&o.session)
        ))
    } else if o.hung {
        End::Failed("camera-edge hung (killed by the test)".into())
    } else if o.killed {
        End::Failed("camera-edge killed mid-session, no end in the cell".into())
    } else {
        End::Failed(format!("camera-edge exit {:?}, no end in the cell", o.exit))
    }
}

/// The mean of the last 10 `spans`, or `none` when there are none yet.
fn mean(spans: &[Duration], none: Duration) -> Duration {
    let last = &spans[spans.len().saturating_sub(10)..];
    if last.is_empty() {
        return none;
    }
    last.iter().sum::<Duration>() / last.len() as u32
}

fn plan_kills(
    rng: &mut Rng,
    sessions: usize,
    kills: usize,
    workers: usize,
) -> BTreeMap<usize, Kill> {
    let mut order: Vec<usize> = (0..sessions).collect();
    for i in (1..order.len()).rev() {
        let j = rng.below(i as u64 + 1) as usize;
        order.swap(i, j);
    }
    let roles = Role::all(workers);
    let mut plan = BTreeMap::new();
    for &b in order.iter().take(kills.min(sessions)) {
        let role = roles[rng.below(roles.len() as u64) as usize];
        // camera-edge only lives while its session runs: kill it within its run.
        let at_per_mille = if role == Role::Camera {
            50 + rng.below(900)
        } else {
            rng.below(1200)
        };
        let down = rng.range_ms(100, 1500);
        plan.insert(
            b,
            Kill {
                role,
                at_per_mille,
                down,
            },
        );
    }
    plan
}

fn run_chaos(sessions: usize, kills: usize) {
    let seed = env_u64("URS_CHAOS_SEED", 13);
    let sessions = env_u64("URS_CHAOS_SESSIONS", sessions as u64) as usize;
    let kills = env_u64("URS_CHAOS_KILLS", kills as u64) as usize;
    eprintln!("chaos: seed {seed} (URS_CHAOS_SEED), {sessions} sessions, {kills} kills");
    let started = Instant::now();
    let opts = CellOptions {
        tag: "ch".into(),
        session_timeout_ms: 15_000,
        arm_time_scale: 0.05,
        decision_wait_ms: 20_000,
        ..CellOptions::default()
    };
    let workers = opts.workers;
    let Some(mut cell) = Cell::start(opts).unwrap() else {
        return;
    };
    eprintln!(
        "chaos: cell up ({}, {} objects per session), logs in {}",
        if cell.in_namespaces() {
            "network namespaces"
        } else {
            "loopback"
        },
        cell.objects(),
        cell.log_dir().display()
    );
    let mut rng = Rng(seed);
    let plan = plan_kills(&mut rng, sessions, kills, workers);
    for (b, k) in &plan {
        eprintln!(
            "chaos: planned: session {b}: kill -9 {} at {:.1} % of its span, restart {} ms later",
            k.role.name(),
            k.at_per_mille as f64 / 10.0,
            k.down.as_millis()
        );
    }
    // Let every node join before the first session.
    std::thread::sleep(Duration::from_secs(2));

    let mut attempts: Vec<Attempt> = Vec::new();
    let mut findings: Vec<String> = Vec::new();
    let mut kills_done = 0usize;
    let mut camera_spans: Vec<Duration> = Vec::new();
    let mut session_spans: Vec<Duration> = Vec::new();
    const MAX_ATTEMPTS: usize = 3;
    for b in 0..sessions {
        for a in 0..MAX_ATTEMPTS {
            // A node that died by itself is a finding; it is started again.
            for role in Role::all(workers) {
                if role != Role::Camera && !cell.is_running(role) {
                    let f = format!(
                        "before session {b}/{a}: {} was not running (it exited by itself)",
                        role.name()
                    );
                    cell.note(&f);
                    findings.push(f);
                    cell.restart(role).unwrap();
                }
            }
            cell.ensure_observer().unwrap();
            let sid = format!("b{b:03}a{a}");
            cell.start_session(&sid).unwrap();
            let t0 = Instant::now();
            let mut kill_text = None;
            if let (0, Some(k)) = (a, plan.get(&b)) {
                let span = if k.role == Role::Camera {
                    mean(&camera_spans, Duration::from_millis(500))
                } else {
                    mean(&session_spans, Duration::from_millis(2000))
                };
                let after = span.mul_f64(k.at_per_mille as f64 / 1000.0);
                while t0.elapsed() < after {
                    std::thread::sleep(Duration::from_millis(10));
                }
                let camera_running = cell.session_running();
                let was = cell.kill9(k.role).unwrap();
                let text = format!(
                    "session {sid}: kill -9 {} at +{} ms (it was running: {was}; camera-edge running: {camera_running})",
                    k.role.name(),
                    t0.elapsed().as_millis()
                );
                cell.note(&text);
                if was {
                    kills_done += 1;
                }
                if k.role != Role::Camera {
                    std::thread::sleep(k.down);
                    cell.restart(k.role).unwrap();
                    cell.note(&format!("session {sid}: {} restarted", k.role.name()));
                }
                kill_text = Some(text);
            }
            let outcome = cell.wait_session().unwrap();
            let end = settle(&mut cell, &outcome, Duration::from_secs(20));
            let end_at = cell.now();
            cell.note(&format!(
                "session {sid}: camera-edge exit {:?} (killed {}, hung {}) decided {:?} executed {:?} in {:.1} s -> {:?}",
                outcome.exit,
                outcome.killed,
                outcome.hung,
                outcome.decided(),
                outcome.executed(),
                outcome.elapsed.as_secs_f64(),
                end
            ));
            let failed = matches!(end, End::Failed(_));
            if kill_text.is_none() && end == End::Executed {
                camera_spans.push(outcome.elapsed);
                session_spans.push(t0.elapsed());
            }
            attempts.push(Attempt {
                batch: b,
                session: sid,
                outcome,
                kill: kill_text,
                end,
                end_at,
            });
            if !failed {
                break;
            }
        }
    }
    let run_secs = started.elapsed().as_secs_f64();

    // Everything that is still moving comes to rest; then the recordings are closed.
    std::thread::sleep(Duration::from_secs(5));
    let observed = cell.observed();
    let journal = cell.journal();
    let recorder_down = cell.downtimes(Role::Recorder);
    let router_down = cell.downtimes(Role::Router);
    let files = cell.finish_recordings();
    let mut violations: Vec<String> = Vec::new();

    // 1. Every batch executed exactly once, or failed loudly and run again.
    let mut batches_executed = 0;
    let mut failed_and_rerun = 0;
    let mut silent = 0;
    let mut never = 0;
    let mut executed_after_failing = 0;
    let mut false_failures = 0;
    let by_batch: BTreeMap<usize, Vec<&Attempt>> =
        attempts.iter().fold(BTreeMap::new(), |mut m, a| {
            m.entry(a.batch).or_insert_with(Vec::new).push(a);
            m
        });
    // Sessions a later camera-edge found open in its state directory and reported executed
    // (its report's `recovered` list): their end was reported, by the next run.
    let reported_later: BTreeSet<String> = attempts
        .iter()
        .filter_map(|a| {
            a.outcome
                .report
                .as_ref()?
                .get("recovered")?
                .as_array()
                .cloned()
        })
        .flatten()
        .filter(|r| r.get("outcome").and_then(|o| o.as_str()) == Some("executed"))
        .filter_map(|r| r.get("session")?.as_str().map(str::to_string))
        .collect();
    for (b, tries) in &by_batch {
        let mut placed_by = Vec::new();
        for t in tries {
            let now_executed = executed(&cell, &t.session);
            match &t.end {
                End::Executed => {
                    placed_by.push(t.session.clone());
                    if !t.outcome.claims_success() && !reported_later.contains(&t.session) {
                        false_failures += 1;
                        violations.push(format!(
                            "batch {b}: session {} executed, but its camera-edge ended with exit {:?} (killed: {}) and no camera-edge ever reported the session's end (an operator would run the batch again){}",
                            t.session,
                            t.outcome.exit,
                            t.outcome.killed,
                            t.kill.as_ref().map(|k| format!("; {k}")).unwrap_or_default()
                        ));
                    }
                }
                End::Failed(why) => {
                    failed_and_rerun += 1;
                    if now_executed {
                        executed_after_failing += 1;
                        placed_by.push(t.session.clone());
                        violations.push(format!(
                            "batch {b}: session {} failed loudly ({why}) and was run again, but was executed anyway later: the batch is placed twice{}",
                            t.session,
                            t.kill.as_ref().map(|k| format!("; {k}")).unwrap_or_default()
                        ));
                    }
                }
                End::Silent(why) => {
                    silent += 1;
                    if now_executed {
                        // Executed after the wait: late, but placed.
                        placed_by.push(t.session.clone());
                        violations.push(format!(
                            "batch {b}: session {} executed only after the 20 s wait{}",
                            t.session,
                            t.kill
                                .as_ref()
                                .map(|k| format!("; {k}"))
                                .unwrap_or_default()
                        ));
                    } else {
                        violations.push(format!(
                            "batch {b}: SILENT LOSS: session {}: {why}{}",
                            t.session,
                            t.kill
                                .as_ref()
                                .map(|k| format!("; {k}"))
                                .unwrap_or_default()
                        ));
                    }
                }
            }
        }
        match placed_by.len() {
            0 => {
                never += 1;
                violations.push(format!(
                    "batch {b}: never executed in {} attempts: {:?}",
                    tries.len(),
                    tries
                        .iter()
                        .map(|t| (&t.session, &t.end))
                        .collect::<Vec<_>>()
                ));
            }
            1 => batches_executed += 1,
            _ => violations.push(format!(
                "batch {b}: executed by {} sessions {placed_by:?}",
                placed_by.len()
            )),
        }
    }

    // 2. No double pick, by any account: the observer, the journal, the recordings.
    let mut double_picks = BTreeSet::new();
    for ((s, o), n) in &observed.done {
        if *n > 1 {
            double_picks.insert((s.clone(), *o));
            violations.push(format!(
                "double pick (observer): session {s} object {o} done {n} times"
            ));
        }
    }
    for ((s, seq), n) in &journal.done {
        if *n > 1 {
            double_picks.insert((s.clone(), *seq));
            violations.push(format!(
                "double pick (journal): session {s} command {seq} finished {n} times"
            ));
        }
    }
    // A consensus restarted while a session is still served decides it again (by design: an
    // arm-bridge may have missed the first); `urs verify` below checks the decisions are the same
    // bytes, and the journal and recordings that no object is placed twice.
    for (s, n) in &observed.decisions {
        if *n > 1 {
            eprintln!("chaos: session {s} decided {n} times (observer); verify compares them");
        }
    }
    let known: BTreeSet<&str> = attempts.iter().map(|a| a.session.as_str()).collect();
    for (s, _) in observed.done.keys() {
        if !known.contains(s.as_str()) {
            violations.push(format!("an object of unknown session {s} was placed"));
        }
    }

    // 3. The recordings: complete (recovered when torn), whole for every undisturbed executed
    //    session, no double pick in them, and `urs verify` identical.
    let mut verify_result = String::from("not run");
    match &files {
        Err(e) => violations.push(format!("recordings: {e:#}")),
        Ok(files) => {
            let mut rec_done: BTreeMap<(String, u32), usize> = BTreeMap::new();
            let mut rec_manifests: BTreeMap<String, usize> = BTreeMap::new();
            let mut rec_decisions: BTreeMap<String, usize> = BTreeMap::new();
            for f in files {
                match read_recording(f) {
                    Ok(v) => {
                        eprintln!(
                            "chaos: recording {}: {} urs messages",
                            f.display(),
                            v.messages
                        );
                        for (k, n) in v.done {
                            *rec_done.entry(k).or_default() += n;
                        }
                        for (k, n) in v.manifests {
                            *rec_manifests.entry(k).or_default() += n;
                        }
                        for (k, n) in v.decisions {
                            *rec_decisions.entry(k).or_default() += n;
                        }
                    }
                    Err(e) => {
                        violations.push(format!("recording {} unreadable: {e:#}", f.display()))
                    }
                }
            }
            for ((s, o), n) in &rec_done {
                if *n > 1 {
                    double_picks.insert((s.clone(), *o));
                    violations.push(format!(
                        "double pick (recording): session {s} object {o} done {n} times"
                    ));
                }
            }
            let overlaps = |from: Duration, to: Duration| {
                recorder_down
                    .iter()
                    .chain(router_down.iter())
                    .any(|(d, u)| *d <= to && from <= *u)
            };
            for t in &attempts {
                if t.end != End::Executed || overlaps(t.outcome.started_at, t.end_at) {
                    continue;
                }
                let placed = (0..cell.objects() as u32)
                    .filter(|o| rec_done.contains_key(&(t.session.clone(), *o)))
                    .count();
                if placed != cell.objects()
                    || !rec_manifests.contains_key(&t.session)
                    || !rec_decisions.contains_key(&t.session)
                {
                    violations.push(format!(
                        "recording incomplete: session {} (no recorder or router downtime) has manifest {:?}, decision {:?}, {placed} of {} objects done",
                        t.session,
                        rec_manifests.get(&t.session),
                        rec_decisions.get(&t.session),
                        cell.objects()
                    ));
                }
            }
            match cell.verify(files) {
                Ok((code, out)) => {
                    // What diverged (and the verdict), not every identical session.
                    let lines: Vec<&str> = out
                        .lines()
                        .filter(|l| {
                            l.contains("DIVERGED")
                                || l.contains("INCOMPLETE")
                                || l.starts_with("  - ")
                                || l.starts_with("  missing")
                                || l.contains("verification")
                        })
                        .collect();
                    verify_result = format!("exit {code:?}:\n{}", lines.join("\n"));
                    if code != Some(0) {
                        violations.push(format!("urs verify is not identical: {verify_result}"));
                    }
                }
                Err(e) => violations.push(format!("urs verify could not run: {e:#}")),
            }
        }
    }

    let summary = format!(
        "chaos summary (seed {seed}): {sessions} batches, {} sessions run, {kills_done} of {} planned kills hit a running process, in {run_secs:.0} s (+ checks {:.0} s)\n\
         batches executed once: {batches_executed}; sessions failed loudly and re-run: {failed_and_rerun}; \
         silent losses: {silent}; double picks: {}; never executed: {never}; executed after failing: {executed_after_failing}; \
         executed but reported failed: {false_failures}\n\
         findings: {findings:?}\nverify: {verify_result}\nnamespaces: {}",
        attempts.len(),
        plan.len(),
        started.elapsed().as_secs_f64() - run_secs,
        double_picks.len(),
        cell.in_namespaces()
    );
    eprintln!("{summary}");
    for v in &violations {
        eprintln!("chaos: VIOLATION: {v}");
    }
    assert!(
        violations.is_empty(),
        "{} violations:\n{}\n{summary}\n{}",
        violations.len(),
        violations.join("\n"),
        cell.logs_tail(30)
    );
}

/// The bounded run (`.ci/run`): 30 sessions, 15 kills (or `URS_CHAOS_SESSIONS` / `URS_CHAOS_KILLS`).
#[test]
fn chaos_kill9_any_role_every_session_ends_executed_or_failed_loudly() {
    run_chaos(30, 15);
}

/// The long run: 300 sessions, 150 kills (unless the variables say otherwise); about ten times
/// the bounded one. `cargo test -p urs-tests --test chaos -- --ignored --nocapture`.
#[test]
#[ignore = "long: 300 sessions, 150 kills"]
fn chaos_long_run() {
    run_chaos(300, 150);
}
