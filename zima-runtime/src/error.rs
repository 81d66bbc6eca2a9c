//! The runtime's error type: what a robot, a policy branch or the executor reports when a call
//! fails. The executor keeps running through robot and branch errors (it holds the last safe
//! command and records the error as text in its report); [`crate::executor::Executor::start`]
//! and [`crate::executor::Executor::stop`] return them to the caller.

use zima_core::model::ModelError;

/// Why a robot call, a policy branch call or the executor failed.
#[derive(Debug, thiserror::Error)]
pub enum RuntimeError {
    /// Reading or commanding the robot failed: a transport, a driver, the simulator, or a
    /// command the robot refuses.
    #[error("robot: {0}")]
    Robot(String),
    /// A model call failed (shapes, non-finite tensors, the backend).
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A policy branch failed outside the models: encoding the observation or the state,
    /// decoding the chunk, the pipeline's configuration.
    #[error("policy: {0}")]
    Policy(String),
    /// An executor setting or start condition that cannot run.
    #[error("executor settings: {0}")]
    Settings(String),
    /// The executor's own threads failed (a thread panicked, a lock was poisoned).
    #[error("executor: {0}")]
    Executor(String),
    /// The safety projector could not be built for the embodiment.
    #[error("safety: {0}")]
    Safety(#[from] crate::safety::SafetyError),
    /// The built-in simulator failed.
    #[error("simulator: {0}")]
    Simulator(#[from] zima_sim_tabletop::SimError),
    /// Writing or reading a recording failed.
    #[error("recording: {0}")]
    Recording(#[from] zima_train::DataError),
    /// A file or folder could not be written or read.
    #[error("{what}: {source}")]
    Io {
        /// What was being done, with the path.
        what: String,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
}

impl RuntimeError {
    /// A [`RuntimeError::Robot`] from any message.
    pub fn robot(message: impl Into<String>) -> Self {
        Self::Robot(message.into())
    }

    /// A [`RuntimeError::Io`]: `what` (with the path) failed with `source`.
    pub fn io(what: impl Into<String>, source: std::io::Error) -> Self {
        Self::Io { what: what.into(), source }
    }

    /// A [`RuntimeError::Policy`] from an error and its chain of causes (`{e:#}`).
    pub fn policy(e: impl std::fmt::Display) -> Self {
        Self::Policy(format!("{e:#}"))
    }
}
