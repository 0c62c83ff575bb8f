//! Backend selection shared by every subcommand (`--device ndarray|flex|wgpu`).
//!
//! In Burn 0.22 the backend is picked at run time by the [`Device`]; modules and tensors
//! carry no backend type. The default CPU device is the one `stac bench backends`
//! measured faster on a representative workload (see [`DEFAULT_DEVICE`]).
//!
//! Only NdArray is always compiled. Flex and wgpu are Cargo features (`--features flex`,
//! `--features wgpu`): the GPU stack is a large dependency tree a CPU user need not build.
//! Every [`DeviceChoice`] stays on the command line and in saved metadata; picking one this
//! binary was built without is [`DeviceError::NotBuilt`], which says how to rebuild.

use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::error::DeviceError;

/// A backend a user can pick.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum DeviceChoice {
    /// Burn's NdArray CPU backend (deprecated upstream in 0.22, still supported here).
    Ndarray,
    /// Burn's Flex backend: pure-Rust CPU, Burn's recommendation in 0.22 (Cargo feature
    /// `flex`).
    Flex,
    /// Burn's wgpu backend: a GPU through Vulkan/Metal/DX12 (or a software Vulkan driver
    /// such as Mesa's lavapipe; Cargo feature `wgpu`).
    Wgpu,
}

/// The default device: NdArray. `stac bench backends` (MLP 187→256→256→64 tanh, forward +
/// backward, best of 3 × 10 passes) measures it as fast as Flex or faster at every batch
/// size (docs/performance.md, "Backends"), so it is the default although Burn marks it
/// deprecated in 0.22. Re-measure when the workload changes.
pub const DEFAULT_DEVICE: DeviceChoice = DeviceChoice::Ndarray;

impl DeviceChoice {
    /// Name as on the command line.
    pub fn name(self) -> &'static str {
        match self {
            DeviceChoice::Ndarray => "ndarray",
            DeviceChoice::Flex => "flex",
            DeviceChoice::Wgpu => "wgpu",
        }
    }

    /// Whether this binary was built with the backend's Cargo feature.
    pub fn is_built(self) -> bool {
        match self {
            DeviceChoice::Ndarray => true,
            DeviceChoice::Flex => cfg!(feature = "flex"),
            DeviceChoice::Wgpu => cfg!(feature = "wgpu"),
        }
    }

    /// The backends this binary was built with, NdArray first.
    pub fn built() -> Vec<DeviceChoice> {
        [DeviceChoice::Ndarray, DeviceChoice::Flex, DeviceChoice::Wgpu].into_iter().filter(|c| c.is_built()).collect()
    }
}

/// A tensor's values on the host, as f32 (any dtype is converted).
pub fn to_host<const D: usize>(t: burn::tensor::Tensor<D>) -> Vec<f32> {
    t.into_data().iter::<f32>().collect()
}

/// Initialises the chosen backend's device (without autodiff; call `.autodiff()` on it
/// for training). For wgpu the adapter is acquired once per process; without a usable
/// adapter this returns [`DeviceError::NoAdapter`] with what to do.
pub fn init_device(choice: DeviceChoice) -> Result<Device, DeviceError> {
    match choice {
        #[allow(deprecated)] // NdArray is deprecated upstream but one of our supported backends.
        DeviceChoice::Ndarray => Ok(Device::ndarray()),
        #[cfg(feature = "flex")]
        DeviceChoice::Flex => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        DeviceChoice::Wgpu => wgpu_device(),
        #[allow(unreachable_patterns)] // reachable when a feature is off
        other => Err(DeviceError::NotBuilt { name: other.name() }),
    }
}

#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<Device, DeviceError> {
    use std::sync::OnceLock;
    static WGPU: OnceLock<Result<Device, String>> = OnceLock::new();
    WGPU.get_or_init(|| {
        // Adapter acquisition can panic inside the driver stack on broken setups; turn
        // that into the same clear error as a missing adapter.
        match std::panic::catch_unwind(|| Device::wgpu_options().init()) {
            Ok(Ok(device)) => Ok(device),
            // Something in the process already registered the default wgpu runtime
            // lazily (Burn's lazy `Device::wgpu`, seen after an aborted training step in
            // the tests): attach to it instead of failing.
            Ok(Err(e)) if e.to_string().contains("already initialized") => {
                Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice))
            }
            Ok(Err(e)) => Err(e.to_string()),
            Err(panic) => Err(panic
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "adapter initialisation panicked".into())),
        }
    })
    .clone()
    .map_err(|reason| DeviceError::NoAdapter { reason })
}

/// For tests: the wgpu device, or None (with the reason printed past the test harness's
/// capture) when no adapter exists or the `wgpu` feature is off. With STAC_REQUIRE_WGPU=1
/// (set by `.ci/run`, which builds with `--features wgpu`) either is a failure, so CI cannot
/// skip the wgpu tests silently.
#[cfg(test)]
pub(crate) fn wgpu_for_test(what: &str) -> Option<Device> {
    use std::io::Write;
    match init_device(DeviceChoice::Wgpu) {
        Ok(d) => Some(d),
        Err(e) => {
            if std::env::var("STAC_REQUIRE_WGPU").as_deref() == Ok("1") {
                panic!("STAC_REQUIRE_WGPU=1 but wgpu is unavailable: {e}");
            }
            let _ = writeln!(std::io::stderr(), "SKIPPED wgpu {what}: {e}");
            None
        }
    }
}

#[cfg(test)]
mod tests {

    use burn::tensor::{Tensor, TensorData};

    use super::*;

    /// A small matmul + tanh on `device`, compared with the same arithmetic on the host.
    fn check_device(device: &Device) {
        let a: Vec<f32> = (0..6).map(|i| 0.25 * i as f32 - 0.5).collect();
        let b: Vec<f32> = (0..12).map(|i| 0.1 * (i as f32).sin()).collect();
        let ta = Tensor::<2>::from_data(TensorData::new(a.clone(), [2, 3]), device);
        let tb = Tensor::<2>::from_data(TensorData::new(b.clone(), [3, 4]), device);
        let got: Vec<f32> = ta.matmul(tb).tanh().into_data().try_to_vec::<f32>().unwrap();
        for i in 0..2 {
            for j in 0..4 {
                let want = (0..3).map(|k| a[i * 3 + k] * b[k * 4 + j]).sum::<f32>().tanh();
                assert!((got[i * 4 + j] - want).abs() < 1e-5, "({i},{j}): {} vs {want}", got[i * 4 + j]);
            }
        }
    }

    #[test]
    fn cpu_backends_compute_correctly() {
        for c in DeviceChoice::built().into_iter().filter(|c| *c != DeviceChoice::Wgpu) {
            check_device(&init_device(c).unwrap());
        }
    }

    /// A backend left out of the build is a clear error naming the feature, not a panic.
    #[test]
    fn a_backend_left_out_of_the_build_says_how_to_rebuild() {
        for c in [DeviceChoice::Flex, DeviceChoice::Wgpu] {
            if !c.is_built() {
                let e = init_device(c).unwrap_err().to_string();
                assert!(e.contains(&format!("--features {}", c.name())), "{e}");
            }
        }
        assert!(DeviceChoice::Ndarray.is_built() && DeviceChoice::built()[0] == DeviceChoice::Ndarray);
    }

    /// Runs when a wgpu adapter exists (CI installs Mesa's lavapipe); otherwise prints
    /// why it is skipped. With STAC_REQUIRE_WGPU=1 (set by .ci/run) a missing adapter fails.
    #[test]
    fn wgpu_backend_computes_correctly_when_an_adapter_exists() {
        if let Some(device) = wgpu_for_test("test") {
            check_device(&device);
        }
    }
}
