//! The crate's error type.

/// Errors of the tabletop simulator. Bad input never panics; it ends up here.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// A command had the wrong number of values.
    #[error("command has {got} values, expected {expected} (7 joint targets + 1 gripper)")]
    CommandLength {
        /// Expected length.
        expected: usize,
        /// Actual length.
        got: usize,
    },
    /// A command value was NaN or infinite.
    #[error("command value {index} is not finite")]
    NonFinite {
        /// Index of the value.
        index: usize,
    },
    /// A configuration value is out of range.
    #[error("config key '{key}': {message}")]
    Config {
        /// The key.
        key: &'static str,
        /// What was expected.
        message: String,
    },
    /// The embodiment could not be built or lacks what the simulator needs.
    #[error("embodiment: {0}")]
    Embodiment(String),
    /// A task name was not found.
    #[error("unknown task '{name}'; known: [{}]", known.join(", "))]
    UnknownTask {
        /// The name asked for.
        name: String,
        /// Known names.
        known: Vec<String>,
    },
}
