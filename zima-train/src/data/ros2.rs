//! The ROS 2 message types zima reads and writes, with their CDR codecs and `ros2msg` schema
//! texts (the concatenated form with `MSG:` sections that Foxglove, `mcap-ros2-support` and
//! `rosbag2` use, so files we write decode in those tools).

use super::cdr::{CdrError, CdrReader, CdrWriter};
use serde::{Deserialize, Serialize};

const SEP: &str = "================================================================================\n";

const TIME_DEF: &str = "int32 sec\nuint32 nanosec\n";
const HEADER_DEF: &str = "builtin_interfaces/Time stamp\nstring frame_id\n";

fn with_header(body: &str) -> String {
    format!("{body}{SEP}MSG: std_msgs/Header\n{HEADER_DEF}{SEP}MSG: builtin_interfaces/Time\n{TIME_DEF}")
}

/// A ROS 2 message type zima knows how to encode and decode.
pub trait RosMessage: Sized {
    /// Full type name, e.g. `sensor_msgs/msg/Image`.
    const TYPE_NAME: &'static str;
    /// The `ros2msg` schema text (with dependent `MSG:` sections).
    fn schema_text() -> String;
    /// Encodes as CDR (little-endian, with encapsulation header).
    fn encode(&self) -> Vec<u8>;
    /// Decodes from CDR.
    fn decode(data: &[u8]) -> Result<Self, CdrError>;
}

/// `builtin_interfaces/msg/Time`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Time {
    /// Seconds.
    pub sec: i32,
    /// Nanoseconds in the second.
    pub nanosec: u32,
}

impl Time {
    /// From nanoseconds since the epoch (saturating at the `i32` seconds range).
    pub fn from_nanos(ns: u64) -> Time {
        let sec = (ns / 1_000_000_000).min(i32::MAX as u64) as i32;
        Time { sec, nanosec: (ns % 1_000_000_000) as u32 }
    }

    /// As nanoseconds (negative times give 0).
    pub fn as_nanos(self) -> u64 {
        if self.sec < 0 {
            0
        } else {
            self.sec as u64 * 1_000_000_000 + self.nanosec as u64
        }
    }

    fn read(r: &mut CdrReader<'_>) -> Result<Time, CdrError> {
        Ok(Time { sec: r.i32()?, nanosec: r.u32()? })
    }

    fn write(&self, w: &mut CdrWriter) {
        w.i32(self.sec);
        w.u32(self.nanosec);
    }
}

/// `std_msgs/msg/Header`.
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Header {
    /// Acquisition time.
    pub stamp: Time,
    /// Coordinate frame.
    pub frame_id: String,
}

impl Header {
    fn read(r: &mut CdrReader<'_>) -> Result<Header, CdrError> {
        Ok(Header { stamp: Time::read(r)?, frame_id: r.string()? })
    }

    fn write(&self, w: &mut CdrWriter) {
        self.stamp.write(w);
        w.string(&self.frame_id);
    }
}

/// `sensor_msgs/msg/Image` (uncompressed pixels).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RosImage {
    /// Header.
    pub header: Header,
    /// Rows.
    pub height: u32,
    /// Columns.
    pub width: u32,
    /// Pixel encoding (`rgb8`, `bgr8`, `rgba8`, `bgra8`, `mono8` are decoded by zima).
    pub encoding: String,
    /// Non-zero if multi-byte pixels are big-endian.
    pub is_bigendian: u8,
    /// Bytes per row.
    pub step: u32,
    /// `step * height` bytes.
    pub data: Vec<u8>,
}

impl RosMessage for RosImage {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/Image";
    fn schema_text() -> String {
        with_header(
            "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n",
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.u32(self.height);
        w.u32(self.width);
        w.string(&self.encoding);
        w.u8(self.is_bigendian);
        w.u32(self.step);
        w.bytes(&self.data);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(RosImage {
            header: Header::read(&mut r)?,
            height: r.u32()?,
            width: r.u32()?,
            encoding: r.string()?,
            is_bigendian: r.u8()?,
            step: r.u32()?,
            data: r.bytes()?.to_vec(),
        })
    }
}

/// `sensor_msgs/msg/CompressedImage` (PNG or JPEG bytes).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct RosCompressedImage {
    /// Header.
    pub header: Header,
    /// `png` or `jpeg` (ROS also writes forms like `rgb8; jpeg compressed bgr8`).
    pub format: String,
    /// The compressed bytes.
    pub data: Vec<u8>,
}

impl RosMessage for RosCompressedImage {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/CompressedImage";
    fn schema_text() -> String {
        with_header("std_msgs/Header header\nstring format\nuint8[] data\n")
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.string(&self.format);
        w.bytes(&self.data);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(RosCompressedImage { header: Header::read(&mut r)?, format: r.string()?, data: r.bytes()?.to_vec() })
    }
}

/// `sensor_msgs/msg/JointState`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointState {
    /// Header.
    pub header: Header,
    /// Joint names.
    pub name: Vec<String>,
    /// Positions (rad or m), one per name.
    pub position: Vec<f64>,
    /// Velocities, one per name or empty.
    pub velocity: Vec<f64>,
    /// Efforts, one per name or empty.
    pub effort: Vec<f64>,
}

impl RosMessage for JointState {
    const TYPE_NAME: &'static str = "sensor_msgs/msg/JointState";
    fn schema_text() -> String {
        with_header("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\nfloat64[] effort\n")
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.string_seq(&self.name);
        w.f64_seq(&self.position);
        w.f64_seq(&self.velocity);
        w.f64_seq(&self.effort);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(JointState {
            header: Header::read(&mut r)?,
            name: r.string_seq()?,
            position: r.f64_seq()?,
            velocity: r.f64_seq()?,
            effort: r.f64_seq()?,
        })
    }
}

/// `std_msgs/msg/MultiArrayDimension`.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct MultiArrayDimension {
    /// Label.
    pub label: String,
    /// Size of this dimension.
    pub size: u32,
    /// Stride.
    pub stride: u32,
}

/// `std_msgs/msg/Float64MultiArray` — zima's default action message: `data` holds one native
/// action vector in the embodiment's action order; `layout` is informational (when it has
/// dimensions, the product of their sizes must equal `data.len()`).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Float64MultiArray {
    /// Layout dimensions.
    pub dim: Vec<MultiArrayDimension>,
    /// Offset of the first element in `data`.
    pub data_offset: u32,
    /// Values.
    pub data: Vec<f64>,
}

impl RosMessage for Float64MultiArray {
    const TYPE_NAME: &'static str = "std_msgs/msg/Float64MultiArray";
    fn schema_text() -> String {
        format!(
            "MultiArrayLayout layout\nfloat64[] data\n{SEP}MSG: std_msgs/MultiArrayLayout\nMultiArrayDimension[] dim\nuint32 data_offset\n{SEP}MSG: std_msgs/MultiArrayDimension\nstring label\nuint32 size\nuint32 stride\n"
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        w.u32(u32::try_from(self.dim.len()).unwrap_or(u32::MAX));
        for d in &self.dim {
            w.string(&d.label);
            w.u32(d.size);
            w.u32(d.stride);
        }
        w.u32(self.data_offset);
        w.f64_seq(&self.data);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        // Each dimension needs at least 12 bytes (string length + two uint32).
        let n = r.seq_len("MultiArrayDimension[]", 12)?;
        let mut dim = Vec::with_capacity(n);
        for _ in 0..n {
            dim.push(MultiArrayDimension { label: r.string()?, size: r.u32()?, stride: r.u32()? });
        }
        Ok(Float64MultiArray { dim, data_offset: r.u32()?, data: r.f64_seq()? })
    }
}

/// `trajectory_msgs/msg/JointTrajectoryPoint` — accepted as an alternative action message:
/// `positions` is the action vector.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointTrajectoryPoint {
    /// Target positions.
    pub positions: Vec<f64>,
    /// Target velocities.
    pub velocities: Vec<f64>,
    /// Target accelerations.
    pub accelerations: Vec<f64>,
    /// Target efforts.
    pub effort: Vec<f64>,
    /// `builtin_interfaces/Duration time_from_start` (same layout as Time).
    pub time_from_start: Time,
}

impl RosMessage for JointTrajectoryPoint {
    const TYPE_NAME: &'static str = "trajectory_msgs/msg/JointTrajectoryPoint";
    fn schema_text() -> String {
        format!(
            "float64[] positions\nfloat64[] velocities\nfloat64[] accelerations\nfloat64[] effort\nbuiltin_interfaces/Duration time_from_start\n{SEP}MSG: builtin_interfaces/Duration\n{TIME_DEF}"
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.write(&mut w);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        JointTrajectoryPoint::read(&mut CdrReader::new(data)?)
    }
}

impl JointTrajectoryPoint {
    fn write(&self, w: &mut CdrWriter) {
        w.f64_seq(&self.positions);
        w.f64_seq(&self.velocities);
        w.f64_seq(&self.accelerations);
        w.f64_seq(&self.effort);
        self.time_from_start.write(w);
    }

    fn read(r: &mut CdrReader<'_>) -> Result<JointTrajectoryPoint, CdrError> {
        Ok(JointTrajectoryPoint {
            positions: r.f64_seq()?,
            velocities: r.f64_seq()?,
            accelerations: r.f64_seq()?,
            effort: r.f64_seq()?,
            time_from_start: Time::read(r)?,
        })
    }
}

/// `trajectory_msgs/msg/JointTrajectory` — the command type the runtime publishes and records.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct JointTrajectory {
    /// Header.
    pub header: Header,
    /// Joint names, in the order of every point's vectors.
    pub joint_names: Vec<String>,
    /// Trajectory points.
    pub points: Vec<JointTrajectoryPoint>,
}

impl RosMessage for JointTrajectory {
    const TYPE_NAME: &'static str = "trajectory_msgs/msg/JointTrajectory";
    fn schema_text() -> String {
        format!(
            "std_msgs/Header header\nstring[] joint_names\nJointTrajectoryPoint[] points\n{SEP}MSG: std_msgs/Header\n{HEADER_DEF}{SEP}MSG: builtin_interfaces/Time\n{TIME_DEF}{SEP}MSG: trajectory_msgs/JointTrajectoryPoint\nfloat64[] positions\nfloat64[] velocities\nfloat64[] accelerations\nfloat64[] effort\nbuiltin_interfaces/Duration time_from_start\n{SEP}MSG: builtin_interfaces/Duration\n{TIME_DEF}"
        )
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        self.header.write(&mut w);
        w.string_seq(&self.joint_names);
        w.u32(self.points.len() as u32);
        for p in &self.points {
            p.write(&mut w);
        }
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        let header = Header::read(&mut r)?;
        let joint_names = r.string_seq()?;
        // Each point takes at least 4 sequence lengths + a time: 24 bytes.
        let n = r.seq_len("points", 24)?;
        let mut points = Vec::with_capacity(n);
        for _ in 0..n {
            points.push(JointTrajectoryPoint::read(&mut r)?);
        }
        Ok(JointTrajectory { header, joint_names, points })
    }
}

/// With the `ros2-client` feature the message types travel over DDS unchanged (serde CDR of
/// `ros2-client`; field order is the ROS definition order, as in the codecs above).
#[cfg(feature = "ros2-client")]
mod dds {
    impl ros2_client::Message for super::JointState {}
    impl ros2_client::Message for super::RosImage {}
    impl ros2_client::Message for super::RosCompressedImage {}
    impl ros2_client::Message for super::JointTrajectory {}
}

/// `std_msgs/msg/String` — instructions and episode markers.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct RosString {
    /// The text.
    pub data: String,
}

impl RosMessage for RosString {
    const TYPE_NAME: &'static str = "std_msgs/msg/String";
    fn schema_text() -> String {
        "string data\n".to_string()
    }
    fn encode(&self) -> Vec<u8> {
        let mut w = CdrWriter::new();
        w.string(&self.data);
        w.finish()
    }
    fn decode(data: &[u8]) -> Result<Self, CdrError> {
        let mut r = CdrReader::new(data)?;
        Ok(RosString { data: r.string()? })
    }
}

/// Whether `type_name` names the same type as `expected`, accepting the ROS 1 style without
/// `/msg/` (e.g. `sensor_msgs/Image`).
pub fn type_matches(type_name: &str, expected: &str) -> bool {
    type_name == expected || type_name == expected.replacen("/msg/", "/", 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips() {
        let js = JointState {
            header: Header { stamp: Time { sec: 3, nanosec: 7 }, frame_id: "base".into() },
            name: vec!["a".into(), "bb".into()],
            position: vec![1.0, 2.0],
            velocity: vec![],
            effort: vec![0.5, -0.5],
        };
        assert_eq!(JointState::decode(&js.encode()), Ok(js));
        let img = RosImage {
            header: Header::default(),
            height: 1,
            width: 2,
            encoding: "rgb8".into(),
            is_bigendian: 0,
            step: 6,
            data: vec![1, 2, 3, 4, 5, 6],
        };
        assert_eq!(RosImage::decode(&img.encode()), Ok(img));
        let a = Float64MultiArray {
            dim: vec![MultiArrayDimension { label: "a".into(), size: 2, stride: 2 }],
            data_offset: 0,
            data: vec![0.25, 4.0],
        };
        assert_eq!(Float64MultiArray::decode(&a.encode()), Ok(a));
        let p = JointTrajectoryPoint { positions: vec![1.0], ..Default::default() };
        assert_eq!(JointTrajectoryPoint::decode(&p.encode()), Ok(p));
        let s = RosString { data: "hi".into() };
        assert_eq!(RosString::decode(&s.encode()), Ok(s));
        let t = JointTrajectory {
            header: Header { stamp: Time { sec: 1, nanosec: 2 }, frame_id: String::new() },
            joint_names: vec!["j1".into(), "j2".into()],
            points: vec![
                JointTrajectoryPoint {
                    positions: vec![0.1, 0.2],
                    time_from_start: Time { sec: 0, nanosec: 66_666_666 },
                    ..Default::default()
                },
                JointTrajectoryPoint { positions: vec![0.3, 0.4], velocities: vec![1.0, 1.0], ..Default::default() },
            ],
        };
        assert_eq!(JointTrajectory::decode(&t.encode()), Ok(t.clone()));
        let bytes = t.encode();
        for cut in 4..bytes.len() {
            assert!(JointTrajectory::decode(&bytes[..cut]).is_err(), "cut {cut}");
        }
        assert!(type_matches("sensor_msgs/Image", RosImage::TYPE_NAME));
        assert_eq!(Time::from_nanos(3_000_000_007).as_nanos(), 3_000_000_007);
    }

    #[test]
    fn every_truncation_is_an_error() {
        let js = JointState { name: vec!["x".into()], position: vec![1.0], ..Default::default() };
        let b = js.encode();
        for n in 0..b.len() {
            assert!(JointState::decode(&b[..n]).is_err(), "prefix {n}");
        }
    }
}
