//! The one error type of the library.
//!
//! Every fallible public function returns [`Result<T>`]. Variants carry the structured context a
//! user needs to fix the problem (which input, which limit, which file) instead of a bare string;
//! `anyhow` is used only by the command-line binary to add the outermost context.

use std::path::PathBuf;

/// Result alias used throughout vm-engine.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything that can go wrong in vm-engine.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    // === Input errors ===========================================================================
    /// Two inputs that must agree in length (batch size, point count, …) do not.
    #[error("{what}: expected {expected}, got {got}")]
    ShapeMismatch {
        /// Which input, e.g. `"object point sets"`.
        what: String,
        /// The length the other inputs imply.
        expected: usize,
        /// The length that was given.
        got: usize,
    },
    /// An input that must not be empty is empty.
    #[error("{what} is empty")]
    Empty {
        /// Which input, e.g. `"robot point set 3"`.
        what: String,
    },
    /// An input value is NaN, infinite, or outside the range the engine supports.
    #[error("{what}: {problem}")]
    InvalidValue {
        /// Which value, e.g. `"robot point set 0, point 17, x"`.
        what: String,
        /// What is wrong with it.
        problem: String,
    },
    /// A setting (environment variable, CLI flag, option) has a value the engine does not accept.
    #[error("invalid setting {name}={value:?}: {expected}")]
    InvalidSetting {
        /// The setting's name, e.g. `VM_BACKEND`.
        name: String,
        /// The value that was given.
        value: String,
        /// What would have been accepted.
        expected: String,
    },

    // === Limits =================================================================================
    /// A piece of work is too large for a hard limit (a storage binding, an index type).
    #[error("{what} needs {requested} but the limit {limit} is {max}")]
    LimitExceeded {
        /// What was being done, e.g. `"one row block of the distance matrix"`.
        what: String,
        /// The limit's name, e.g. `max_storage_buffer_binding_size`.
        limit: &'static str,
        /// The amount that was needed.
        requested: u64,
        /// The amount allowed.
        max: u64,
    },

    // === GPU ====================================================================================
    /// A GPU backend was required (`VM_BACKEND=gpu`, `VM_REQUIRE_GPU=1`) but no adapter exists.
    #[error("no GPU adapter available: {reason}")]
    NoAdapter {
        /// Why none was found (e.g. no Vulkan driver installed).
        reason: String,
    },
    /// The adapter cannot provide a limit the kernels need.
    #[error("adapter {adapter:?} offers {limit} = {available}, vm-engine needs {required}")]
    AdapterLimit {
        /// The adapter's name.
        adapter: String,
        /// The wgpu limit's field name.
        limit: &'static str,
        /// What the kernels need.
        required: u64,
        /// What the adapter offers.
        available: u64,
    },
    /// Creating the logical device failed.
    #[error("could not create a device on adapter {adapter:?}: {message}")]
    DeviceCreation {
        /// The adapter's name.
        adapter: String,
        /// The driver's message.
        message: String,
    },
    /// wgpu reported an error (validation, out of memory) while running a kernel.
    #[error("GPU error in kernel {kernel}: {message}")]
    Gpu {
        /// The kernel or operation, e.g. `distances::matrix`.
        kernel: &'static str,
        /// wgpu's message.
        message: String,
    },
    /// A shader failed to parse or validate.
    #[error("shader {shader}: {message}")]
    Shader {
        /// The shader's file name in `shaders/`.
        shader: &'static str,
        /// naga's or wgpu's message.
        message: String,
    },

    // === Files ==================================================================================
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
    /// A file was read but its content is not what the format says.
    #[error("{path}: {message}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What is wrong, as precisely as the parser knows (line, field, element).
        message: String,
    },
}

impl Error {
    /// An [`Error::Io`] for `path`.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
}
