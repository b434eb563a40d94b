//! The viewpoint queryable: an arm-mounted camera asks the arm to take it to a pose.

use tracing::warn;
use urs_arm::Segment;
use urs_protocol::{Inbound, ViewReply, ViewRequest};

use crate::counters;
use crate::node::Bridge;

impl Bridge {
    /// Answers one view query with the arm's [`ViewReply`].
    pub(crate) async fn answer_view(&mut self, query: &urs_bus::zenoh::query::Query, key: &str) {
        let reply = self.go_to_view(query).await;
        let bytes = match urs_protocol::encode(&reply) {
            Ok(b) => b,
            Err(e) => {
                warn!("view reply not encodable: {e}");
                return;
            }
        };
        if let Err(e) = query.reply(key, bytes).await {
            warn!("answering a view request: {e}");
        }
    }

    /// Takes the arm-mounted camera to the viewpoint a query asks for (one joint move from where
    /// the arm is), unless the emergency stop is engaged or the pose is out of reach; an emergency
    /// stop during the move halts it.
    async fn go_to_view(&mut self, query: &urs_bus::zenoh::query::Query) -> ViewReply {
        let decoded = query
            .payload()
            .map(|p| urs_protocol::decode_keyed(query.key_expr().as_str(), &p.to_bytes()));
        let request = match decoded {
            Some(Ok((_, Inbound::ViewRequest(r)))) => r,
            Some(Ok((_, other))) => {
                self.counters.incr(counters::VIEWS_REFUSED);
                self.counters.incr(counters::MALFORMED);
                return self.view_reply(
                    None,
                    false,
                    format!("expected a view request, got a {:?}", other.kind()),
                    0,
                );
            }
            Some(Err(e @ urs_protocol::InboundError::Mismatch { .. })) => {
                // Another arm's request (its body and key disagree).
                self.counters.incr(counters::VIEWS_REFUSED);
                return self.view_reply(None, false, e.to_string(), 0);
            }
            Some(Err(e)) => {
                self.counters.incr(counters::VIEWS_REFUSED);
                self.counters.incr(counters::MALFORMED);
                return self.view_reply(None, false, format!("malformed view request: {e}"), 0);
            }
            None => {
                self.counters.incr(counters::VIEWS_REFUSED);
                return self.view_reply(None, false, "view request without payload".into(), 0);
            }
        };
        if request.arm != self.config.arm {
            let why = format!(
                "request for arm {}, this is {}",
                request.arm, self.config.arm
            );
            return self.refuse_view(&request, why);
        }
        if let Some(reason) = self.stop_reason() {
            return self.refuse_view(&request, format!("emergency stop engaged ({reason})"));
        }
        let target = match self
            .planner
            .solve("viewpoint", &request.camera, &self.arm.joints())
        {
            Ok(t) => t,
            Err(e) => return self.refuse_view(&request, e.to_string()),
        };
        let segment = Segment::new("viewpoint", self.arm.joints(), target, &self.planner.limits);
        let motion_ms = (segment.duration_s() * 1e3).round() as u64;
        let moved = tokio::select! {
            r = self.arm.move_joints(&segment) => r.map_err(|e| e.to_string()),
            _ = self.stop.changed() => Err("emergency stop engaged during the move".to_string()),
        };
        match moved {
            Ok(()) => {
                self.counters.incr(counters::VIEWS);
                self.view_reply(Some(&request), true, String::new(), motion_ms)
            }
            Err(why) => {
                if let Err(e) = self.arm.halt().await {
                    warn!(arm = self.config.arm, "halting the arm failed: {e}");
                }
                self.refuse_view(&request, why)
            }
        }
    }

    fn refuse_view(&self, request: &ViewRequest, why: String) -> ViewReply {
        self.counters.incr(counters::VIEWS_REFUSED);
        warn!(
            session = request.session,
            object = request.object,
            view = request.view,
            "viewpoint refused: {why}"
        );
        self.view_reply(Some(request), false, why, 0)
    }

    fn view_reply(
        &self,
        request: Option<&ViewRequest>,
        reached: bool,
        reason: String,
        motion_ms: u64,
    ) -> ViewReply {
        ViewReply {
            session: request.map_or_else(|| "unknown".into(), |r| r.session.clone()),
            arm: self.config.arm.clone(),
            object: request.map_or(0, |r| r.object),
            view: request.map_or(0, |r| r.view),
            reached,
            reason: urs_protocol::limits::clip_text(reason),
            joints: self.arm.joints(),
            motion_ms,
        }
    }
}
