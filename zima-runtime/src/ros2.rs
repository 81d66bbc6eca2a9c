//! ROS 2 robot I/O over **ros2-client** (pure Rust DDS; no ROS installation needed).
//!
//! [`Ros2Robot`] implements the executor's [`Robot`]: it subscribes to
//! `sensor_msgs/msg/JointState`, one `sensor_msgs/msg/Image` or `CompressedImage` topic per
//! camera and a `std_msgs/msg/String` instruction topic, and publishes each command as a
//! one-point `trajectory_msgs/msg/JointTrajectory` (positions, `time_from_start` = one control
//! period). Topic names, the domain id and QoS come from the `[ros2]` section of a pipeline
//! config ([`Ros2Config`]).
//!
//! Joint states are matched to the embodiment's state order **by name**; a state that misses
//! a joint the embodiment needs is an error naming the joint, never a silently zero value.
//! The message types are zima-train's (`zima_train::data::ros2`), the same ones the MCAP
//! reader and recorder use.

use crate::executor::{Robot, RobotObservation, RuntimeError};
use ros2_client::{
    Context, ContextOptions, MessageTypeName, Name, NodeName, NodeOptions, Publisher, QosProfile, Subscription,
};
use serde::{Deserialize, Serialize};
use zima_core::embodiment::JointTarget;
use zima_core::observation::{CameraRole, CameraView, Image, Timestamp};

use zima_train::data::episode::{compressed_to_rgb, raw_to_rgb};
pub use zima_train::data::ros2::{
    Header, JointState, JointTrajectory, JointTrajectoryPoint, RosCompressedImage, RosImage, Time,
};

/// One camera topic.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraTopic {
    /// Camera name.
    pub name: String,
    /// Its role on the canvas.
    pub role: CameraRole,
    /// Topic: `sensor_msgs/msg/Image` (rgb8, bgr8, rgba8, bgra8, mono8), or with `compressed`
    /// `sensor_msgs/msg/CompressedImage` (PNG or JPEG).
    pub topic: String,
    /// Whether the topic carries `CompressedImage` (default false: raw `Image`).
    #[serde(default)]
    pub compressed: bool,
}

/// A camera subscription of either message type.
enum CameraSub {
    Raw(Subscription<RosImage>),
    Compressed(Subscription<RosCompressedImage>),
}

/// The newest frame of a camera, still encoded.
#[derive(Clone)]
enum Frame {
    Raw(RosImage),
    Compressed(RosCompressedImage),
}

impl Frame {
    fn stamp(&self) -> Timestamp {
        let h = match self {
            Frame::Raw(m) => &m.header,
            Frame::Compressed(m) => &m.header,
        };
        Timestamp(h.stamp.sec.max(0) as u64 * 1_000_000_000 + h.stamp.nanosec as u64)
    }

    fn decode(&self, camera: &str) -> Result<Image, RuntimeError> {
        match self {
            Frame::Raw(m) => raw_to_rgb(m),
            Frame::Compressed(m) => compressed_to_rgb(&m.data),
        }
        .map_err(|e| RuntimeError::robot(format!("camera '{camera}': {e}")))
    }
}

/// The `[ros2]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Ros2Config {
    /// DDS domain id.
    #[serde(default)]
    pub domain_id: u16,
    /// Node name.
    #[serde(default = "default_node")]
    pub node: String,
    /// JointState topic.
    #[serde(default = "default_joint_states")]
    pub joint_states: String,
    /// Command topic (JointTrajectory).
    #[serde(default = "default_command")]
    pub command: String,
    /// Instruction topic (std_msgs/String).
    #[serde(default = "default_instruction")]
    pub instruction: String,
    /// Cameras.
    #[serde(default)]
    pub cameras: Vec<CameraTopic>,
    /// History depth of every subscription.
    #[serde(default = "default_depth")]
    pub depth: usize,
    /// Reliable (true) or best-effort (false) delivery.
    #[serde(default = "default_true")]
    pub reliable: bool,
    /// Control period (s), written as `time_from_start`.
    #[serde(default = "default_period")]
    pub period_s: f64,
}

fn default_node() -> String {
    "zima".into()
}
fn default_joint_states() -> String {
    "/joint_states".into()
}
fn default_command() -> String {
    "/joint_command".into()
}
fn default_instruction() -> String {
    "/instruction".into()
}
fn default_depth() -> usize {
    5
}
fn default_true() -> bool {
    true
}
fn default_period() -> f64 {
    1.0 / 15.0
}

impl Default for Ros2Config {
    fn default() -> Ros2Config {
        Ros2Config {
            domain_id: 0,
            node: default_node(),
            joint_states: default_joint_states(),
            command: default_command(),
            instruction: default_instruction(),
            cameras: vec![],
            depth: default_depth(),
            reliable: true,
            period_s: default_period(),
        }
    }
}

/// Errors of the ROS 2 bridge.
#[derive(Debug, thiserror::Error)]
pub enum Ros2Error {
    /// DDS / node setup failed.
    #[error("ROS 2 setup ({what}): {message}")]
    Setup {
        /// What was being created.
        what: String,
        /// Message.
        message: String,
    },
}

fn setup<E: std::fmt::Debug>(what: &str) -> impl FnOnce(E) -> Ros2Error + '_ {
    move |e| Ros2Error::Setup { what: what.to_string(), message: format!("{e:?}") }
}

/// Splits `/ns/name` into ROS 2 namespace and base name.
pub fn split_topic(topic: &str) -> (String, String) {
    let t = topic.trim_end_matches('/');
    match t.rfind('/') {
        Some(0) | None => ("/".into(), t.trim_start_matches('/').into()),
        Some(i) => (t[..i].into(), t[i + 1..].into()),
    }
}

/// A node with helpers to create typed topics (used by the bridge and by tests/tools).
pub struct Ros2Node {
    /// The context (kept alive with the node).
    pub context: Context,
    /// The node.
    pub node: ros2_client::Node,
    qos: QosProfile,
}

impl Ros2Node {
    /// A node on `domain_id` with QoS from `depth`/`reliable`; its spinner runs on its own thread.
    pub fn new(domain_id: u16, name: &str, depth: usize, reliable: bool) -> Result<Ros2Node, Ros2Error> {
        let context = Context::with_options(ContextOptions::new().domain_id(domain_id)).map_err(setup("context"))?;
        let mut node = context
            .new_node(
                NodeName::new("/zima", name).map_err(setup("node name"))?,
                NodeOptions::new().enable_rosout(false),
            )
            .map_err(setup("node"))?;
        let spinner = node.spinner().map_err(setup("spinner"))?;
        std::thread::spawn(move || {
            let _ = smol::block_on(spinner.spin());
        });
        let mut qos = QosProfile::publisher_default().history(ros2_client::qos::History::KeepLast { depth });
        qos = if reliable {
            qos.reliability_reliable(ros2_client::qos::WhenFull::DEFAULT)
        } else {
            qos.reliability_best_effort()
        };
        Ok(Ros2Node { context, node, qos })
    }

    fn name(topic: &str) -> Result<Name, Ros2Error> {
        let (ns, base) = split_topic(topic);
        Name::new(&ns, &base).map_err(setup(topic))
    }

    /// A publisher of `pkg/msg/ty` on `topic`.
    pub fn publisher<M: ros2_client::Message>(
        &mut self,
        topic: &str,
        pkg: &str,
        ty: &str,
    ) -> Result<Publisher<M>, Ros2Error> {
        let t = self
            .node
            .create_topic(&Self::name(topic)?, MessageTypeName::new(pkg, ty), &self.qos)
            .map_err(setup(topic))?;
        self.node.create_publisher::<M>(&t, None).map_err(setup(topic))
    }

    /// A subscription to `pkg/msg/ty` on `topic`.
    pub fn subscription<M: ros2_client::Message + 'static>(
        &mut self,
        topic: &str,
        pkg: &str,
        ty: &str,
    ) -> Result<Subscription<M>, Ros2Error> {
        let t = self
            .node
            .create_topic(&Self::name(topic)?, MessageTypeName::new(pkg, ty), &self.qos)
            .map_err(setup(topic))?;
        self.node.create_subscription::<M>(&t, None).map_err(setup(topic))
    }
}

/// The robot over ROS 2.
pub struct Ros2Robot {
    _node: Ros2Node,
    joint_names: Vec<String>,
    targets: Vec<JointTarget>,
    states: Subscription<JointState>,
    cameras: Vec<(CameraTopic, CameraSub)>,
    instruction_sub: Subscription<String>,
    command: Publisher<JointTrajectory>,
    latest: Option<JointState>,
    /// When `latest` arrived.
    latest_at: Option<std::time::Instant>,
    images: Vec<Option<Frame>>,
    instruction: String,
    period_s: f64,
}

impl Ros2Robot {
    /// Connects with `joint_names` = the embodiment's state order (read from `JointState` by
    /// name, in the joints' units) and `targets` = per native action dim, the joint it commands
    /// and the map into that joint's units ([`Embodiment::joint_targets`]): every command is
    /// one `JointTrajectory` naming those joints, in their units.
    ///
    /// [`Embodiment::joint_targets`]: zima_core::embodiment::Embodiment::joint_targets
    pub fn new(
        config: &Ros2Config,
        joint_names: Vec<String>,
        targets: Vec<JointTarget>,
    ) -> Result<Ros2Robot, Ros2Error> {
        let mut node = Ros2Node::new(config.domain_id, &config.node, config.depth, config.reliable)?;
        let states = node.subscription::<JointState>(&config.joint_states, "sensor_msgs", "JointState")?;
        let mut cameras = Vec::new();
        for c in &config.cameras {
            let s = if c.compressed {
                CameraSub::Compressed(node.subscription::<RosCompressedImage>(
                    &c.topic,
                    "sensor_msgs",
                    "CompressedImage",
                )?)
            } else {
                CameraSub::Raw(node.subscription::<RosImage>(&c.topic, "sensor_msgs", "Image")?)
            };
            cameras.push((c.clone(), s));
        }
        let instruction_sub = node.subscription::<String>(&config.instruction, "std_msgs", "String")?;
        let command = node.publisher::<JointTrajectory>(&config.command, "trajectory_msgs", "JointTrajectory")?;
        let n = cameras.len();
        Ok(Ros2Robot {
            _node: node,
            joint_names,
            targets,
            states,
            cameras,
            instruction_sub,
            command,
            latest: None,
            latest_at: None,
            images: vec![None; n],
            instruction: String::new(),
            period_s: config.period_s,
        })
    }

    fn drain(&mut self) {
        while let Ok(Some((m, _))) = self.states.take() {
            self.latest = Some(m);
            self.latest_at = Some(std::time::Instant::now());
        }
        for (i, (_, sub)) in self.cameras.iter().enumerate() {
            match sub {
                CameraSub::Raw(sub) => {
                    while let Ok(Some((m, _))) = sub.take() {
                        self.images[i] = Some(Frame::Raw(m));
                    }
                }
                CameraSub::Compressed(sub) => {
                    while let Ok(Some((m, _))) = sub.take() {
                        self.images[i] = Some(Frame::Compressed(m));
                    }
                }
            }
        }
        while let Ok(Some((m, _))) = self.instruction_sub.take() {
            self.instruction = m;
        }
    }

    /// Whether a JointState has arrived yet.
    pub fn has_state(&mut self) -> bool {
        self.drain();
        self.latest.is_some()
    }
}

impl Robot for Ros2Robot {
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError> {
        self.drain();
        let js = self.latest.as_ref().ok_or_else(|| RuntimeError::robot("no JointState received yet"))?;
        if js.name.len() != js.position.len() {
            return Err(RuntimeError::robot(format!(
                "JointState has {} names but {} positions",
                js.name.len(),
                js.position.len()
            )));
        }
        let mut state = Vec::with_capacity(self.joint_names.len());
        let mut velocity = Vec::with_capacity(self.joint_names.len());
        let has_vel = js.velocity.len() == js.name.len();
        for j in &self.joint_names {
            let i = js
                .name
                .iter()
                .position(|n| n == j)
                .ok_or_else(|| RuntimeError::robot(format!("JointState lacks joint '{j}'")))?;
            state.push(js.position[i]);
            velocity.push(if has_vel { js.velocity[i] } else { 0.0 });
        }
        let mut views = Vec::new();
        for ((cam, _), img) in self.cameras.iter().zip(&self.images) {
            if let Some(img) = img {
                views.push(CameraView {
                    name: cam.name.clone(),
                    role: cam.role,
                    image: img.decode(&cam.name)?,
                    stamp: img.stamp(),
                });
            }
        }
        Ok(RobotObservation {
            views,
            state,
            velocity: has_vel.then_some(velocity),
            instruction: self.instruction.clone(),
            stamp: Timestamp(0),
        })
    }

    /// Time since the newest `JointState` arrived: when `/joint_states` stop, the executor's
    /// watchdog holds the robot instead of commanding from a stale state.
    fn state_age(&self) -> Option<std::time::Duration> {
        self.latest_at.map(|t| t.elapsed())
    }

    fn command(&mut self, command: &[f64]) -> Result<(), RuntimeError> {
        let positions = joint_positions(&self.targets, command)?;
        let dur = Time { sec: self.period_s.trunc() as i32, nanosec: (self.period_s.fract() * 1e9) as u32 };
        let msg = JointTrajectory {
            header: Header::default(),
            joint_names: self.targets.iter().map(|t| t.joint.clone()).collect(),
            points: vec![JointTrajectoryPoint { positions, time_from_start: dur, ..Default::default() }],
        };
        self.command.publish(msg).map_err(|e| RuntimeError::robot(format!("publishing the command: {e:?}")))
    }
}

/// The joint positions (in the joints' units) one native action step commands; refused
/// unless it has one finite value per target and every position is finite.
pub fn joint_positions(targets: &[JointTarget], command: &[f64]) -> Result<Vec<f64>, RuntimeError> {
    if command.len() != targets.len() || command.iter().any(|v| !v.is_finite()) {
        return Err(RuntimeError::robot(format!("refusing command {command:?}: need {} finite values", targets.len())));
    }
    let positions: Vec<f64> = targets.iter().zip(command).map(|(t, &a)| t.position(a)).collect();
    if let Some(i) = positions.iter().position(|p| !p.is_finite()) {
        return Err(RuntimeError::robot(format!(
            "refusing command: joint '{}' would get {}",
            targets[i].joint, positions[i]
        )));
    }
    Ok(positions)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn commands_reach_each_joint_in_its_units() {
        let targets =
            vec![JointTarget::identity("j1"), JointTarget { joint: "finger".into(), offset: 0.04, scale: -0.04 }];
        assert_eq!(joint_positions(&targets, &[0.3, 0.0]).expect("ok"), vec![0.3, 0.04]);
        assert_eq!(joint_positions(&targets, &[0.3, 1.0]).expect("ok"), vec![0.3, 0.0]);
        assert!(joint_positions(&targets, &[0.3]).is_err());
        assert!(joint_positions(&targets, &[f64::NAN, 0.5]).is_err());
        let huge = vec![JointTarget { joint: "j".into(), offset: 0.0, scale: f64::MAX }];
        assert!(joint_positions(&huge, &[2.0]).expect_err("overflow").to_string().contains("'j'"));
    }

    #[test]
    fn topics_split_into_namespace_and_name() {
        assert_eq!(split_topic("/joint_states"), ("/".into(), "joint_states".into()));
        assert_eq!(split_topic("/robot/arm/joint_states"), ("/robot/arm".into(), "joint_states".into()));
        assert_eq!(split_topic("cmd"), ("/".into(), "cmd".into()));
    }

    #[test]
    fn images_convert_and_bad_ones_error() {
        let img = RosImage {
            height: 1,
            width: 2,
            encoding: "bgr8".into(),
            step: 6,
            data: vec![1, 2, 3, 4, 5, 6],
            ..Default::default()
        };
        assert_eq!(Frame::Raw(img.clone()).decode("c").expect("ok").data, vec![3, 2, 1, 6, 5, 4]);
        let short = RosImage { data: vec![1, 2], ..img.clone() };
        assert!(Frame::Raw(short).decode("c").expect_err("short").to_string().contains("camera 'c'"));
        let yuv = RosImage { encoding: "yuv422".into(), ..img };
        assert!(Frame::Raw(yuv).decode("c").expect_err("enc").to_string().contains("yuv422"));
        let png = zima_train::data::encode_compressed(
            &Image { width: 2, height: 1, data: vec![3, 2, 1, 6, 5, 4] },
            zima_train::data::CompressedFormat::Png,
        )
        .expect("png");
        let frame = Frame::Compressed(RosCompressedImage { format: "png".into(), data: png, ..Default::default() });
        assert_eq!(frame.decode("c").expect("png").data, vec![3, 2, 1, 6, 5, 4]);
        let junk =
            Frame::Compressed(RosCompressedImage { format: "jpeg".into(), data: vec![0; 8], ..Default::default() });
        assert!(junk.decode("c").expect_err("junk").to_string().contains("camera 'c'"));
    }
}
