//! Typed errors of the engine. Every fallible operation names the op and the tensor involved.

/// Everything that can go wrong inside the engine.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// A tensor's shape does not fit the op.
    #[error("{op}: tensor `{tensor}` has shape {got:?}, expected {expected}")]
    Shape {
        /// The op that rejected the tensor.
        op: &'static str,
        /// Which argument (or named tensor).
        tensor: String,
        /// What the op expected, in words.
        expected: String,
        /// The shape it got.
        got: Vec<usize>,
    },
    /// An argument other than a shape is invalid (axis out of range, bad head count, ...).
    #[error("{op}: {msg}")]
    Invalid {
        /// The op that rejected the argument.
        op: &'static str,
        /// What is wrong.
        msg: String,
    },
    /// NaN or infinity found where finite values are required.
    #[error("non-finite value (NaN/Inf) in `{tensor}` ({context})")]
    NonFinite {
        /// The tensor holding the value.
        tensor: String,
        /// Where it was found.
        context: String,
    },
    /// A [`crate::engine::Var`] that does not belong to this graph.
    #[error("variable #{0} does not exist in this graph")]
    UnknownVar(usize),
    /// A parameter id or name that the store does not know.
    #[error("unknown parameter `{0}`")]
    UnknownParam(String),
    /// Two parameters with the same name.
    #[error("duplicate parameter name `{0}`")]
    DuplicateParam(String),
    /// A tensor the model needs is absent from a safetensors file.
    #[error("safetensors `{file}`: missing tensor `{name}`")]
    MissingTensor {
        /// File (or `<bytes>`).
        file: String,
        /// The missing key.
        name: String,
    },
    /// A tensor in a safetensors file is not used by the model.
    #[error("safetensors `{file}`: unexpected tensor `{name}` (not a parameter of the model)")]
    UnexpectedTensor {
        /// File (or `<bytes>`).
        file: String,
        /// The unused key.
        name: String,
    },
    /// A tensor in a safetensors file has the wrong shape.
    #[error("safetensors `{file}`: tensor `{name}` has shape {got:?}, expected {expected:?}")]
    TensorShape {
        /// File (or `<bytes>`).
        file: String,
        /// The key.
        name: String,
        /// Shape the model wants.
        expected: Vec<usize>,
        /// Shape in the file.
        got: Vec<usize>,
    },
    /// A dtype the engine cannot convert.
    #[error("safetensors `{file}`: tensor `{name}` has unsupported dtype {dtype}")]
    UnsupportedDType {
        /// File (or `<bytes>`).
        file: String,
        /// The key.
        name: String,
        /// The dtype, as safetensors names it.
        dtype: String,
    },
    /// A metadata entry is missing or wrong (fixture versions, optimiser state).
    #[error("safetensors `{file}`: metadata `{key}`: {msg}")]
    Metadata {
        /// File (or `<bytes>`).
        file: String,
        /// Metadata key.
        key: String,
        /// What is wrong.
        msg: String,
    },
    /// Error from the safetensors crate (corrupt header, ...).
    #[error("safetensors `{file}`: {source}")]
    Safetensors {
        /// File (or `<bytes>`).
        file: String,
        /// Underlying error.
        #[source]
        source: safetensors::SafeTensorError,
    },
    /// File system error.
    #[error("io error on `{path}`: {source}")]
    Io {
        /// Path involved.
        path: String,
        /// Underlying error.
        #[source]
        source: std::io::Error,
    },
    /// GPU device error (no adapter, shader compile, readback).
    #[error("gpu: {0}")]
    Gpu(String),
}

/// Result alias of the engine.
pub type Result<T> = std::result::Result<T, EngineError>;

/// Shorthand to build an [`EngineError::Shape`].
pub(crate) fn shape_err(op: &'static str, tensor: &str, expected: impl Into<String>, got: &[usize]) -> EngineError {
    EngineError::Shape { op, tensor: tensor.to_string(), expected: expected.into(), got: got.to_vec() }
}

/// Shorthand to build an [`EngineError::Invalid`].
pub(crate) fn invalid(op: &'static str, msg: impl Into<String>) -> EngineError {
    EngineError::Invalid { op, msg: msg.into() }
}
