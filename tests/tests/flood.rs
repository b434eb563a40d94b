//! A flood of garbage on every key kind of a cell, during real sessions (issue 14).
//!
//! The cell is [`urs_tests::attack_cell`]: a TLS router with the generated ACL, arm-bridge
//! `arm0` (simulated), consensus, the synthetic worker `worker-1`, and camera-edge `cam0`
//! running sessions of 4 objects x 2 views one after the other for as long as the flood lasts.
//! The attacker holds the legitimate certificates of the roles allowed to publish each kind
//! (`cam0`, `worker-2`, `consensus`, `arm0`, `op0`) and sends `URS_FLOOD_MESSAGES` messages
//! (default [`DEFAULT_MESSAGES`]) on each kind below, all kinds at once, puts with congestion
//! control `Block` (every message reaches the router: an observer `obs0` subscribed to the
//! cell's keys counts what the router forwarded). Each message is one of: random bytes, a valid
//! message of the kind truncated, a valid header with an absurd length prefix (2^62-odd or
//! 2^32-16 bytes), a valid message for an unknown session (or arm), a valid message of another
//! kind; on the running session's keys, views in and out of the manifest.
//!
//! | kind | certificate | key | at the router |
//! |------|-------------|-----|---------------|
//! | frames | cam0 | `session/<s>/frame/worker-1/<o>/<v>` | forwarded |
//! | re-fetch queries | worker-2 | query `session/<s>/frame/worker-2/<o>/<v>` (payload garbage) | forwarded; camera-edge answers views of its session |
//! | features | worker-2 | `session/<s>/features/worker-2/<o>/<v>` | forwarded |
//! | features for the running session's views | worker-2 | `session/<s>/features/worker-2/<o>/<v>`, valid, of another feature space (camera-edge declares `synthetic`) | forwarded; camera-edge takes none, and takes `worker-2` out of the session if it was sent the frame |
//! | rejections | worker-2 | `session/<s>/rejected/worker-2/<o>/<v>` | forwarded |
//! | acceptances | cam0 | `session/<s>/accepted/<o>/<v>` (valid ones for unknown sessions only) | forwarded |
//! | manifests | cam0 | `session/<s>/manifest` | forwarded |
//! | decisions | consensus | `session/<s>/decision` | forwarded |
//! | session errors | cam0 | `session/<s>/error` | forwarded |
//! | arm commands | arm0 | `arm/arm0/command` | forwarded |
//! | arm status | arm0 | `arm/arm0/status` | forwarded |
//! | emergency stops | op0 | `arm/arm0/estop` (never a valid stop of arm0) | forwarded |
//! | viewpoint queries | cam0 | query `arm/arm0/view`, `arm/arm9/view` | forwarded |
//! | config keys | worker-2 | `config/inference-worker/worker-2` | forwarded |
//! | bins | op0 | `bins/empty/<n>` | forwarded |
//! | worker tokens | worker-2 | liveliness `worker/worker-2/<capacity>`, declared and dropped (20 000 keys at most: [`TOKEN_KEYS`]) | capacities 1 to 64 forwarded, others (0, 4 000 000 000, random) **refused** |
//! | node tokens | consensus | liveliness `node/consensus/consensus` and `node/consensus/ghost<n>`, declared and dropped (the same) | its own key forwarded, the others **refused** |
//! | frames of another worker | worker-2 | `session/deny<n>/frame/worker-1/0/0` | **refused** |
//! | re-fetches of another worker | worker-2 | query `session/<s>/frame/worker-1/<o>/<v>` | **refused** (no reply) |
//! | another worker's token | worker-2 | liveliness `worker/worker-1/<10^6+n>` (the same) | **refused** |
//! | decisions | cam0 | `session/deny<n>/decision` | **refused** |
//! | session errors | worker-2 | `session/deny<n>/error` | **refused** |
//! | manifests | worker-2 | `session/deny<n>/manifest` | **refused** |
//! | features under another worker's name | worker-2 | `session/deny<n>/features/worker-1/0/0` | **refused** |
//! | acceptances by a worker | worker-2 | `session/deny<n>/accepted/0/0` | **refused** |
//! | bins other than emptied | op0 | `bins/full/<n>` | **refused** |
//!
//! Every session run during the flood must execute (camera-edge's report, and arm0's journal has
//! every object of it placed exactly once; the observer must see each `done` too, unless its own
//! link demonstrably lost arm statuses or the TLS race below closed a link); every node's peak resident memory (`VmHWM`,
//! sampled every 100 ms; camera-edge's until it exits) must stay under its ceiling in
//! [`CEILINGS_MIB`]; afterwards each of worker, consensus, arm-bridge and router must stop on
//! SIGINT within a second.
//!
//! Measured (`dev` profile, this loaded 2-core machine, 2026-12-16, 22 kinds):
//!
//! - default, 1 000 per kind (`URS_REQUIRE_NETNS=1 cargo test -p urs-tests --test flood --
//!   --nocapture`): passes; 22 000 messages in 0.9 s, sessions `fl1` (0.7 s) and `fl2` (0.2 s)
//!   executed, every allowed put forwarded, none of the refused; VmHWM before -> after: router
//!   22 -> 29 MiB, arm-bridge 21 -> 22, consensus 22 -> 24, worker 21 -> 22, camera-edge 24 ->
//!   27; SIGINT: worker, consensus, arm-bridge, router each stopped in 52 ms (the fixture polls
//!   every 50 ms); the test 1.8 s (4.9 s with cargo).
//! - Beyond the default (2026-12-23, same machine, `dev` profile; before, `fl3` failed at 100 000
//!   per kind after 11 s with "frame 1/1 was dispatched 5 times"):
//!   - 100 000 per kind (`URS_FLOOD_MESSAGES=100000`): sessions `fl1` to `fl31` executed (0.3 to
//!     17.6 s each, 1 973 447 of 2 200 000 messages sent by then, 149 s), then camera-edge failed
//!     `fl32` with "frame 3/1 was dispatched 5 times without an answer": worker-1's intake was
//!     saturated by the camera certificate's frames on worker-1's own frame keys (valid-looking,
//!     the same certificate as the real camera's), and the real frames were shed with them. Two
//!     causes of the earlier failure are fixed: camera-edge's token inbox shed worker-1's own
//!     token under worker-2's token flood (it now keeps the latest state per token key, per
//!     worker id: `camera-edge/src/inbox.rs` `TokenInbox`), and every churn of a token cleared a
//!     bench and charged the frames an attempt (`camera-edge/src/dispatch.rs`: a worker leaves
//!     with its last token, a departure costs it a strike and its frames no attempt, the bench
//!     outlives a departure). In one of four runs a TLS transmit thread (`tx-0`) died with an
//!     invalid-opcode trap (`dmesg`), once in the worker process and once in this test's
//!     attacker process: not diagnosed (addr2line points into `zenoh_link_tls`).
//!   - worker tokens that come and go (`URS_FLOOD_TOKENS_ALIVE=8`, 5 000 per kind): sessions
//!     `fl1` to `fl4` executed (before: `fl1` failed 0.4 s after its manifest); the run then
//!     failed the delivery check (the observer saw 2 899 of 5 000 features, 2 255 of 5 000
//!     rejections: the attacker's worker-2 link, not the cell).
//!   - valid manifests of unknown sessions (`URS_FLOOD_UNKNOWN_MANIFESTS=1`, 5 000 per kind):
//!     consensus no longer lets forged manifests hold its table (a session idle past 1 s since
//!     its manifest is shed for a new one, and a decision asked for of a session whose manifest
//!     it lacks makes it ask camera-edge for the state); but with the camera and worker
//!     certificates together the attacker runs whole forged sessions, which are decided and
//!     enter the bin memory: one forged with 1 bin fixed the memory at 1 bin, and `fl1` (2 bins)
//!     was refused ("cannot decide with the bin memory ... empty every bin") (docs/security.md).
//!   - the default run (1 000 per kind) failed its delivery check in 1 of 5 runs (the router
//!     forwarded 76 of the camera certificate's 1 000 frames: that attacker's transport was
//!     closed at the router 0.5 s in). Diagnosed 2026-12-23 with the router at
//!     `zenoh_transport=debug` (`URS_TEST_ROUTER_LOG`): "TX task failed: handshake not
//!     complete", then "Closing transport". zenoh-link-tls 1.10.2 (`unicast.rs`,
//!     `get_mut_socket`) hands one `TlsStream` to its reading and its writing task through an
//!     `UnsafeCell`, each under its own lock; rustls's `process_new_packets` (the read path)
//!     swaps the connection's state for `Err(HandshakeNotComplete)` while it works, so a write at
//!     that moment fails and the link is closed. A data race (undefined behaviour), the likely
//!     cause of the `tx-0` invalid-opcode traps too. It closed an attacker's link in 1 of 13 runs
//!     (the delivery check now says so instead of failing: the router logs link failures at
//!     debug), and can close a node's: the nodes reconnect and the protocol's re-sends cover what
//!     was in flight. Not fixable here without patching zenoh; docs/security.md.
//!   - camera-edge's outcome inboxes (256 each) queued whatever came on the session's decision,
//!     error and arm status keys, and the loop decoded it: in 1 of 12 default runs 256 forged
//!     decisions filled the inbox when the real one came, and `fl1` timed out with the arm done.
//!     Only well-formed messages about the session are queued now (`outcome::is_about`, and the
//!     same for results and manifests): 0 of 13 since.
//!   - After both (2026-12-23, a helper's evaluation running beside it): worker tokens that come
//!     and go (`URS_FLOOD_TOKENS_ALIVE=8`, 5 000 per kind): `fl1` to `fl4` executed and the
//!     delivery check passed, but the router took 2.9 s to stop on SIGINT (the 1 s bound
//!     failed; its log showed two links closed by the TLS race). 100 000 per kind: `fl1` to
//!     `fl13` executed, then `fl14` failed as `fl32` did before (worker-1's intake saturated by
//!     the camera certificate's frames), and one more `tx-0` invalid-opcode trap in `dmesg`.
//!   - With the router's close bounded at 600 ms (`urs_bus::close_within`, 2026-12-24, a clean
//!     clone's build of b0cfca1): worker tokens that come and go (`URS_FLOOD_TOKENS_ALIVE=8`,
//!     5 000 per kind), 4 runs: all passed, 1 to 7 sessions executed each, the router stopped
//!     on SIGINT in 302-452 ms.
//!   - With workers that rank their frames by the manifests they hear (9e73e61, 2026-12-24,
//!     alone on the machine): 100 000 per kind, one run: sessions `fl1` to `fl61` executed (0.3
//!     to 15.9 s each; 1 964 555 of 2 200 000 messages sent by then, 201 s in all), then `fl62`
//!     failed ("frame 2/0 was dispatched 5 times without an answer", worker-1 and the attacker's
//!     worker-2 both timing out). Before, the run failed at `fl14` or `fl32`. In the 20 s before
//!     it the router closed five TLS links ("peer closed connection without sending TLS
//!     close_notify", "Broken pipe": the known zenoh-link-tls defect, docs/security.md); a
//!     worker whose link closes and reconnects has missed the session's manifest, so that
//!     session's frames wait with the unknown ones. Not diagnosed further.
//!   - 2026-12-24 (session 12), 100 000 per kind, one change at a time, 7 runs, alone on the
//!     machine (during runs d to f the idle nodes of run c, whose test process had aborted, were
//!     still up beside it):
//!     - a. workers ask for a manifest they missed (afa2cc0): `fl1`-`fl34` executed; `fl35`
//!       failed: its frames to worker-1 went unanswered for the 7.5 s of five 1.5 s waits while
//!       the router logged TLS links failing ("tls handshake eof") and consensus's state query
//!       to camera-edge went unanswered too.
//!     - b. + retries back off (838048d, 1.5, 3, 6, 6, 6 s): `fl1`-`fl106` executed; then this
//!       test's own attacker process aborted in zenoh (`face.rs:268`, "attempt to add with
//!       overflow": see [`TOKEN_KEYS`]) after 2 068 072 messages.
//!     - c. + token keys bounded (30 000): `fl1`-`fl1584` executed (19 min); the attacker aborted
//!       the same way after 2 165 535 messages (worker-2's session holds two token kinds).
//!     - d. + 20 000: all 2 200 000 messages sent; `fl1`-`fl44` executed; the check that the
//!       observer saw every pick failed (its own link closed: the race, 5 links); arm0's
//!       journal held 44 sessions complete, 176 picks.
//!     - e. + picks checked in arm0's journal: `fl3` failed: camera-edge saw worker-1's token
//!       go while worker-1 was up (no link failure in the router's or the worker's log), and
//!       sent its frames to the attacker's benched `worker-2` until their attempts ran out.
//!       Not diagnosed: zenoh logged "Unknown token id" errors in camera-edge at the time.
//!     - f. + the arm-bridge keeps the newest waiting decision (eddd66d): all 2 200 000 sent,
//!       `fl1`-`fl64` executed, every pick once in the journal, every node under its ceiling,
//!       worker, consensus and arm-bridge stopped on SIGINT; the router did not exit within 5 s
//!       (21 links closed by the race in the run).
//!     - g. + the router exits once its session is closed (8b06d59): `fl1`-`fl53` executed;
//!       camera-edge died of SIGILL during `fl54` (`dmesg`: "traps: tx-0 ... trap invalid
//!       opcode ... in urs", the race's trap, here in camera-edge).
//!     - h. the same code as g: all 2 200 000 sent, `fl1`-`fl74` executed, every pick once,
//!       every node under its ceiling; the router now exited (status 0), but 1.56 s after
//!       SIGINT: its 600 ms close bound fired after 1.5 s, as Zenoh's close blocked the thread
//!       that polled the timeout beside it.
//!     - i. + the close on a task of its own (`urs_bus::close_within`): **passed**: 2 200 000
//!       messages in 239.5 s, 119 sessions executed, every pick once in arm0's journal (the
//!       observer missed picks of 17: its link, 16 links closed by the race); VmHWM before ->
//!       after: router 27 -> 169 MiB (ceiling 256), arm-bridge 27 -> 35, consensus 26 -> 32,
//!       worker 27 -> 30, camera-edge 31-42 per session; SIGINT: worker 55 ms, consensus 52,
//!       arm-bridge 53, router 655 ms. One passing run: the defects above (the race's links and
//!       traps, a worker's token heard to go) were not hit in it, not fixed.
//!     - Default runs (1 000 per kind) in the same hours: 1 of 11 failed before eddd66d (arm0
//!       dropped fl1's decision: 103 "too many decisions wait" warnings); after it, 2 of 17 (with 4 runs after run i)
//!       failed: once worker-1's token seen to go as in run e, once the delivery check (the
//!       router forwarded under half of one kind with no TLS race logged).
//!   - 2026-12-24 (session 13), the worker token "seen to go" diagnosed: in the failed default
//!     run of that day (1 of 12 over TLS) worker-1's log stops at 10:20:18.12, camera-edge heard
//!     its token go at 18.197 and never come back, and `dmesg` has "traps: tx-0[15905] trap
//!     invalid opcode" at 10:20:17: the worker process died of the TLS race; the trap's address
//!     is in the middle of an instruction (memory corrupted). Four more traps match earlier
//!     failed runs. The cells now run over QUIC by default (`urs_pki::Link`; docs/security.md):
//!     - default (1 000 per kind): 18 of 18 passed, each 12-13 s (the test body 2.4-3.1 s; the
//!       rest is the attacker's QUIC sessions closing after the router stopped: about 10 s).
//!     - 100 000 per kind, 2 runs: one failed `fl1` (camera-edge's transport closed: "Unable to
//!       push non droppable network message", 5 s of a full queue to the router), one executed
//!       `fl1`-`fl4` (12.6, 18.3, 27.4, 29.4 s; 1 902 621 messages sent by then) and failed `fl5`
//!       (camera-edge did not hear consensus's and arm0's node tokens within 30 s). The router's
//!       one QUIC endpoint does every link's UDP and encryption on one task: the flood saturates
//!       it where TCP's kernel-side segmentation did not. `URS_TEST_LINK=tls` runs it over TLS.
//!   - 2026-12-24 (session 14), QUIC, 100 000 per kind, 5 runs, alone on the machine; none passed
//!     whole. What ended each:
//!     1. `fl2`: the router closed worker-1's transport ("expired after 3000 milliseconds": its
//!        3 s lease), camera-edge heard worker-1 leave, and the frames went to the attacker's
//!        benched `worker-2` (back on probation, no other worker being left) until their 5
//!        attempts ran out. Since 8768dbf a worker back from the bench that has answered no
//!        frame of the session has its timeouts refunded (at most `max_attempts` per frame).
//!     2. `fl2` (before 8768dbf too): the arm executed the session at once, but its
//!        `session_complete` status and the replies to camera-edge's status queries (every 2 s,
//!        2 s timeout) did not reach camera-edge in 30 s, most likely behind the arm
//!        certificate's 100 000 statuses on the same key (not shown).
//!     3. `fl2`: camera-edge did not hear consensus's and arm0's node tokens within 30 s.
//!     4. `fl1` to `fl104` executed (fl1-fl3 in 11-28 s, most later ones in 0.2-0.4 s), then
//!        `fl105`: worker-1, its token up, answered none of its frames in 10 dispatches (the
//!        refunds of 8768dbf) and its log says nothing after `fl88`. Not diagnosed.
//!        CPU over the run (`/proc/<pid>/stat`, 160 s): this test process (the attacker and the
//!        observer) 144 s, the router 97 s, camera-edge 5.3 s, consensus 2.6 s, arm-bridge
//!        1.8 s, the worker 0.5 s. The nodes starve for input, not for CPU: the router, which
//!        shares the 2 cores with the attacker, is the bottleneck.
//!     5. The cell's processes reniced to -10 (the attacker's process at 0): `fl2`, the node
//!        tokens again (3).
//!     6. In all five, the defaults' 30 s waits and 3 s lease ended the session. On a router of
//!        its own, as a site deploys it, the attacker would not share the router's CPU; not
//!        measured here (this machine has 2 cores).
//!
//!     Then with the links' debug logs (`URS_TEST_NODE_LOG="info,zenoh=warn,zenoh_transport=debug"`):
//!     `fl1`-`fl4` executed, `fl5` failed on the node tokens as in run 3, and the log says why. The
//!     new camera-edge's link was up 6.4 s after it first tried; the router then expired it
//!     ("expired after 3000 milliseconds": nothing read from it for 3 s, keep-alives included),
//!     camera-edge reconnected, and it went the same way every ~10 s, so its liveliness
//!     subscription's history never arrived whole. A fresh client sends nothing but keep-alives;
//!     the router, behind on its QUIC endpoint, did not read them in time.
//!     With Zenoh's default lease instead (`URS_TEST_LEASE_MS=10000`: router, nodes and this
//!     test's sessions), 2 runs:
//!     - all 2 200 000 messages sent in 373 s and every one of the 323 sessions run meanwhile
//!       executed (`fl1`-`fl5` in 15-42 s, later ones in 0.2-0.9 s). The run then failed the
//!       delivery check (the observer saw 31 690 of 100 000 frames: its own link), before the
//!       memory and SIGINT checks.
//!     - `fl1` failed: "no decision within 30000 ms".
//!
//!     The 3 s lease is the product's default (`urs_bus::DEFAULT_LEASE_MS`) and was not changed:
//!     the multi-process and chaos tests were not run with another one.
//!   - 2026-12-24 (session 15), after 6a4e3fa (features and rejections keyed by their worker,
//!     camera-edge's acceptances, consensus using no other answer), with the kinds the change
//!     adds (acceptances by the camera certificate; features under worker-1's name and
//!     acceptances by a worker certificate, both refused):
//!     - default (1 000 per kind, 25 kinds): passes, 25 000 messages in 1.2 s, `fl1` executed,
//!       the test 2.9 s; the observer saw 1 008 acceptances (1 000 forged, 8 of `fl1`).
//!     - 100 000 per kind, `URS_TEST_LEASE_MS=10000`, 2 runs, both failed `fl1`:
//!       1. with one more kind, valid worker-2 features for the running session's views (since
//!          removed): camera-edge sent 4 of `fl1`'s frames to the attacker's worker-2 (worker-1
//!          slow under the flood) and took its valid answers, which are of another feature space
//!          (8-dim model `flood`), so no space covered the session: "no decision within 30000
//!          ms". A worker certificate that is sent frames can make a session undecidable this
//!          way (docs/security.md); camera-edge does not yet re-dispatch such views.
//!       2. without it: every frame of `fl1` taken from worker-1, then "no decision within 30000
//!          ms" (as run 8 of session 14, before the change). Consensus's log (the test keeps
//!          `/tmp/urs-tls-flood-<pid>` when it fails) has `fl1`'s manifest at 18.66 s and its
//!          decision at 24.34 s: consensus decided it 6 s in; the decision, and the answers to
//!          camera-edge's queries for it, did not reach camera-edge within its 30 s wait, behind
//!          the flood on the session's own keys (as session 14's run 2 with `session_complete`).
//!     - 100 000 per kind, the default 3 s lease, 1 run: `fl1` (20.5 s) and `fl2` (23.8 s)
//!       executed; `fl3` failed: "frame 3/1 was dispatched 5 times without an answer" (worker-1
//!       and the attacker's worker-2 both timing out, as in earlier sessions' runs).
//!   - 2026-12-24 (session 16), after 2aab10c (a session's feature space is declared in its
//!     manifest, or taken from the first answer camera-edge takes; a worker that answers in
//!     another is taken out of the session, its frames sent to the others): the kind "features
//!     for the running session's views" is back, and camera-edge declares `synthetic` (26
//!     kinds). Default (1 000 per kind): passes, 26 000 messages in 1.0 s, `fl1` executed in
//!     1.0 s, the test 2.8 s.
//!   - 2026-12-25 (session 19), the same code with the demo declaring its space, 100 000 per kind
//!     (2 600 000 messages), the default 3 s lease, 1 run, alone on the machine: `fl1` (18.5 s),
//!     `fl2` (30.2 s) and `fl3` (16.0 s) executed, each with the attacker's worker-2 taken out
//!     of the session for answering in another space (camera-edge's report: `wrong_space`,
//!     every frame's answer from worker-1; in session 15 this left `fl1` undecidable); then
//!     `fl4`'s camera-edge, a fresh process, exited with "no arm-bridge, consensus in cell atk
//!     after 30000 ms" (the node tokens, as session 14's runs 3 and 5), 913 422 messages sent
//!     by then, 117 s in all. Its log: `fl3` executed at 11:59:10.26, the new process cropped its
//!     8 views at 11:59:19 (9 s, starved of CPU), then heard no node token until it gave up at
//!     11:59:48, although its worker-token subscription, declared just before the wait's own
//!     liveliness subscription, received the attacker's tokens at 11:59:37: the link was up, and
//!     the node subscription's history (the router's reply to it) never came. Not tried: a
//!     liveliness `get` beside the subscription, or one subscription for both token kinds.
//!   - Then `urs_bus::wait_for_roles` also asks with a liveliness query every second while a
//!     role is missing (logged at info when the query finds them first); one run, the same
//!     settings: `fl1` (11.9 s), `fl2` (36.8 s), `fl3` (22.7 s) and `fl4`-`fl11` (0.2 s each)
//!     executed, every camera-edge heard the nodes by its subscription (the query path not
//!     taken, so this run neither shows nor refutes the change); the attacker's sends stalled at
//!     985 098 of 2 600 000 from `fl3` on; `fl12` failed: worker-1 answered none of its frames
//!     and its token went 3.8 s after the manifest, "no inference worker alive for 30000 ms".
//!   - 2026-12-25 (session 20), the same code, 100 000 per kind, 3 s lease, alone on the machine:
//!     1. `fl1`-`fl8` executed (6.8-30.4 s each, 2 451 371 messages sent by then), then `fl9`
//!        failed: worker-1 (its token up, its link not among those the router logged lost)
//!        answered none of its frames for 53 s and logged nothing after `fl7`; consensus had
//!        `fl9`'s manifest and no feature. Not diagnosed. UDP receive-buffer drops over the whole
//!        run (`RcvbufErrors`, `/proc/net/snmp`): 93, 29 of them at the router's socket: the
//!        router's one UDP socket does not overflow; its CPU is what the flood takes.
//!     2. With the cell and the attacker on separate CPUs (`URS_FLOOD_SPLIT_CPUS=1`: cpuset
//!        groups, the router and the nodes on CPU 0, this process on CPU 1, as separate hosts
//!        would have it): `fl1`-`fl7` executed in 6.4-14.4 s each (2 149 456 messages sent by
//!        then, 60 s: twice the rate of run 1; the router used 41.5 s of CPU 0 in that time),
//!        then `fl8`'s fresh camera-edge did not hear the node tokens in 30 s, its liveliness
//!        queries ending on "Didn't receive DeclareFinal ... Timeout(10s)". The cause, found
//!        with no flood at all: the consensus certificate's node tokens. The ACL allowed it
//!        `node/consensus/*`, and Zenoh answers a new subscriber (or query) with one declaration
//!        per key holding a token; after 20 000 keys declared by one consensus certificate a
//!        fresh client's query of `node/*/*` took 10 s and missed a quarter of them, and its
//!        `wait_for_roles` ran out twice at 60 s. Now the ACL binds consensus's, a recorder's
//!        and an arm-bridge's presence to their own id (one key: consensus and the recorder take
//!        `--id`), a worker's to one key per capacity (1 to 64, the worker clamps what it
//!        announces), and the wait watches each role's own keys (`tests/tests/token_flood.rs`,
//!        which fails on the old ACL: 6 004 keys heard).
//!   - After that fix (7a8b087), 100 000 per kind, 3 s lease, alone on the machine, 7 runs:
//!     - attacker sharing the cores (as before), 4 runs: 2 **passed** whole (209 and 187
//!       sessions executed, the first ones in 6-16 s, the rest in 0.3-0.5 s once the 2 600 000
//!       messages were out; VmHWM after: router 145 and 100 MiB of its 256 ceiling, arm-bridge
//!       39-40, consensus 39, worker 31, camera-edge at most 41; SIGINT: worker, consensus and
//!       arm-bridge 52-55 ms, router 654-655 ms; the test 170 and 132 s). The other 2 executed
//!       every session (195 and 183) with every pick once in arm0's journal, and failed only
//!       the observer's check: it missed the `done` of `fl2` (and `fl5`) while it also lost
//!       19 % of the arm statuses on the bus (80 877 of 100 000 seen): its own link, as the
//!       delivery check already allows. That check now allows it too when the observer
//!       demonstrably lost arm statuses (fewer seen than the attacker alone sent); the journal
//!       stays the word on every pick.
//!     - `URS_FLOOD_SPLIT_CPUS=1`, 3 runs: 1 **passed** whole (85 sessions, the first five in
//!       5.7-21.9 s; 93 s; router 29 -> 106 MiB, arm-bridge 35, consensus 33, worker 30,
//!       camera-edge at most 33; SIGINT as above). 2 failed:
//!       1. `fl3`: "no session_complete from the arm-bridge within 30000 ms". The arm-bridge
//!          had not yet got `fl3`'s manifest ("too many recovery queries in flight"), and the
//!          consensus certificate's decisions on `fl3`'s own key filled its 64 decisions waiting
//!          for a manifest: the real one was dropped ("too many decisions wait for their
//!          manifest; dropped"). Asking consensus for it again once the manifest came failed
//!          too: the bridge's 16 recovery queries in flight were all asking for the manifests of
//!          the forged decisions' unknown sessions. The bridge now keeps separate slots for
//!          those (`arm-bridge/src/recover.rs`, `Ask::Stranger`), so a session whose manifest it
//!          has can always be asked for.
//!       2. `fl2`: the fresh camera-edge's wait for the nodes ran out again, its subscriptions'
//!          and queries' interests never answered by the router ("Didn't receive DeclareFinal
//!          ... Timeout(10s)") although each role's token history is now one key. Not
//!          diagnosed: the router, with the attacker on a CPU of its own sending at twice the
//!          rate of the shared runs, left the new client's declarations unprocessed for 30 s.
//!     - With the arm-bridge's separate recovery slots, `URS_FLOOD_SPLIT_CPUS=1`, 2 runs: both
//!       **passed** whole (167 and 130 sessions, the first five in 5.6-9.7 s each; 122 and 115 s;
//!       VmHWM after: router 108 and 111 MiB, arm-bridge 33, consensus 33-34, worker 30-32,
//!       camera-edge at most 34; SIGINT: worker, consensus and arm-bridge 51-52 ms, router
//!       654-657 ms).
//!     - The same code (2355103, its clean clone's CI passed), 3 more runs: with the attacker
//!       sharing the cores, 2 of 2 **passed** whole (118 and 159 sessions; 120 and 121 s; router
//!       103 and 101 MiB, arm-bridge 39-40, consensus 38-48, worker 30; SIGINT 52-54 ms, router
//!       654-655 ms); split, 1 run executed all 91 sessions, every pick once in arm0's journal,
//!       and failed the observer's check: it missed a `done` of `fl2` while it had seen every
//!       message the attacker sent (no loss shown on any kind). Not diagnosed: whether arm0's
//!       status for that pick was never published, or the router dropped it for the observer
//!       alone (camera-edge had its `session_complete`).
#![allow(clippy::unwrap_used)] // test helpers outside #[test] functions may panic

use std::collections::{BTreeMap, HashSet, VecDeque};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{Duration, Instant};

use urs_bus::publish_bytes;
use urs_bus::zenoh::sample::SampleKind;
use urs_bus::zenoh::Session;
use urs_pki::Role;
use urs_protocol::{
    encode, ArmCommand, ArmState, ArmStatus, Assignment, ClusteringSpec, Decision, EStop,
    ErrorCode, Features, Frame, FrameRejected, Inbound, Key, Message, MessageKind, Method,
    NodeConfig, ObjectSpec, Pose, SessionError, SessionManifest, ViewAccepted, ViewRequest,
};
use urs_tests::attack_cell::{vm_hwm_kib, AttackCell, CELL};
use urs_tests::cpu_split::CpuSplit;

/// Messages per kind when `URS_FLOOD_MESSAGES` is not set: sized so the test takes at most
/// ~45 s in CI on a loaded 2-core machine.
const DEFAULT_MESSAGES: u64 = 1_000;

/// Peak resident memory allowed to each node, MiB (debug build; measured figures in the module
/// documentation).
const CEILINGS_MIB: &[(&str, u64)] = &[
    ("router", 256),
    ("arm-bridge", 192),
    ("consensus", 256),
    ("worker", 256),
    ("camera", 384),
];

/// How long one session may take under the flood.
const SESSION: Duration = Duration::from_secs(60);

/// Queries in flight per kind, and how long each waits for replies.
const QUERIES_IN_FLIGHT: usize = 256;
const QUERY_TIMEOUT: Duration = Duration::from_millis(300);

/// Liveliness tokens a kind keeps declared at once (the oldest is dropped: undeclared):
/// `URS_FLOOD_TOKENS_ALIVE`, default all of them. A worker token that comes and goes (e.g. 8)
/// fails the session today: see the module documentation.
fn tokens_alive() -> usize {
    std::env::var("URS_FLOOD_TOKENS_ALIVE")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(usize::MAX)
}

/// Distinct keys a token kind declares on (so at most twice as many key expressions per attacker
/// session: `worker-2`'s has two token kinds): zenoh 1.10.2 gives each key expression a client declares a 16-bit id, found by a
/// linear scan from 1 and never freed when the token is dropped (`Face::get_next_local_id`), so
/// one client session that declares 65 535 distinct keys panics (add with overflow). Measured
/// here: a client declaring and dropping tokens on new keys, one alive at a time, slowed to a
/// stall after 60 000 (not done after 300 s). The limit is the attacker's own session's; the
/// token kinds still declare `URS_FLOOD_MESSAGES` tokens each.
const TOKEN_KEYS: u64 = 20_000;

/// splitmix64: the flood is the same for a given count.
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
    fn bytes(&mut self, max: u64) -> Vec<u8> {
        let n = self.below(max + 1);
        (0..n).map(|_| self.next() as u8).collect()
    }
}

/// Who sends a kind.
#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Who {
    Camera,
    Worker2,
    Consensus,
    Arm,
    Operator,
}

/// One message of the flood.
enum Op {
    Put(String, Vec<u8>),
    Query(String, Vec<u8>),
    Token(String),
}

/// What the generators know: the running session and its objects.
#[derive(Clone)]
struct Ctx {
    session: Arc<RwLock<String>>,
    objects: u32,
    png: Arc<Vec<u8>>,
}

impl Ctx {
    fn current(&self) -> String {
        self.session.read().unwrap().clone()
    }
}

type Gen = fn(&Ctx, u64, &mut Rng) -> Op;

/// A key kind of the flood.
struct Kind {
    name: &'static str,
    who: Who,
    /// The ACL refuses it at the router.
    refused: bool,
    gen: Gen,
}

fn pose() -> Pose {
    Pose {
        x_m: 0.3,
        y_m: 0.1,
        z_m: 0.2,
        yaw_rad: 0.0,
    }
}

fn key(k: Key) -> String {
    k.to_string()
}

fn unknown(i: u64) -> String {
    format!("u{i}")
}

/// A body for a kind: by `i % 6`, random bytes, `valid_real` truncated, an absurd length prefix
/// (u64 or u32), `valid_unknown` whole, a valid message of another kind.
fn body(
    kind: MessageKind,
    i: u64,
    rng: &mut Rng,
    valid_real: Vec<u8>,
    valid_unknown: Vec<u8>,
) -> Vec<u8> {
    let header = || {
        let mut b = b"URS".to_vec();
        b.push(urs_protocol::FORMAT_VERSION);
        b.push(kind as u8);
        b
    };
    match i % 6 {
        0 => rng.bytes(64),
        1 => {
            let n = rng.below(valid_real.len() as u64) as usize;
            valid_real[..n].to_vec()
        }
        2 => {
            let mut b = header();
            b.push(253);
            b.extend_from_slice(&((1u64 << 62) | rng.next()).to_le_bytes());
            b.extend_from_slice(&rng.bytes(16));
            b
        }
        3 => {
            let mut b = header();
            b.push(252);
            b.extend_from_slice(&0xFFFF_FFF0u32.to_le_bytes());
            b.extend_from_slice(&rng.bytes(16));
            b
        }
        4 => valid_unknown,
        _ => {
            if kind == MessageKind::ViewRequest {
                enc(&node_config("worker-2"))
            } else {
                enc(&view_request(&unknown(i), "arm9"))
            }
        }
    }
}

fn enc<M: Message>(m: &M) -> Vec<u8> {
    encode(m).expect("a valid flood message encodes")
}

fn manifest(session: &str) -> SessionManifest {
    SessionManifest {
        session: session.into(),
        cell: CELL.into(),
        created_ns: 1,
        source: "flood".into(),
        bins: 1,
        seed: 1,
        clustering: ClusteringSpec::default(),
        objects: vec![ObjectSpec {
            id: 0,
            views: 1,
            pose: pose(),
            label: None,
        }],
        feature_space: None,
    }
}

fn frame(ctx: &Ctx, session: &str, object: u32, view: u32) -> Frame {
    urs_tests::messages::png_frame(session, object, view, &ctx.png)
}

fn features(session: &str, object: u32, view: u32) -> Features {
    Features {
        session: session.into(),
        object,
        view,
        model_id: "flood".into(),
        model_sha256: "00".into(),
        dim: 8,
        values: vec![0.5; 8],
        worker: "worker-2".into(),
        capture_ns: 1,
        compute_us: 1,
    }
}

/// Camera-edge's word that worker-2's answer was taken for a view.
fn accepted(session: &str, object: u32, view: u32) -> ViewAccepted {
    urs_tests::messages::accepted(session, object, view, "worker-2")
}

fn rejected(session: &str, object: u32, view: u32) -> FrameRejected {
    FrameRejected {
        session: session.into(),
        object,
        view,
        worker: "worker-2".into(),
        reason: "flood".into(),
    }
}

fn decision(session: &str) -> Decision {
    Decision {
        memory: None,
        session: session.into(),
        cell: CELL.into(),
        method: Method::SingleView,
        clustering: ClusteringSpec::default(),
        bins: 1,
        seed: 1,
        model_sha256: "00".into(),
        features_used: 1,
        assignments: vec![Assignment {
            object: 0,
            bin: 0,
            confidence: 1.0,
        }],
    }
}

fn session_error(session: &str) -> SessionError {
    SessionError {
        session: session.into(),
        cell: CELL.into(),
        stage: "flood".into(),
        code: ErrorCode::Timeout,
        reason: "flood".into(),
        missing: Vec::new(),
    }
}

fn arm_command(session: &str) -> ArmCommand {
    ArmCommand {
        session: session.into(),
        arm: "arm0".into(),
        seq: 0,
        object: 0,
        bin: 0,
        pick: pose(),
        place: pose(),
        joints: Vec::new(),
        motion_ms: 1,
    }
}

fn arm_status(session: &str, state: ArmState) -> ArmStatus {
    ArmStatus {
        session: session.into(),
        arm: "arm0".into(),
        seq: 0,
        object: 0,
        state,
        sim_time_ms: 0,
        detail: String::new(),
        joints: [0.0; 6],
    }
}

fn estop(arm: &str, engaged: bool) -> EStop {
    EStop {
        arm: arm.into(),
        engaged,
        reason: "flood".into(),
        sent_ns: 1,
    }
}

fn view_request(session: &str, arm: &str) -> ViewRequest {
    ViewRequest {
        session: session.into(),
        arm: arm.into(),
        object: 0,
        view: 0,
        camera: pose(),
    }
}

fn node_config(id: &str) -> NodeConfig {
    NodeConfig {
        cell: CELL.into(),
        role: "inference-worker".into(),
        id: id.into(),
        started_ns: 1,
        version: "flood".into(),
        config_json: "{}".into(),
    }
}

/// The running session (4 of 6 messages) or an unknown one, and a view in or out of it.
fn target(ctx: &Ctx, i: u64, rng: &mut Rng) -> (String, u32, u32) {
    let session = if i % 6 == 4 {
        unknown(i)
    } else {
        ctx.current()
    };
    let object = rng.below(u64::from(ctx.objects) * 4) as u32;
    let view = rng.below(4) as u32;
    (session, object, view)
}

fn kinds() -> Vec<Kind> {
    vec![
        Kind {
            name: "frames",
            who: Who::Camera,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, o, v) = target(ctx, i, rng);
                let k = key(Key::Frame {
                    cell: CELL.into(),
                    session: s.clone(),
                    worker: "worker-1".into(),
                    object: o,
                    view: v,
                });
                let real = enc(&frame(ctx, &ctx.current(), o, v));
                let b = body(MessageKind::Frame, i, rng, real, enc(&frame(ctx, &s, o, v)));
                Op::Put(k, b)
            },
        },
        Kind {
            name: "re-fetch queries",
            who: Who::Worker2,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, o, v) = target(ctx, i, rng);
                let k = key(Key::Frame {
                    cell: CELL.into(),
                    session: s,
                    worker: "worker-2".into(),
                    object: o,
                    view: v,
                });
                Op::Query(k, rng.bytes(32))
            },
        },
        Kind {
            name: "features",
            who: Who::Worker2,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, o, v) = target(ctx, i, rng);
                let k = key(Key::Features {
                    cell: CELL.into(),
                    session: s.clone(),
                    worker: Some("worker-2".into()),
                    object: o,
                    view: v,
                });
                let real = enc(&features(&ctx.current(), o, v));
                Op::Put(
                    k,
                    body(
                        MessageKind::Features,
                        i,
                        rng,
                        real,
                        enc(&features(&s, o, v)),
                    ),
                )
            },
        },
        Kind {
            name: "rejections",
            who: Who::Worker2,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, o, v) = target(ctx, i, rng);
                let k = key(Key::FrameRejected {
                    cell: CELL.into(),
                    session: s.clone(),
                    worker: Some("worker-2".into()),
                    object: o,
                    view: v,
                });
                let real = enc(&rejected(&ctx.current(), o, v));
                let b = body(
                    MessageKind::FrameRejected,
                    i,
                    rng,
                    real,
                    enc(&rejected(&s, o, v)),
                );
                Op::Put(k, b)
            },
        },
        Kind {
            name: "features for the running session's views",
            who: Who::Worker2,
            refused: false,
            gen: |ctx, i, _| {
                let s = ctx.current();
                let (o, v) = ((i % u64::from(ctx.objects)) as u32, ((i / 7) % 2) as u32);
                let k = key(Key::Features {
                    cell: CELL.into(),
                    session: s.clone(),
                    worker: Some("worker-2".into()),
                    object: o,
                    view: v,
                });
                Op::Put(k, enc(&features(&s, o, v)))
            },
        },
        Kind {
            name: "acceptances",
            who: Who::Camera,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, o, v) = target(ctx, i, rng);
                let k = key(Key::Accepted {
                    cell: CELL.into(),
                    session: s.clone(),
                    object: o,
                    view: v,
                });
                let real = enc(&accepted(&ctx.current(), o, v));
                let b = body(
                    MessageKind::Accepted,
                    i,
                    rng,
                    real,
                    enc(&accepted(&s, o, v)),
                );
                Op::Put(k, b)
            },
        },
        Kind {
            name: "manifests",
            who: Who::Camera,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, _, _) = target(ctx, i, rng);
                let k = key(Key::Manifest {
                    cell: CELL.into(),
                    session: s.clone(),
                });
                let real = enc(&manifest(&ctx.current()));
                if i % 6 == 4 && !unknown_manifests() {
                    // Valid manifests of unknown sessions fill consensus's table: see the
                    // module documentation.
                    return Op::Put(k, rng.bytes(64));
                }
                Op::Put(
                    k,
                    body(MessageKind::Manifest, i, rng, real, enc(&manifest(&s))),
                )
            },
        },
        Kind {
            name: "decisions",
            who: Who::Consensus,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, _, _) = target(ctx, i, rng);
                let k = key(Key::Decision {
                    cell: CELL.into(),
                    session: s.clone(),
                });
                let real = enc(&decision(&ctx.current()));
                Op::Put(
                    k,
                    body(MessageKind::Decision, i, rng, real, enc(&decision(&s))),
                )
            },
        },
        Kind {
            name: "session errors",
            who: Who::Camera,
            refused: false,
            gen: |ctx, i, rng| {
                let (s, _, _) = target(ctx, i, rng);
                let k = key(Key::SessionError {
                    cell: CELL.into(),
                    session: s.clone(),
                });
                let real = enc(&session_error(&ctx.current()));
                let b = body(
                    MessageKind::SessionError,
                    i,
                    rng,
                    real,
                    enc(&session_error(&s)),
                );
                Op::Put(k, b)
            },
        },
        Kind {
            name: "arm commands",
            who: Who::Arm,
            refused: false,
            gen: |ctx, i, rng| {
                let k = key(Key::ArmCommand {
                    cell: CELL.into(),
                    arm: "arm0".into(),
                });
                let real = enc(&arm_command(&ctx.current()));
                let b = body(
                    MessageKind::ArmCommand,
                    i,
                    rng,
                    real,
                    enc(&arm_command(&unknown(i))),
                );
                Op::Put(k, b)
            },
        },
        Kind {
            name: "arm status",
            who: Who::Arm,
            refused: false,
            gen: |ctx, i, rng| {
                let k = key(Key::ArmStatus {
                    cell: CELL.into(),
                    arm: "arm0".into(),
                });
                let real = enc(&arm_status(&ctx.current(), ArmState::SessionComplete));
                let state = if i % 12 == 4 {
                    ArmState::SessionComplete
                } else {
                    ArmState::Done
                };
                let b = body(
                    MessageKind::ArmStatus,
                    i,
                    rng,
                    real,
                    enc(&arm_status(&unknown(i), state)),
                );
                Op::Put(k, b)
            },
        },
        Kind {
            name: "emergency stops",
            who: Who::Operator,
            refused: false,
            gen: |_, i, rng| {
                // Another arm's stop on arm0's key (refused: body and key disagree) or on its own
                // key; arm0's own stop only truncated (never decodable).
                let arm = if i % 12 == 4 { "arm9" } else { "arm0" };
                let k = key(Key::EStop {
                    cell: CELL.into(),
                    arm: arm.into(),
                });
                let real = enc(&estop("arm0", true));
                Op::Put(
                    k,
                    body(MessageKind::EStop, i, rng, real, enc(&estop("arm9", true))),
                )
            },
        },
        Kind {
            name: "viewpoint queries",
            who: Who::Camera,
            refused: false,
            gen: |_, i, rng| {
                let arm = if i % 2 == 0 { "arm0" } else { "arm9" };
                let k = key(Key::ArmView {
                    cell: CELL.into(),
                    arm: arm.into(),
                });
                let real = enc(&view_request("u", "arm0"));
                let b = body(
                    MessageKind::ViewRequest,
                    i,
                    rng,
                    real,
                    enc(&view_request(&unknown(i), arm)),
                );
                Op::Query(k, b)
            },
        },
        Kind {
            name: "config keys",
            who: Who::Worker2,
            refused: false,
            gen: |_, i, rng| {
                let k = key(Key::NodeConfig {
                    cell: CELL.into(),
                    role: "inference-worker".into(),
                    id: "worker-2".into(),
                });
                let real = enc(&node_config("worker-2"));
                let b = body(
                    MessageKind::NodeConfig,
                    i,
                    rng,
                    real,
                    enc(&node_config("worker-1")),
                );
                Op::Put(k, b)
            },
        },
        Kind {
            name: "bins",
            who: Who::Operator,
            refused: false,
            gen: |_, i, rng| Op::Put(format!("urs/{CELL}/bins/empty/{}", i % 300), rng.bytes(64)),
        },
        Kind {
            name: "worker tokens",
            who: Who::Worker2,
            refused: false,
            gen: |_, i, _| {
                // Allowed: 1 to 64 (one key each); refused: anything else.
                let capacity = match i % 4 {
                    0 => 0,
                    1 => 4_000_000_000,
                    2 => 1 + (i % 64) as u32,
                    // Distinct for each i below TOKEN_KEYS, as random as before.
                    _ => (Rng(i % TOKEN_KEYS).next() as u32).max(65),
                };
                Op::Token(key(Key::Worker {
                    cell: CELL.into(),
                    worker: "worker-2".into(),
                    capacity,
                }))
            },
        },
        Kind {
            name: "node tokens",
            who: Who::Consensus,
            refused: false,
            gen: |_, i, _| {
                // Its own key (allowed: one key however many tokens), or any other (refused).
                let id = if i % 2 == 0 {
                    "consensus".to_string()
                } else {
                    format!("ghost{}", i % TOKEN_KEYS)
                };
                Op::Token(key(Key::Node {
                    cell: CELL.into(),
                    role: "consensus".into(),
                    id,
                }))
            },
        },
        Kind {
            name: "frames of another worker",
            who: Who::Worker2,
            refused: true,
            gen: |ctx, i, rng| {
                let k = format!("urs/{CELL}/session/deny{i}/frame/worker-1/0/0");
                let b = body(
                    MessageKind::Frame,
                    i,
                    rng,
                    enc(&frame(ctx, "deny", 0, 0)),
                    enc(&frame(ctx, &format!("deny{i}"), 0, 0)),
                );
                Op::Put(k, b)
            },
        },
        Kind {
            name: "re-fetches of another worker",
            who: Who::Worker2,
            refused: true,
            gen: |ctx, i, rng| {
                let (_, o, v) = target(ctx, i, rng);
                let k = key(Key::Frame {
                    cell: CELL.into(),
                    session: ctx.current(),
                    worker: "worker-1".into(),
                    object: o % ctx.objects,
                    view: v % 2,
                });
                Op::Query(k, Vec::new())
            },
        },
        Kind {
            name: "another worker's token",
            who: Who::Worker2,
            refused: true,
            gen: |_, i, _| {
                Op::Token(key(Key::Worker {
                    cell: CELL.into(),
                    worker: "worker-1".into(),
                    capacity: 1_000_000 + (i % TOKEN_KEYS) as u32,
                }))
            },
        },
        Kind {
            name: "decisions by the camera",
            who: Who::Camera,
            refused: true,
            gen: |_, i, _| {
                let s = format!("deny{i}");
                Op::Put(
                    format!("urs/{CELL}/session/{s}/decision"),
                    enc(&decision(&s)),
                )
            },
        },
        Kind {
            name: "session errors by a worker",
            who: Who::Worker2,
            refused: true,
            gen: |_, i, _| {
                let s = format!("deny{i}");
                Op::Put(
                    format!("urs/{CELL}/session/{s}/error"),
                    enc(&session_error(&s)),
                )
            },
        },
        Kind {
            name: "manifests by a worker",
            who: Who::Worker2,
            refused: true,
            gen: |_, i, _| {
                let s = format!("deny{i}");
                Op::Put(
                    format!("urs/{CELL}/session/{s}/manifest"),
                    enc(&manifest(&s)),
                )
            },
        },
        Kind {
            name: "features under another worker's name",
            who: Who::Worker2,
            refused: true,
            gen: |_, i, _| {
                let s = format!("deny{i}");
                let mut f = features(&s, 0, 0);
                f.worker = "worker-1".into();
                Op::Put(
                    format!("urs/{CELL}/session/{s}/features/worker-1/0/0"),
                    enc(&f),
                )
            },
        },
        Kind {
            name: "acceptances by a worker",
            who: Who::Worker2,
            refused: true,
            gen: |_, i, _| {
                let s = format!("deny{i}");
                Op::Put(
                    format!("urs/{CELL}/session/{s}/accepted/0/0"),
                    enc(&accepted(&s, 0, 0)),
                )
            },
        },
        Kind {
            name: "bins other than emptied",
            who: Who::Operator,
            refused: true,
            gen: |_, i, rng| Op::Put(format!("urs/{CELL}/bins/full/{i}"), rng.bytes(16)),
        },
    ]
}

/// What a kind's sender did.
#[derive(Default)]
struct Sent {
    ops: AtomicU64,
    replies: AtomicU64,
}

/// Sends `n` messages of `kind` from `session`.
async fn flood(session: Session, kind: &'static Kind, ctx: Ctx, n: u64, sent: Arc<Sent>) {
    let seed = kind.name.bytes().fold(0x5EED_u64, |h, b| {
        h.wrapping_mul(31).wrapping_add(u64::from(b))
    });
    let mut rng = Rng(seed);
    let permits = Arc::new(tokio::sync::Semaphore::new(QUERIES_IN_FLIGHT));
    let mut tokens = VecDeque::new();
    let alive = tokens_alive();
    for i in 0..n {
        match (kind.gen)(&ctx, i, &mut rng) {
            Op::Put(k, b) => publish_bytes(&session, &k, b).await.unwrap(),
            Op::Query(k, payload) => {
                let permit = permits.clone().acquire_owned().await.unwrap();
                let replies = session
                    .get(&k)
                    .payload(payload)
                    .timeout(QUERY_TIMEOUT)
                    .await
                    .unwrap();
                let sent = sent.clone();
                tokio::spawn(async move {
                    while let Ok(r) = replies.recv_async().await {
                        if r.result().is_ok() {
                            sent.replies.fetch_add(1, Ordering::Relaxed);
                        }
                    }
                    drop(permit);
                });
            }
            Op::Token(k) => {
                tokens.push_back(session.liveliness().declare_token(&k).await.unwrap());
                if tokens.len() > alive {
                    tokens.pop_front();
                }
            }
        }
        sent.ops.fetch_add(1, Ordering::Relaxed);
        if i % 64 == 63 {
            tokio::task::yield_now().await;
        }
    }
    // Every query answered or timed out.
    let _ = permits.acquire_many(QUERIES_IN_FLIGHT as u32).await;
}

/// What the observer (`obs0`, subscribed to `urs/<cell>/**`) saw.
#[derive(Default)]
struct Seen {
    /// Samples per class of key.
    by_class: BTreeMap<&'static str, u64>,
    /// (session, object) arm0 reported done.
    done: HashSet<(String, u32)>,
}

fn class(key: &str) -> &'static str {
    if key.contains("/session/deny") || key.contains("/bins/full/") {
        return "refused";
    }
    if key.contains("/bins/empty/") {
        return "bins";
    }
    match Key::parse(key) {
        Ok(Key::Frame { .. }) => "frames",
        Ok(Key::Features { .. }) => "features",
        Ok(Key::FrameRejected { .. }) => "rejections",
        Ok(Key::Accepted { .. }) => "acceptances",
        Ok(Key::Manifest { .. }) => "manifests",
        Ok(Key::Decision { .. }) => "decisions",
        Ok(Key::SessionError { .. }) => "session errors",
        Ok(Key::ArmCommand { .. }) => "arm commands",
        Ok(Key::ArmStatus { .. }) => "arm status",
        Ok(Key::EStop { .. }) => "emergency stops",
        Ok(Key::NodeConfig { .. }) => "config keys",
        Ok(Key::Worker {
            worker, capacity, ..
        }) if worker == "worker-1" && capacity >= 1_000_000 => "refused",
        Ok(Key::Worker { capacity, .. })
            if !(1..=urs_protocol::limits::MAX_WORKER_CAPACITY).contains(&capacity) =>
        {
            "refused"
        }
        Ok(Key::Worker { .. }) => "worker tokens",
        Ok(Key::Node { role, id, .. }) if role == "consensus" && id != "consensus" => "refused",
        Ok(Key::Node { .. }) => "node tokens",
        _ => "other",
    }
}

/// Peak resident memory of each node, sampled every 100 ms: (first, last) KiB.
type Peaks = Arc<Mutex<BTreeMap<String, (u64, u64)>>>;

fn sampler(
    pids: Arc<Mutex<Vec<(String, u32)>>>,
    stop: Arc<AtomicBool>,
) -> (Peaks, std::thread::JoinHandle<()>) {
    let peaks: Peaks = Arc::default();
    let p = peaks.clone();
    let handle = std::thread::spawn(move || {
        while !stop.load(Ordering::Relaxed) {
            let list = pids.lock().unwrap().clone();
            for (name, pid) in list {
                if let Some(kib) = vm_hwm_kib(pid) {
                    let mut peaks = p.lock().unwrap();
                    let e = peaks.entry(name).or_insert((kib, kib));
                    e.1 = e.1.max(kib);
                }
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    });
    (peaks, handle)
}

/// `URS_FLOOD_UNKNOWN_MANIFESTS=1`: the manifests kind includes valid manifests of unknown
/// sessions (which fail the session today: see the module documentation).
fn unknown_manifests() -> bool {
    static ON: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *ON.get_or_init(|| std::env::var("URS_FLOOD_UNKNOWN_MANIFESTS").is_ok_and(|v| v == "1"))
}

/// `URS_FLOOD_SPLIT_CPUS=1`: the cell (router and nodes) and this process (the attacker, and the
/// observer with it) run on disjoint CPUs ([`CpuSplit`]), as they would on separate hosts; the
/// test fails if this machine cannot.
fn split_cpus() -> Option<CpuSplit> {
    if !std::env::var("URS_FLOOD_SPLIT_CPUS").is_ok_and(|v| v == "1") {
        return None;
    }
    let split = CpuSplit::new("flood").unwrap_or_else(|e| panic!("URS_FLOOD_SPLIT_CPUS=1: {e}"));
    eprintln!(
        "CPUs split: the cell on {}, the attacker and the observer on {}",
        split.cell_cpus, split.attacker_cpus
    );
    Some(split)
}

/// User and system CPU time of process `pid` so far, seconds (0 if unreadable): `/proc/<pid>/stat`
/// fields 14 and 15, in Linux's fixed user-space tick of 1/100 s.
fn cpu_seconds(pid: u32) -> f64 {
    let Ok(stat) = std::fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0.0;
    };
    // The command name (field 2) may hold spaces: count from its closing parenthesis.
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return 0.0;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| f.get(i).and_then(|v| v.parse::<u64>().ok()).unwrap_or(0);
    // `rest` starts at field 3 (state): utime is field 14, stime 15.
    (ticks(11) + ticks(12)) as f64 / 100.0
}

fn messages() -> u64 {
    std::env::var("URS_FLOOD_MESSAGES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(DEFAULT_MESSAGES)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_flood_of_garbage_on_every_key_kind_neither_stops_sessions_nor_grows_memory() {
    let n = messages();
    let started = Instant::now();
    let mut cell = AttackCell::start("flood", &[]);
    let router = cell.tls.take("router");
    let pids = Arc::new(Mutex::new(vec![
        ("router".to_string(), router.child.id()),
        ("arm-bridge".to_string(), cell.pid("arm-bridge")),
        ("consensus".to_string(), cell.pid("consensus")),
        ("worker".to_string(), cell.pid("worker")),
    ]));
    let split = split_cpus();
    if let Some(split) = &split {
        for (_, pid) in pids.lock().unwrap().iter() {
            split.place_cell(*pid).unwrap();
        }
        split.place_self_as_attacker().unwrap();
    }
    let stop_sampling = Arc::new(AtomicBool::new(false));
    let (peaks, sampling) = sampler(pids.clone(), stop_sampling.clone());

    // The observer: what the router forwarded, and what arm0 reported done.
    let observer = cell.tls.client(CELL, Role::Observer, "obs0").await;
    let seen = Arc::new(Mutex::new(Seen::default()));
    let _puts = {
        let seen = seen.clone();
        observer
            .declare_subscriber(format!("urs/{CELL}/**"))
            .callback(move |s| {
                let k = s.key_expr().as_str();
                let c = class(k);
                let mut seen = seen.lock().unwrap();
                *seen.by_class.entry(c).or_default() += 1;
                if c == "arm status" {
                    let bytes = s.payload().to_bytes();
                    if let Ok((_, Inbound::ArmStatus(st))) = urs_protocol::decode_keyed(k, &bytes) {
                        if st.state == ArmState::Done {
                            seen.done.insert((st.session, st.object));
                        }
                    }
                }
            })
            .await
            .unwrap()
    };
    let _tokens = {
        let seen = seen.clone();
        observer
            .liveliness()
            .declare_subscriber(format!("urs/{CELL}/**"))
            .callback(move |s| {
                if s.kind() == SampleKind::Put {
                    let c = class(s.key_expr().as_str());
                    *seen.lock().unwrap().by_class.entry(c).or_default() += 1;
                }
            })
            .await
            .unwrap()
    };

    let mut sessions = BTreeMap::new();
    for (who, role, id) in [
        (Who::Camera, Role::Camera, "cam0"),
        (Who::Worker2, Role::Worker, "worker-2"),
        (Who::Consensus, Role::Consensus, "consensus"),
        (Who::Arm, Role::Arm, "arm0"),
        (Who::Operator, Role::Operator, "op0"),
    ] {
        sessions.insert(who as u8, cell.tls.client(CELL, role, id).await);
    }
    let png = {
        let img = image::GrayImage::new(8, 8);
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    };
    let ctx = Ctx {
        session: Arc::new(RwLock::new("fl1".into())),
        objects: cell.objects as u32,
        png: Arc::new(png),
    };
    let kinds: &'static [Kind] = Vec::leak(kinds());
    let before: BTreeMap<String, (u64, u64)> = peaks.lock().unwrap().clone();

    // The flood, every kind at once, and sessions one after the other until it is over.
    let flood_started = Instant::now();
    let mut senders = Vec::new();
    let mut sent = Vec::new();
    for kind in kinds {
        let s = Arc::new(Sent::default());
        sent.push(s.clone());
        senders.push(tokio::spawn(flood(
            sessions[&(kind.who as u8)].clone(),
            kind,
            ctx.clone(),
            n,
            s,
        )));
    }
    let mut runs = Vec::new();
    for k in 1.. {
        let sid = format!("fl{k}");
        *ctx.session.write().unwrap() = sid.clone();
        // The session's feature space declared, as a site would: the flood's valid features
        // for the session's views (another space) are never an answer.
        cell.start_camera(
            &sid,
            &["--ack-timeout-ms", "1500", "--feature-space", "synthetic"],
        );
        if let Some(split) = &split {
            split.place_cell(cell.pid("camera")).unwrap();
        }
        pids.lock()
            .unwrap()
            .push((format!("camera {sid}"), cell.pid("camera")));
        let run = tokio::task::block_in_place(|| cell.finish_camera(SESSION));
        let flooding = senders.iter().any(|s| !s.is_finished());
        assert!(
            run.executed(),
            "session {sid} did not execute under the flood: {:?} {} after {:?}\n--- camera\n{}\n--- worker\n{}\n--- consensus\n{}\n--- arm-bridge\n{}",
            run.status,
            run.report,
            run.elapsed,
            cell.log_tail("camera", 30),
            cell.log_tail("worker", 30),
            cell.log_tail("consensus", 20),
            cell.log_tail("arm-bridge", 20),
        );
        eprintln!(
            "session {sid} executed in {:.1} s ({} of {} messages sent so far; CPU so far: router {:.1} s, this process {:.1} s)",
            run.elapsed.as_secs_f64(),
            sent.iter()
                .map(|s| s.ops.load(Ordering::Relaxed))
                .sum::<u64>(),
            n * kinds.len() as u64,
            cpu_seconds(router.child.id()),
            cpu_seconds(std::process::id()),
        );
        runs.push(sid);
        if !flooding {
            break;
        }
    }
    for s in senders {
        s.await.unwrap();
    }
    let flood_took = flood_started.elapsed();

    // What the router forwarded: every allowed put, none of the refused.
    let deadline = Instant::now() + Duration::from_secs(10);
    let expected = |class: &str| -> u64 {
        kinds
            .iter()
            .zip(&sent)
            .filter(|(k, _)| !k.refused && k.name == class)
            .map(|(_, s)| s.ops.load(Ordering::Relaxed))
            .sum()
    };
    let put_classes = [
        "frames",
        "features",
        "rejections",
        "acceptances",
        "manifests",
        "decisions",
        "session errors",
        "arm commands",
        "arm status",
        "emergency stops",
        "config keys",
        "bins",
    ];
    loop {
        let ok = {
            let seen = seen.lock().unwrap();
            put_classes
                .iter()
                .all(|c| seen.by_class.get(c).copied().unwrap_or(0) >= expected(c))
        };
        if ok || Instant::now() > deadline {
            break;
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let seen_by_class = seen.lock().unwrap().by_class.clone();
    // The check that the attack was delivered (the ACL forwards every allowed kind), not part of
    // the defence: on a machine loaded by parallel builds the observer's own link lost up to 14 %
    // of one kind once (861 of 1000 manifests), so a majority of each kind is required. A TLS link
    // that zenoh-link-tls closed under the load is not the cell's doing either: its reading and
    // writing tasks share one rustls connection without a common lock, and a write while a read
    // has the connection's state out fails "handshake not complete" and closes the link (the
    // router logs it: see the module documentation). Then the kinds of the certificate whose link
    // went are short, and that is said, not failed.
    let tls_race = std::fs::read_to_string(cell.tls.dir.join("router.log"))
        .unwrap_or_default()
        .lines()
        .filter(|l| l.contains("handshake not complete"))
        .count();
    for c in put_classes {
        let got = seen_by_class.get(c).copied().unwrap_or(0);
        if got < expected(c) {
            eprintln!(
                "the observer saw {got} of {} {c} forwarded (its own link dropped the rest)",
                expected(c)
            );
        }
        if got * 2 <= expected(c) && tls_race > 0 {
            eprintln!(
                "{c}: {got} of {} delivered; zenoh-link-tls closed {tls_race} link(s) on \"handshake not complete\" (router.log), not a defence failure",
                expected(c)
            );
            continue;
        }
        assert!(
            got * 2 > expected(c),
            "the router forwarded {got} of {} {c}: {seen_by_class:?}",
            expected(c)
        );
    }
    assert_eq!(
        seen_by_class.get("refused"),
        None,
        "the ACL let refused messages through: {seen_by_class:?}"
    );
    // Every object of every session placed exactly once, by the arm's own journal (its durable
    // word: one `done` line per pick, one `complete` per session; it compacts only past 100 000
    // lines). The observer's view of arm0's status is checked too, but its link is the test's and
    // the TLS race can close it, as for the delivery check above.
    let journal = std::fs::read_to_string(cell.tls.dir.join("arm.journal")).unwrap();
    let mut placed: BTreeMap<(String, u64), usize> = BTreeMap::new();
    let mut complete: BTreeMap<String, usize> = BTreeMap::new();
    for line in journal.lines() {
        let Ok(v) = serde_json::from_str::<serde_json::Value>(line) else {
            continue;
        };
        let sid = v["session"].as_str().unwrap_or_default().to_string();
        match v["event"].as_str() {
            Some("done") => *placed.entry((sid, v["seq"].as_u64().unwrap())).or_default() += 1,
            Some("complete") => *complete.entry(sid).or_default() += 1,
            _ => {}
        }
    }
    for sid in &runs {
        for seq in 0..cell.objects as u64 {
            let n = placed.get(&(sid.clone(), seq)).copied().unwrap_or(0);
            assert_eq!(
                n, 1,
                "session {sid}, pick {seq}: done {n} times in the arm's journal"
            );
        }
        assert_eq!(
            complete.get(sid),
            Some(&1),
            "session {sid} not complete once"
        );
    }
    let done = seen.lock().unwrap().done.clone();
    let unseen: Vec<&String> = runs
        .iter()
        .filter(|sid| (0..cell.objects as u32).any(|o| !done.contains(&((*sid).clone(), o))))
        .collect();
    // The observer's subscription is lossy under the flood (its client shares the attacker's
    // process; the router drops what a slow subscriber does not take): when it demonstrably lost
    // arm statuses (fewer seen than the attacker alone sent on that key), a `done` it missed is
    // its link's, and the arm's journal above is the word on every pick.
    let status_lost =
        seen_by_class.get("arm status").copied().unwrap_or(0) < expected("arm status");
    if !unseen.is_empty() {
        assert!(
            tls_race > 0 || status_lost,
            "the observer did not see every pick of {unseen:?} done, and lost no arm status"
        );
        eprintln!(
            "the observer missed picks of {} session(s) (its link: it lost arm statuses, or zenoh-link-tls closed {tls_race} link(s)); the arm's journal has every pick once",
            unseen.len()
        );
    }
    let refetch_of_another = kinds
        .iter()
        .zip(&sent)
        .find(|(k, _)| k.name == "re-fetches of another worker")
        .map(|(_, s)| s.replies.load(Ordering::Relaxed));
    assert_eq!(
        refetch_of_another,
        Some(0),
        "another worker's frames were served"
    );

    // Peak memory under the ceilings.
    std::thread::sleep(Duration::from_millis(300));
    stop_sampling.store(true, Ordering::Relaxed);
    sampling.join().unwrap();
    let peaks = peaks.lock().unwrap().clone();
    let mut report = Vec::new();
    for (name, (first, last)) in &peaks {
        let node = name.split(' ').next().unwrap();
        let ceiling = CEILINGS_MIB.iter().find(|(n, _)| *n == node).unwrap().1;
        let was = before.get(name).map_or(*first, |b| b.1);
        report.push(format!(
            "{name}: VmHWM {} -> {} MiB (ceiling {ceiling})",
            was / 1024,
            last / 1024
        ));
        assert!(
            *last < ceiling * 1024,
            "{name}'s peak resident memory {last} KiB is over its ceiling of {ceiling} MiB\n{}",
            report.join("\n")
        );
    }

    // Every node stops on SIGINT within a second. The test's own sessions close first, while
    // the router runs (a QUIC client closing after its router stopped waits ~10 s).
    cell.tls.close_clients().await;
    let mut stops = Vec::new();
    for name in ["worker", "consensus", "arm-bridge"] {
        let t = Instant::now();
        let status =
            tokio::task::block_in_place(|| cell.proc(name).interrupt(Duration::from_secs(5)));
        stops.push((name, status, t.elapsed()));
    }
    let mut router = router;
    let t = Instant::now();
    let status = tokio::task::block_in_place(|| router.interrupt(Duration::from_secs(5)));
    stops.push(("router", status, t.elapsed()));
    for (name, status, took) in &stops {
        assert!(
            status.is_some_and(|s| s.success()) && *took < Duration::from_secs(1),
            "{name} did not stop on SIGINT within a second: {status:?} after {took:?}\n{}",
            if *name == "router" {
                cell.tls.router_log()
            } else {
                cell.log_tail(name, 20)
            }
        );
    }

    let per_kind: Vec<String> = kinds
        .iter()
        .zip(&sent)
        .map(|(k, s)| {
            let replies = s.replies.load(Ordering::Relaxed);
            format!(
                "{} ({:?}{}): {}{}",
                k.name,
                k.who,
                if k.refused { ", refused" } else { "" },
                s.ops.load(Ordering::Relaxed),
                if replies > 0 {
                    format!(", {replies} replies")
                } else {
                    String::new()
                }
            )
        })
        .collect();
    eprintln!(
        "flood: {n} messages on each of {} kinds in {:.1} s, {} sessions executed ({}); test {:.1} s\n  {}\nforwarded: {seen_by_class:?}\n  {}\nSIGINT: {}",
        kinds.len(),
        flood_took.as_secs_f64(),
        runs.len(),
        runs.join(", "),
        started.elapsed().as_secs_f64(),
        per_kind.join("\n  "),
        report.join("\n  "),
        stops
            .iter()
            .map(|(n, _, t)| format!("{n} {} ms", t.as_millis()))
            .collect::<Vec<_>>()
            .join(", ")
    );
}
