//! The Universal Robots driver: each joint move and gripper action is a URScript program sent to
//! the controller's secondary interface (TCP 30002; a new program replaces the running one), and
//! the robot's state (joints, joint speeds, digital outputs, controller clock) streams back over
//! RTDE (TCP 30004, [`super::rtde`]). A step is done when RTDE shows the arm at its target, at rest.

use std::time::Duration;

use tokio::io::AsyncWriteExt;
use tokio::net::TcpStream;
use tokio::sync::watch;
use tracing::{debug, warn};

use urs_arm::{ArmError, Joints, Segment};

use super::rtde::{self, DataType, Origin, Package, Value};
use super::{Arm, ArmFuture};

/// The secondary interface port of a UR controller (URScript programs in, state out).
pub const SECONDARY_PORT: u16 = 30002;

/// The RTDE outputs the driver subscribes to, in recipe order.
pub const OUTPUTS: [(&str, DataType); 5] = [
    ("timestamp", DataType::Double),
    ("actual_q", DataType::Vector6d),
    ("actual_qd", DataType::Vector6d),
    ("actual_digital_output_bits", DataType::Uint64),
    ("runtime_state", DataType::Uint32),
];

/// How to reach a controller.
#[derive(Debug, Clone)]
pub struct UrConfig {
    /// Host name or address.
    pub host: String,
    /// Secondary interface port.
    pub script_port: u16,
    /// RTDE port.
    pub rtde_port: u16,
    /// RTDE output frequency, Hz (e-Series: up to 500).
    pub frequency: f64,
    /// A joint is at its target within this, radians.
    pub tolerance_rad: f64,
    /// Standard digital output that drives the gripper.
    pub gripper_output: u8,
    /// Extra time a step may take beyond its plan before the driver gives up.
    pub slack: Duration,
}

impl UrConfig {
    /// Defaults for a controller at `host`.
    pub fn new(host: &str, script_port: u16, rtde_port: u16) -> Self {
        Self {
            host: host.to_string(),
            script_port,
            rtde_port,
            frequency: 125.0,
            tolerance_rad: 1e-3,
            gripper_output: 0,
            slack: Duration::from_secs(5),
        }
    }
}

/// One RTDE output sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RobotState {
    /// Controller time, seconds.
    pub timestamp: f64,
    /// Joint angles, radians.
    pub q: Joints,
    /// Joint speeds, rad/s.
    pub qd: Joints,
    /// Standard and configurable digital outputs, one bit each.
    pub digital_out: u64,
    /// 1 stopped, 2 playing, ... (the controller's runtime state).
    pub runtime_state: u32,
}

impl RobotState {
    /// Reads a state from the values of a data package of [`OUTPUTS`].
    pub fn from_values(v: &[Value]) -> Option<Self> {
        match v {
            [Value::Double(t), Value::Vector6d(q), Value::Vector6d(qd), Value::Uint64(d), Value::Uint32(r)] => {
                Some(Self {
                    timestamp: *t,
                    q: *q,
                    qd: *qd,
                    digital_out: *d,
                    runtime_state: *r,
                })
            }
            _ => None,
        }
    }

    /// The values of a data package of [`OUTPUTS`].
    pub fn to_values(&self) -> Vec<Value> {
        vec![
            Value::Double(self.timestamp),
            Value::Vector6d(self.q),
            Value::Vector6d(self.qd),
            Value::Uint64(self.digital_out),
            Value::Uint32(self.runtime_state),
        ]
    }
}

/// The state of the RTDE link.
#[derive(Debug, Clone, PartialEq)]
enum Link {
    Waiting,
    Up(RobotState),
    Lost(String),
}

/// A UR arm behind its controller.
pub struct UrArm {
    cfg: UrConfig,
    script: TcpStream,
    state: watch::Receiver<Link>,
    reader: tokio::task::JoinHandle<()>,
    first_timestamp: f64,
    last: RobotState,
    programs: u64,
}

impl Drop for UrArm {
    fn drop(&mut self) {
        self.reader.abort();
    }
}

fn io(what: &str) -> impl Fn(std::io::Error) -> ArmError + '_ {
    move |e| ArmError::Driver(format!("{what}: {e}"))
}

fn rtde_err(e: rtde::RtdeError) -> ArmError {
    ArmError::Driver(e.to_string())
}

async fn send(stream: &mut TcpStream, pkg: &Package) -> Result<(), ArmError> {
    let bytes = pkg.encode().map_err(rtde_err)?;
    stream.write_all(&bytes).await.map_err(io("RTDE write"))
}

/// Reads the controller's next answer, logging (and skipping) text messages.
async fn answer(stream: &mut TcpStream) -> Result<Package, ArmError> {
    loop {
        let pkg = tokio::time::timeout(
            Duration::from_secs(5),
            rtde::read_package(stream, Origin::Controller),
        )
        .await
        .map_err(|_| ArmError::Driver("RTDE: no answer within 5 s".into()))?
        .map_err(rtde_err)?;
        match pkg {
            Package::TextMessage {
                message,
                source,
                level,
            } => {
                warn!(source = %source, level, "RTDE message: {message}")
            }
            other => return Ok(other),
        }
    }
}

impl UrArm {
    /// Connects to both interfaces, sets up the RTDE output recipe and waits for the first state.
    pub async fn connect(cfg: &UrConfig) -> Result<Self, ArmError> {
        let mut rtde_stream = TcpStream::connect((cfg.host.as_str(), cfg.rtde_port))
            .await
            .map_err(io("RTDE connect"))?;
        send(
            &mut rtde_stream,
            &Package::RequestProtocolVersion(rtde::PROTOCOL_VERSION),
        )
        .await?;
        match answer(&mut rtde_stream).await? {
            Package::ProtocolVersionAccepted(true) => {}
            other => {
                return Err(ArmError::Driver(format!(
                    "controller refused RTDE protocol version {}: {other:?}",
                    rtde::PROTOCOL_VERSION
                )))
            }
        }
        send(&mut rtde_stream, &Package::GetControllerVersion).await?;
        match answer(&mut rtde_stream).await? {
            Package::ControllerVersion {
                major,
                minor,
                bugfix,
                build,
            } => {
                debug!("UR controller {major}.{minor}.{bugfix}.{build}")
            }
            other => {
                return Err(ArmError::Driver(format!(
                    "expected the controller version, got {other:?}"
                )))
            }
        }
        let names: Vec<String> = OUTPUTS.iter().map(|(n, _)| n.to_string()).collect();
        send(
            &mut rtde_stream,
            &Package::SetupOutputs {
                frequency: cfg.frequency,
                variables: names.clone(),
            },
        )
        .await?;
        let recipe_id = match answer(&mut rtde_stream).await? {
            Package::OutputsSetup { recipe, types } => {
                let expected: Vec<&str> = OUTPUTS.iter().map(|(_, t)| t.name()).collect();
                if recipe == 0 || types != expected {
                    let bad: Vec<String> = names
                        .iter()
                        .zip(types.iter())
                        .filter(|(_, t)| !expected.contains(&t.as_str()))
                        .map(|(n, t)| format!("{n}: {t}"))
                        .collect();
                    return Err(ArmError::Driver(format!(
                        "RTDE output recipe refused (id {recipe}, types {types:?}; {})",
                        bad.join(", ")
                    )));
                }
                recipe
            }
            other => {
                return Err(ArmError::Driver(format!(
                    "expected the output setup, got {other:?}"
                )))
            }
        };
        send(&mut rtde_stream, &Package::Start).await?;
        match answer(&mut rtde_stream).await? {
            Package::Started(true) => {}
            other => return Err(ArmError::Driver(format!("RTDE start refused: {other:?}"))),
        }
        let (tx, mut state) = watch::channel(Link::Waiting);
        let reader = tokio::spawn(read_state(rtde_stream, recipe_id, tx));
        let script = TcpStream::connect((cfg.host.as_str(), cfg.script_port))
            .await
            .map_err(io("secondary interface connect"))?;
        let first = tokio::time::timeout(
            Duration::from_secs(5),
            state.wait_for(|l| !matches!(l, Link::Waiting)),
        )
        .await
        .map_err(|_| ArmError::Driver("no RTDE data within 5 s".into()))?
        .map_err(|_| ArmError::Driver("RTDE reader ended".into()))?
        .clone();
        let first = match first {
            Link::Up(s) => s,
            Link::Lost(why) => return Err(ArmError::Driver(why)),
            Link::Waiting => return Err(ArmError::Driver("no RTDE data".into())),
        };
        Ok(Self {
            cfg: cfg.clone(),
            script,
            state,
            reader,
            first_timestamp: first.timestamp,
            last: first,
            programs: 0,
        })
    }

    /// The latest state the controller reported.
    pub fn state(&self) -> RobotState {
        self.last
    }

    /// Sends one URScript program (a `def` block) to the secondary interface.
    async fn program(&mut self, body: &str) -> Result<(), ArmError> {
        self.programs += 1;
        let text = format!("def urs_{}():\n{body}end\n", self.programs);
        self.script
            .write_all(text.as_bytes())
            .await
            .map_err(io("secondary interface write"))
    }

    /// Waits until `done` holds for the reported state, at most `limit`.
    async fn wait_until(
        &mut self,
        what: &str,
        limit: Duration,
        done: impl Fn(&RobotState) -> bool,
    ) -> Result<(), ArmError> {
        let deadline = tokio::time::Instant::now() + limit;
        loop {
            match &*self.state.borrow_and_update() {
                Link::Up(s) => {
                    self.last = *s;
                    if done(s) {
                        return Ok(());
                    }
                }
                Link::Lost(why) => return Err(ArmError::Driver(format!("RTDE link lost: {why}"))),
                Link::Waiting => {}
            }
            match tokio::time::timeout_at(deadline, self.state.changed()).await {
                Ok(Ok(())) => {}
                Ok(Err(_)) => return Err(ArmError::Driver("RTDE reader ended".into())),
                Err(_) => {
                    return Err(ArmError::Driver(format!(
                        "{what}: not done within {:.1} s (joints {:?})",
                        limit.as_secs_f64(),
                        self.last.q
                    )))
                }
            }
        }
    }
}

/// Formats joint angles as a URScript list.
pub fn script_joints(q: &Joints) -> String {
    let parts: Vec<String> = q.iter().map(|v| format!("{v:.6}")).collect();
    format!("[{}]", parts.join(", "))
}

async fn read_state(mut stream: TcpStream, recipe_id: u8, tx: watch::Sender<Link>) {
    let types: Vec<DataType> = OUTPUTS.iter().map(|(_, t)| *t).collect();
    loop {
        match rtde::read_package(&mut stream, Origin::Controller).await {
            Ok(Package::Data { recipe, payload }) if recipe == recipe_id => {
                let state = rtde::decode_values(&types, &payload)
                    .map_err(|e| e.to_string())
                    .and_then(|v| {
                        RobotState::from_values(&v).ok_or_else(|| "unexpected values".to_string())
                    });
                match state {
                    Ok(s) => {
                        tx.send_replace(Link::Up(s));
                    }
                    Err(why) => {
                        tx.send_replace(Link::Lost(why));
                        return;
                    }
                }
            }
            Ok(Package::TextMessage {
                message,
                source,
                level,
            }) => warn!(source = %source, level, "RTDE message: {message}"),
            Ok(_) => {}
            Err(e) => {
                tx.send_replace(Link::Lost(e.to_string()));
                return;
            }
        }
    }
}

impl Arm for UrArm {
    fn joints(&self) -> Joints {
        self.last.q
    }

    fn time_ms(&self) -> u64 {
        ((self.last.timestamp - self.first_timestamp).max(0.0) * 1000.0).round() as u64
    }

    fn read_joints(&mut self) -> ArmFuture<'_, Joints> {
        Box::pin(async move {
            // The latest state the RTDE stream delivered (it streams at the controller's rate),
            // or an error when the link is lost: never the remembered one.
            let slack = self.cfg.slack;
            self.wait_until("reading the joints", slack, |_| true)
                .await?;
            Ok(self.last.q)
        })
    }

    fn move_joints<'a>(&'a mut self, segment: &'a Segment) -> ArmFuture<'a, ()> {
        Box::pin(async move {
            let (v, a) = segment.leading_axis();
            if v > 0.0 && a > 0.0 {
                let body = format!(
                    "  movej({}, a={a:.6}, v={v:.6})\n",
                    script_joints(&segment.end)
                );
                self.program(&body).await?;
            }
            let target = segment.end;
            let tol = self.cfg.tolerance_rad;
            let limit = Duration::from_secs_f64(segment.duration_s()) * 3 + self.cfg.slack;
            self.wait_until(segment.label, limit, |s| {
                (0..6).all(|j| (s.q[j] - target[j]).abs() <= tol && s.qd[j].abs() <= 1e-3)
            })
            .await
        })
    }

    fn grip(&mut self, closed: bool, ms: u64) -> ArmFuture<'_, ()> {
        Box::pin(async move {
            let out = self.cfg.gripper_output;
            let word = if closed { "True" } else { "False" };
            let body = format!(
                "  set_standard_digital_out({out}, {word})\n  sleep({:.3})\n",
                ms as f64 / 1000.0
            );
            self.program(&body).await?;
            let bit = 1u64 << out;
            let limit = Duration::from_millis(ms) * 3 + self.cfg.slack;
            // Done once the output is set and the program (its sleep) has ended.
            self.wait_until("gripper", limit, |s| {
                ((s.digital_out & bit) != 0) == closed && s.runtime_state != 2
            })
            .await
        })
    }

    fn halt(&mut self) -> ArmFuture<'_, ()> {
        Box::pin(async move {
            // A new program replaces the running one; stopj decelerates every joint at once.
            self.program("  stopj(4.0)\n").await
        })
    }
}
