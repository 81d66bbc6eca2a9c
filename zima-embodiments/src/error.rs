//! The crate's error type. Every malformed-URDF case names the element (joint or link) at fault.

use zima_core::config::ConfigError;
use zima_core::embodiment::EmbodimentError;

/// Errors of URDF parsing, descriptor building, mapping, kinematics and the JSON reports.
#[derive(Debug, thiserror::Error)]
pub enum EmbodimentsError {
    /// A file could not be read.
    #[error("{path}: cannot read: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The URDF text is empty (or only whitespace).
    #[error("the URDF is empty")]
    EmptyUrdf,
    /// The XML/URDF parser rejected the text and no more specific diagnosis was found.
    #[error("URDF parse error: {message}")]
    Urdf {
        /// The parser's message.
        message: String,
    },
    /// A `<joint>` names a `type` the URDF format does not define.
    #[error("joint '{joint}': unknown joint type '{kind}' (expected revolute, continuous, prismatic, fixed, floating, planar or spherical)")]
    UnknownJointType {
        /// The joint.
        joint: String,
        /// The type attribute as written.
        kind: String,
    },
    /// A joint type that is valid URDF but that this crate does not model.
    #[error("joint '{joint}': joint type '{kind}' is not supported; model a mobile base with virtual prismatic/continuous joints or declare `[base] controller` in the mapping")]
    UnsupportedJointType {
        /// The joint.
        joint: String,
        /// The type.
        kind: String,
    },
    /// A joint's `<parent>` or `<child>` element is absent.
    #[error("joint '{joint}': missing <{element}> element")]
    MissingJointElement {
        /// The joint.
        joint: String,
        /// `parent` or `child`.
        element: &'static str,
    },
    /// A joint names a link that the URDF does not define.
    #[error("joint '{joint}': {role} link '{link}' is not defined in the URDF")]
    MissingLink {
        /// The joint.
        joint: String,
        /// `parent` or `child`.
        role: &'static str,
        /// The missing link.
        link: String,
    },
    /// A numeric attribute could not be parsed or is not finite.
    #[error("{element}: attribute '{attribute}' has a bad number '{value}'")]
    BadNumber {
        /// The element, e.g. `joint 'j1' <origin>`.
        element: String,
        /// The attribute, e.g. `xyz`.
        attribute: String,
        /// The text (or value) found.
        value: String,
    },
    /// A movable joint has a zero-length axis.
    #[error("joint '{joint}': the axis is zero")]
    ZeroAxis {
        /// The joint.
        joint: String,
    },
    /// A joint limit is inconsistent (lower > upper, negative velocity).
    #[error("joint '{joint}': bad limit: {message}")]
    BadLimit {
        /// The joint.
        joint: String,
        /// Why.
        message: String,
    },
    /// Two links or two joints share a name.
    #[error("{kind} '{name}' is defined twice")]
    Duplicate {
        /// `link` or `joint`.
        kind: &'static str,
        /// The name.
        name: String,
    },
    /// A link is the child of more than one joint.
    #[error("link '{link}' is the child of two joints: '{first}' and '{second}'")]
    MultipleParents {
        /// The link.
        link: String,
        /// First joint.
        first: String,
        /// Second joint.
        second: String,
    },
    /// The joints form a cycle.
    #[error("the kinematic graph has a cycle through link '{link}' (joint '{joint}')")]
    Cycle {
        /// A link on the cycle.
        link: String,
        /// A joint on the cycle.
        joint: String,
    },
    /// No link, or no root link, or several root links.
    #[error("the URDF must have exactly one root link, found {}: [{}]", roots.len(), roots.join(", "))]
    Roots {
        /// The parentless links found.
        roots: Vec<String>,
    },
    /// A `<mimic>` names a joint that does not exist (or is not movable, or mimics itself).
    #[error("joint '{joint}': mimics '{target}', which {why}")]
    BadMimic {
        /// The mimicking joint.
        joint: String,
        /// The named target.
        target: String,
        /// What is wrong with it.
        why: &'static str,
    },
    /// `<mimic>` rules that lead back to where they started.
    #[error("mimic joints form a cycle: {}", joints.join(" → "))]
    MimicCycle {
        /// The joints of the cycle, the first repeated at the end.
        joints: Vec<String>,
    },
    /// A name was looked up that the robot does not have.
    #[error("unknown {kind} '{name}'")]
    Unknown {
        /// `joint`, `link`, `chain`…
        kind: &'static str,
        /// The name.
        name: String,
    },
    /// A kinematic chain is impossible (tip not below base, too long).
    #[error("chain '{chain}': {message}")]
    BadChain {
        /// Chain name.
        chain: String,
        /// Why.
        message: String,
    },
    /// A mapping (TOML override) file is invalid.
    #[error("mapping {file}: {message}")]
    Mapping {
        /// The file (or `<string>`).
        file: String,
        /// What is wrong, naming the key.
        message: String,
    },
    /// A joint-positions JSON input is invalid.
    #[error("joint positions: {message}")]
    JointsJson {
        /// Why.
        message: String,
    },
    /// A vector had the wrong length.
    #[error("{what}: expected {expected} values, got {got}")]
    Length {
        /// Which vector.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// IK did not reach the tolerance.
    #[error("IK for chain '{chain}' did not converge: position error {position_error:.3e} m, rotation error {rotation_error:.3e} rad after {iterations} iterations")]
    IkFailed {
        /// Chain.
        chain: String,
        /// Final position error (m).
        position_error: f64,
        /// Final rotation error (rad).
        rotation_error: f64,
        /// Iterations run.
        iterations: usize,
    },
}

impl EmbodimentsError {
    /// Wraps the error as a [`ConfigError`] for a factory, naming the config key.
    pub fn into_config(self, file: &str, key: &str) -> ConfigError {
        ConfigError::Invalid { file: file.into(), key: key.into(), message: self.to_string() }
    }

    /// Wraps the error as an [`EmbodimentError`] of embodiment `name`.
    pub fn into_embodiment(self, name: &str) -> EmbodimentError {
        match self {
            EmbodimentsError::IkFailed { ref chain, .. } => {
                let reason = self.to_string();
                EmbodimentError::Ik { embodiment: name.into(), chain: chain.clone(), reason }
            }
            other => EmbodimentError::Other { embodiment: name.into(), message: other.to_string() },
        }
    }
}
