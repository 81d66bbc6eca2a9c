//! Device choice in configuration files.

use serde::{Deserialize, Serialize};

/// Where a model runs. Training (backward) always runs on the CPU; `Wgpu` runs the forward
/// pass on a GPU through wgpu (crate feature `gpu`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Device {
    /// faer GEMM + rayon on the CPU.
    #[default]
    Cpu,
    /// WGSL compute through wgpu (Vulkan/Metal/DX12/GL; lavapipe in CI).
    Wgpu,
}

impl std::str::FromStr for Device {
    type Err = super::EngineError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "cpu" => Ok(Device::Cpu),
            "wgpu" | "gpu" => Ok(Device::Wgpu),
            other => Err(super::error::invalid(
                "Device::from_str",
                format!("unknown device `{other}` (expected `cpu` or `wgpu`)"),
            )),
        }
    }
}
