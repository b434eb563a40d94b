//! consensus: gathers the manifest and the features of each sorting session and decides the bin
//! of every object (agglomerative clustering for one view per object, MVEC for several).
//!
//! In: `urs/<cell>/session/*/manifest`, `.../features/*/*`, `.../rejected/*/*`.
//! Out: `urs/<cell>/session/<s>/decision` ([`urs_protocol::Decision`]) once every view is in, or
//! `urs/<cell>/session/<s>/error` ([`urs_protocol::SessionError`]) when the session times out or
//! cannot be decided. Each session is decided at most once; duplicates are counted and dropped.
//!
//! Recovery: camera-edge serves the state of each session it runs (manifest, features and
//! rejections received so far) as a queryable. A consensus that starts in the middle of sessions
//! (a restart after a crash) asks for the state of every open session of its cell; one whose
//! inputs stop coming (a link that went down) is asked again every `--requery-ms`. What comes back
//! goes through the same checks as live messages, so nothing is counted twice.

pub mod decide;

use std::collections::{BTreeMap, BTreeSet, VecDeque};
use std::time::{Duration, Instant};

use tracing::{info, warn};
use urs_bus::zenoh::Session;
use urs_bus::{publish, BusError, Counters, Shutdown};
use urs_protocol::keys::select;
use urs_protocol::{
    decode, ErrorCode, Features, FrameRejected, Key, SessionError, SessionManifest, ViewRef,
};

pub use decide::{decide, DecideError};

/// Errors of the consensus node.
#[derive(Debug, thiserror::Error)]
pub enum ConsensusError {
    /// The bus failed.
    #[error(transparent)]
    Bus(#[from] BusError),
}

/// Options of the consensus node.
#[derive(Debug, Clone, clap::Args)]
pub struct ConsensusArgs {
    /// Cell id.
    #[arg(long, default_value = "cell0")]
    pub cell: String,
    /// A session whose features are not all in this long after its manifest fails, milliseconds.
    #[arg(long, default_value_t = 120_000)]
    pub session_timeout_ms: u64,
    /// Features of a session whose manifest never comes are dropped after this long, milliseconds.
    #[arg(long, default_value_t = 30_000)]
    pub orphan_timeout_ms: u64,
    /// Sessions tracked at once; more are refused (a flood of bogus sessions cannot exhaust memory).
    #[arg(long, default_value_t = 256)]
    pub max_sessions: usize,
    /// A session missing views with no input for this long has its state asked for again from
    /// camera-edge, milliseconds (0: never; the startup query is always made).
    #[arg(long, default_value_t = 5_000)]
    pub requery_ms: u64,
    /// How long a state query waits for its answers, milliseconds.
    #[arg(long, default_value_t = 2_000)]
    pub query_timeout_ms: u64,
}

/// Counter names of consensus.
pub mod counters {
    /// Sessions decided.
    pub const DECIDED: &str = "sessions_decided";
    /// Sessions that failed (timeout, bad input).
    pub const FAILED: &str = "sessions_failed";
    /// Messages that could not be decoded.
    pub const MALFORMED: &str = "messages_malformed";
    /// Features whose manifest never arrived.
    pub const UNKNOWN_SESSION: &str = "features_unknown_session";
    /// Features for an object or view the manifest does not list.
    pub const UNKNOWN_VIEW: &str = "features_unknown_view";
    /// Features whose dimension differs from the session's first.
    pub const WRONG_DIM: &str = "features_wrong_dim";
    /// Features from another model than the session's first.
    pub const MODEL_MISMATCH: &str = "features_model_mismatch";
    /// Features received twice (a retried frame); the first is kept.
    pub const DUPLICATE: &str = "features_duplicate";
    /// Messages for a session already decided or failed.
    pub const LATE: &str = "messages_after_decision";
    /// Manifests refused (a different manifest under a known session id, or too many sessions).
    pub const MANIFEST_REFUSED: &str = "manifests_refused";
    /// State queries sent to camera-edge (at startup, and for sessions whose inputs stopped).
    pub const STATE_QUERIES: &str = "state_queries";
    /// Messages received in answer to state queries (duplicates of live ones included).
    pub const RECOVERED: &str = "messages_recovered";
}

#[derive(Debug)]
struct SessionState {
    manifest: Option<SessionManifest>,
    features: BTreeMap<ViewRef, urs_protocol::Features>,
    rejected: BTreeSet<ViewRef>,
    first_seen: Instant,
    manifest_at: Option<Instant>,
    /// Last input of any kind, or last state query: when the session is asked for again.
    last_activity: Instant,
}

impl SessionState {
    fn new() -> Self {
        Self {
            manifest: None,
            features: BTreeMap::new(),
            rejected: BTreeSet::new(),
            first_seen: Instant::now(),
            manifest_at: None,
            last_activity: Instant::now(),
        }
    }

    fn missing(&self) -> Vec<ViewRef> {
        let Some(m) = &self.manifest else {
            return Vec::new();
        };
        m.objects
            .iter()
            .flat_map(|o| (0..o.views).map(move |view| ViewRef { object: o.id, view }))
            .filter(|v| !self.features.contains_key(v) && !self.rejected.contains(v))
            .collect()
    }
}

/// The session table, without I/O: every rule about what is accepted lives here.
#[derive(Debug)]
struct Table {
    cell: String,
    sessions: BTreeMap<String, SessionState>,
    finished: BTreeSet<String>,
    finished_order: VecDeque<String>,
    max_sessions: usize,
    counters: Counters,
}

/// What the table wants done after an input.
enum Next {
    Nothing,
    Decide(String),
}

/// Decided or failed sessions remembered, to drop their late messages.
const FINISHED_MEMORY: usize = 4096;
/// Features kept for a session whose manifest has not come yet.
const ORPHAN_FEATURES_LIMIT: usize = 4096;

impl Table {
    fn session_mut(&mut self, id: &str) -> Option<&mut SessionState> {
        if self.finished.contains(id) {
            self.counters.incr(counters::LATE);
            return None;
        }
        if !self.sessions.contains_key(id) && self.sessions.len() >= self.max_sessions {
            warn!(session = id, "too many open sessions; dropping input");
            self.counters.incr(counters::MANIFEST_REFUSED);
            return None;
        }
        let s = self
            .sessions
            .entry(id.to_string())
            .or_insert_with(SessionState::new);
        s.last_activity = Instant::now();
        Some(s)
    }

    /// Sessions with a manifest, missing views, and nothing heard for `quiet`: to be asked for
    /// again (their clock restarts, so each is asked at most once per `quiet`).
    fn stalled(&mut self, quiet: Duration) -> Vec<String> {
        let now = Instant::now();
        let mut out = Vec::new();
        for (id, s) in &mut self.sessions {
            if s.manifest.is_some()
                && now.duration_since(s.last_activity) > quiet
                && !s.missing().is_empty()
            {
                s.last_activity = now;
                out.push(id.clone());
            }
        }
        out
    }

    fn complete(&self, id: &str) -> Next {
        match self.sessions.get(id) {
            Some(s) if s.manifest.is_some() && s.missing().is_empty() => {
                Next::Decide(id.to_string())
            }
            _ => Next::Nothing,
        }
    }

    fn on_manifest(&mut self, m: SessionManifest) -> Next {
        if m.cell != self.cell {
            self.counters.incr(counters::MANIFEST_REFUSED);
            return Next::Nothing;
        }
        let id = m.session.clone();
        let counters = self.counters.clone();
        let Some(s) = self.session_mut(&id) else {
            return Next::Nothing;
        };
        match &s.manifest {
            Some(existing) if *existing == m => return Next::Nothing,
            Some(_) => {
                warn!(
                    session = id,
                    "a different manifest for a known session; keeping the first"
                );
                counters.incr(counters::MANIFEST_REFUSED);
                return Next::Nothing;
            }
            None => {}
        }
        // Features that came before the manifest are checked now.
        let early = std::mem::take(&mut s.features);
        s.manifest = Some(m);
        s.manifest_at = Some(Instant::now());
        for f in early.into_values() {
            Self::accept(s, f, &counters);
        }
        info!(session = id, "manifest received");
        self.complete(&id)
    }

    fn accept(s: &mut SessionState, f: Features, counters: &Counters) {
        let view = ViewRef {
            object: f.object,
            view: f.view,
        };
        if s.manifest.is_none() && s.features.len() >= ORPHAN_FEATURES_LIMIT {
            counters.incr(counters::UNKNOWN_SESSION);
            return;
        }
        if let Some(m) = &s.manifest {
            match m.object(f.object) {
                Some(o) if f.view < o.views => {}
                _ => {
                    warn!(
                        session = f.session,
                        object = f.object,
                        view = f.view,
                        "features for a view the manifest does not list"
                    );
                    counters.incr(counters::UNKNOWN_VIEW);
                    return;
                }
            }
        }
        if let Some(first) = s.features.values().next() {
            if first.values.len() != f.values.len() {
                warn!(
                    session = f.session,
                    object = f.object,
                    view = f.view,
                    dim = f.values.len(),
                    expected = first.values.len(),
                    "features of the wrong dimension"
                );
                counters.incr(counters::WRONG_DIM);
                return;
            }
            if first.model_sha256 != f.model_sha256 || first.model_id != f.model_id {
                warn!(
                    session = f.session,
                    "features from another model or recipe ({}, the session's are {})",
                    f.model_id,
                    first.model_id
                );
                counters.incr(counters::MODEL_MISMATCH);
                return;
            }
        }
        if s.features.contains_key(&view) || s.rejected.contains(&view) {
            counters.incr(counters::DUPLICATE);
            return;
        }
        s.features.insert(view, f);
    }

    fn on_features(&mut self, f: Features) -> Next {
        let id = f.session.clone();
        let counters = self.counters.clone();
        let Some(s) = self.session_mut(&id) else {
            return Next::Nothing;
        };
        Self::accept(s, f, &counters);
        self.complete(&id)
    }

    fn on_rejected(&mut self, r: FrameRejected) -> Next {
        let id = r.session.clone();
        let Some(s) = self.session_mut(&id) else {
            return Next::Nothing;
        };
        let view = ViewRef {
            object: r.object,
            view: r.view,
        };
        if !s.features.contains_key(&view) {
            s.rejected.insert(view);
        }
        self.complete(&id)
    }

    fn finish(&mut self, id: &str) -> Option<SessionState> {
        let s = self.sessions.remove(id)?;
        self.finished.insert(id.to_string());
        self.finished_order.push_back(id.to_string());
        while self.finished_order.len() > FINISHED_MEMORY {
            if let Some(old) = self.finished_order.pop_front() {
                self.finished.remove(&old);
            }
        }
        Some(s)
    }

    /// Sessions past their deadline: (id, error to publish, if the manifest is known).
    fn expired(
        &mut self,
        session_timeout: Duration,
        orphan_timeout: Duration,
    ) -> Vec<(String, Option<SessionError>)> {
        let now = Instant::now();
        let ids: Vec<String> = self
            .sessions
            .iter()
            .filter(|(_, s)| match s.manifest_at {
                Some(t) => now.duration_since(t) > session_timeout,
                None => now.duration_since(s.first_seen) > orphan_timeout,
            })
            .map(|(id, _)| id.clone())
            .collect();
        let mut out = Vec::new();
        for id in ids {
            let Some(s) = self.finish(&id) else { continue };
            match &s.manifest {
                Some(m) => {
                    let missing = s.missing();
                    out.push((
                        id.clone(),
                        Some(SessionError {
                            session: id.clone(),
                            cell: m.cell.clone(),
                            stage: "consensus".into(),
                            code: ErrorCode::Timeout,
                            reason: format!(
                                "{} of {} views never arrived within {} ms",
                                missing.len(),
                                m.frame_count(),
                                session_timeout.as_millis()
                            ),
                            missing,
                        }),
                    ));
                }
                None => {
                    self.counters
                        .add(counters::UNKNOWN_SESSION, s.features.len() as u64);
                    warn!(
                        session = id,
                        features = s.features.len(),
                        "features of a session whose manifest never came; dropped"
                    );
                    out.push((id, None));
                }
            }
        }
        out
    }
}

/// Runs the consensus node until `shutdown`.
pub async fn run(
    session: Session,
    args: ConsensusArgs,
    counters: Counters,
    mut shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    let zerr = |op: &'static str, key: String| {
        move |e: urs_bus::zenoh::Error| {
            ConsensusError::Bus(BusError::Zenoh {
                op,
                key,
                reason: e.to_string(),
            })
        }
    };
    let cell = args.cell.clone();
    let (mk, fk, rk) = (
        select::manifests(&cell),
        select::features(&cell),
        select::rejections(&cell),
    );
    let manifests = session
        .declare_subscriber(&mk)
        .await
        .map_err(zerr("subscribe", mk.clone()))?;
    let features = session
        .declare_subscriber(&fk)
        .await
        .map_err(zerr("subscribe", fk.clone()))?;
    let rejections = session
        .declare_subscriber(&rk)
        .await
        .map_err(zerr("subscribe", rk.clone()))?;
    let _presence = urs_bus::announce(
        &session,
        &cell,
        urs_bus::roles::CONSENSUS,
        &format!("consensus-{}", std::process::id()),
    )
    .await?;
    let mut table = Table {
        cell: cell.clone(),
        sessions: BTreeMap::new(),
        finished: BTreeSet::new(),
        finished_order: VecDeque::new(),
        max_sessions: args.max_sessions.max(1),
        counters: counters.clone(),
    };
    // Sessions already under way (this node restarted): their state, from camera-edge.
    let (recover_tx, mut recover_rx) = tokio::sync::mpsc::channel::<(String, Vec<u8>)>(1024);
    let query_timeout = Duration::from_millis(args.query_timeout_ms.max(1));
    spawn_state_query(
        &session,
        select::open_sessions(&cell),
        query_timeout,
        recover_tx.clone(),
        &counters,
    );
    let requery = Duration::from_millis(args.requery_ms);
    let session_timeout = Duration::from_millis(args.session_timeout_ms);
    let orphan_timeout = Duration::from_millis(args.orphan_timeout_ms);
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    info!(cell, "consensus ready");
    loop {
        let next = tokio::select! {
            _ = shutdown.wait() => break,
            s = manifests.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<SessionManifest>(&s.payload().to_bytes()) {
                    Ok(m) => table.on_manifest(m),
                    Err(e) => { malformed(&counters, s.key_expr().as_str(), &e); Next::Nothing }
                }
            }
            s = features.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<Features>(&s.payload().to_bytes()) {
                    Ok(f) if key_matches(s.key_expr().as_str(), &f.session, f.object, f.view) => table.on_features(f),
                    Ok(_) => { malformed(&counters, s.key_expr().as_str(), &"contents do not match the key"); Next::Nothing }
                    Err(e) => { malformed(&counters, s.key_expr().as_str(), &e); Next::Nothing }
                }
            }
            s = rejections.recv_async() => {
                let Ok(s) = s else { break };
                match decode::<FrameRejected>(&s.payload().to_bytes()) {
                    Ok(r) => table.on_rejected(r),
                    Err(e) => { malformed(&counters, s.key_expr().as_str(), &e); Next::Nothing }
                }
            }
            Some((key, bytes)) = recover_rx.recv() => {
                counters.incr(counters::RECOVERED);
                match Key::parse(&key) {
                    Ok(Key::Manifest { .. }) => match decode::<SessionManifest>(&bytes) {
                        Ok(m) => table.on_manifest(m),
                        Err(e) => { malformed(&counters, &key, &e); Next::Nothing }
                    },
                    Ok(Key::Features { .. }) => match decode::<Features>(&bytes) {
                        Ok(f) if key_matches(&key, &f.session, f.object, f.view) => table.on_features(f),
                        Ok(_) => { malformed(&counters, &key, &"contents do not match the key"); Next::Nothing }
                        Err(e) => { malformed(&counters, &key, &e); Next::Nothing }
                    },
                    Ok(Key::FrameRejected { .. }) => match decode::<FrameRejected>(&bytes) {
                        Ok(r) => table.on_rejected(r),
                        Err(e) => { malformed(&counters, &key, &e); Next::Nothing }
                    },
                    _ => Next::Nothing,
                }
            }
            _ = tick.tick() => {
                if !requery.is_zero() {
                    for id in table.stalled(requery) {
                        info!(session = id, "inputs stopped; asking camera-edge for the session's state");
                        spawn_state_query(&session, select::session_state(&cell, &id), query_timeout, recover_tx.clone(), &counters);
                    }
                }
                for (id, error) in table.expired(session_timeout, orphan_timeout) {
                    if let Some(error) = error {
                        counters.incr(counters::FAILED);
                        warn!(session = id, "session failed: {}", error.reason);
                        publish(&session, &Key::SessionError { cell: cell.clone(), session: id }, &error).await?;
                    }
                }
                Next::Nothing
            }
        };
        if let Next::Decide(id) = next {
            let Some(state) = table.finish(&id) else {
                continue;
            };
            let Some(manifest) = state.manifest else {
                continue;
            };
            let started = Instant::now();
            let features = state.features;
            let manifest_for_task = manifest.clone();
            let result = tokio::task::spawn_blocking(move || decide(&manifest_for_task, &features))
                .await
                .unwrap_or_else(|e| {
                    Err(DecideError::Clustering(format!(
                        "decision task failed: {e}"
                    )))
                });
            match result {
                Ok(decision) => {
                    counters.incr(counters::DECIDED);
                    info!(session = id, method = %decision.method, ms = started.elapsed().as_millis() as u64, "decided");
                    publish(
                        &session,
                        &Key::Decision {
                            cell: cell.clone(),
                            session: id,
                        },
                        &decision,
                    )
                    .await?;
                }
                Err(e) => {
                    counters.incr(counters::FAILED);
                    warn!(session = id, "cannot decide: {e}");
                    let error = SessionError {
                        session: id.clone(),
                        cell: cell.clone(),
                        stage: "consensus".into(),
                        code: match e {
                            DecideError::InvalidInput(_) => ErrorCode::InvalidInput,
                            DecideError::Clustering(_) => ErrorCode::ClusteringFailed,
                        },
                        reason: urs_protocol::limits::clip_text(e.to_string()),
                        missing: Vec::new(),
                    };
                    publish(
                        &session,
                        &Key::SessionError {
                            cell: cell.clone(),
                            session: id,
                        },
                        &error,
                    )
                    .await?;
                }
            }
        }
    }
    info!(cell, "consensus stopped");
    Ok(())
}

/// Asks camera-edge for the state of the sessions `selector` names; the answers come back on `tx`
/// as (key, encoded message), to go through the same checks as live messages.
fn spawn_state_query(
    session: &Session,
    selector: String,
    timeout: Duration,
    tx: tokio::sync::mpsc::Sender<(String, Vec<u8>)>,
    counters: &Counters,
) {
    use urs_bus::zenoh::query::{ConsolidationMode, QueryTarget};
    counters.incr(counters::STATE_QUERIES);
    let session = session.clone();
    tokio::spawn(async move {
        let replies = match session
            .get(&selector)
            .target(QueryTarget::All)
            .consolidation(ConsolidationMode::None)
            .timeout(timeout)
            .await
        {
            Ok(r) => r,
            Err(e) => {
                warn!("state query {selector}: {e}");
                return;
            }
        };
        let mut n = 0usize;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    n += 1;
                    let item = (
                        sample.key_expr().to_string(),
                        sample.payload().to_bytes().to_vec(),
                    );
                    if tx.send(item).await.is_err() {
                        return;
                    }
                }
                Err(e) => warn!("state query {selector}: an error reply: {e:?}"),
            }
        }
        if n > 0 {
            info!(selector, messages = n, "session state recovered");
        }
    });
}

fn key_matches(key: &str, session: &str, object: u32, view: u32) -> bool {
    matches!(Key::parse(key), Ok(Key::Features { session: s, object: o, view: v, .. })
        if s == session && o == object && v == view)
}

fn malformed(counters: &Counters, key: &str, e: &dyn std::fmt::Display) {
    counters.incr(counters::MALFORMED);
    warn!("malformed message on {key}: {e}");
}

/// Opens a Zenoh session and runs consensus until `shutdown` (the binary and `urs node consensus`).
pub async fn serve(
    bus: &urs_bus::BusConfig,
    args: ConsensusArgs,
    shutdown: Shutdown,
) -> Result<(), ConsensusError> {
    let session = urs_bus::open(bus).await?;
    run(session, args, Counters::default(), shutdown).await
}
