//! Typed errors a user can hit, each with a message that says what to do.

use std::path::PathBuf;

/// A preset or configuration value that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// A field holds a value outside its valid range.
    #[error("invalid value for `{field}`: {reason}")]
    InvalidField { field: String, reason: String },
    /// The preset file could not be read.
    #[error("cannot read preset {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    /// The preset is not valid TOML for our schema (unknown field, wrong type, ...).
    #[error("malformed preset {path}:\n{message}\n(every field is documented in the presets under model/)")]
    Parse { path: PathBuf, message: String },
    /// A field was invalid; `path` names the preset it came from.
    #[error("in preset {path}: {inner}")]
    InFile { path: PathBuf, inner: Box<ConfigError> },
}

/// `Ok(())` when `ok`, else an [`ConfigError::InvalidField`] naming `field`.
pub fn field_check(field: &str, ok: bool, reason: &str) -> Result<(), ConfigError> {
    if ok { Ok(()) } else { Err(ConfigError::InvalidField { field: field.to_string(), reason: reason.to_string() }) }
}

/// Input the simulator or a controller refuses.
#[derive(Debug, thiserror::Error)]
pub enum InputError {
    /// A batch argument has the wrong length.
    #[error("{what}: expected {expected} entries (one per environment), got {got}")]
    Shape { what: &'static str, expected: usize, got: usize },
}

/// A backend device that cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// wgpu found no adapter or failed to start.
    #[error(
        "the wgpu backend has no usable adapter: {reason}\n\
         Install a GPU driver with Vulkan support, or a software Vulkan driver \
         (Debian/Ubuntu: `apt-get install mesa-vulkan-drivers libvulkan1`), \
         or choose the CPU backend with `--device ndarray`."
    )]
    NoAdapter { reason: String },
    /// The backend exists as a choice but this binary was built without its Cargo feature.
    #[error(
        "this build of stac has no {name} backend: it is behind the Cargo feature `{name}`.\n\
         Rebuild with it (`cargo build --release --features {name}`, or \
         `cargo run --release --features {name} -- ...`), or use the default `--device ndarray`."
    )]
    NotBuilt { name: &'static str },
}

/// A flat batch argument whose length does not fit the shape it should have.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum ShapeError {
    /// A slice has the wrong number of entries.
    #[error("{what}: expected {expected} values ({shape}), got {got}")]
    Length { what: &'static str, shape: String, expected: usize, got: usize },
    /// A flat `[n, width]` batch whose length is not a multiple of the width.
    #[error("{what}: {got} values are not whole rows of width {width}")]
    Rows { what: &'static str, width: usize, got: usize },
}

/// `Ok(())` when `got == expected`, else [`ShapeError::Length`].
pub(crate) fn check_len(what: &'static str, shape: impl FnOnce() -> String, expected: usize, got: usize) -> Result<(), ShapeError> {
    if got == expected { Ok(()) } else { Err(ShapeError::Length { what, shape: shape(), expected, got }) }
}

/// Number of rows of a flat `[n, width]` batch, or [`ShapeError::Rows`].
pub(crate) fn rows(what: &'static str, len: usize, width: usize) -> Result<usize, ShapeError> {
    if width > 0 && len.is_multiple_of(width) { Ok(len / width) } else { Err(ShapeError::Rows { what, width, got: len }) }
}
