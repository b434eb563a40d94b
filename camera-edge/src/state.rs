//! The session-state queryable: what camera-edge holds of a session it runs, served to a
//! consensus that (re)starts in the middle of it (so it can decide without the frames being sent
//! again), and the frames themselves to a worker that received one damaged.

use tracing::{debug, info, warn};
use urs_bus::zenoh::key_expr::KeyExpr;
use urs_bus::zenoh::query::Query;
use urs_bus::Counters;
use urs_protocol::{Key, ViewRef};

use crate::counters;
use crate::dispatch::{Dispatcher, Resend};
use crate::prepare::PreparedSession;
use crate::session::DispatchReport;

/// (key, encoded message): the manifest, then each view's first feature vector or rejection.
#[derive(Debug, Default)]
pub struct SessionStore {
    items: Vec<(String, Vec<u8>)>,
}

impl SessionStore {
    /// Keeps one message (its key and bytes as received or published).
    pub fn push(&mut self, key: String, bytes: Vec<u8>) {
        self.items.push((key, bytes));
    }

    /// Messages held.
    pub fn len(&self) -> usize {
        self.items.len()
    }

    /// Whether nothing is held.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }

    /// Answers one query with every item whose key it selects.
    async fn answer(&self, query: &Query) {
        let wanted = query.key_expr().clone();
        for (key, bytes) in &self.items {
            let Ok(k) = KeyExpr::try_from(key.as_str()) else {
                continue;
            };
            if !wanted.intersects(&k) {
                continue;
            }
            if let Err(e) = query.reply(k, bytes.clone()).await {
                warn!("answering a state query on {key}: {e}");
            }
        }
    }
}

/// Answers a query on the session's keys. A query for one concrete frame key
/// (`urs/<cell>/session/<s>/frame/<worker>/<object>/<view>`) is a worker asking again for a frame
/// it received damaged: it gets the frame from the session's buffer, at most `max_attempts` times
/// per frame and worker ([`Dispatcher::resend`]). Any other query (a consensus catching up) gets
/// the session's state; frames are never part of it.
pub async fn answer_query(
    query: &Query,
    store: &SessionStore,
    prepared: &PreparedSession,
    dispatcher: &mut Dispatcher,
    counters: &Counters,
    report: &mut DispatchReport,
) {
    let wanted = query.key_expr().as_str();
    if let Ok(Key::Frame {
        worker,
        object,
        view,
        ..
    }) = Key::parse(wanted)
    {
        let Some(frame) = prepared.frames.get(&ViewRef { object, view }) else {
            counters.incr(counters::RESENDS_REFUSED);
            debug!(
                worker,
                "a worker asked for frame {object}/{view}, which this session does not have"
            );
            return;
        };
        match dispatcher.resend(ViewRef { object, view }, &worker) {
            Resend::Send => {}
            refused => {
                counters.incr(counters::RESENDS_REFUSED);
                let n = counters.get(counters::RESENDS_REFUSED);
                if n.is_power_of_two() {
                    warn!(
                        worker,
                        object,
                        view,
                        ?refused,
                        refused_so_far = n,
                        "a worker asked for a frame again more often than a frame is sent; not sent"
                    );
                }
                return;
            }
        }
        match urs_protocol::encode(frame) {
            Ok(bytes) => match query.reply(query.key_expr().clone(), bytes).await {
                Ok(()) => {
                    counters.incr(counters::RESENT);
                    report.frames_resent += 1;
                    info!(object, view, "frame sent again on a worker's request");
                }
                Err(e) => warn!("answering a frame query on {wanted}: {e}"),
            },
            Err(e) => warn!("cannot encode frame {object}/{view}: {e}"),
        }
        return;
    }
    report.state_queries += 1;
    store.answer(query).await;
}
