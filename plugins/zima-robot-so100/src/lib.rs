//! The SO-100 arm as a third-party zima embodiment plugin.
//!
//! Everything a new robot needs: its URDF (`robot/so100.urdf`), its mapping file
//! (`robot/so100.toml`) and this plugin, which registers the embodiment `so100`.
//!
//! ```
//! use zima_core::{Embodiment, Registry};
//! let reg = Registry::with_plugins(vec![Box::new(zima_robot_so100::So100Plugin)]).unwrap();
//! assert_eq!(reg.names::<dyn Embodiment>(), ["so100"]);
//! ```
#![warn(missing_docs)]
#![forbid(unsafe_code)]

use zima_core::plugin::{Plugin, Registry, RegistryError};

/// The robot description, compiled in.
pub const URDF: &str = include_str!("../robot/so100.urdf");
/// The slot mapping, compiled in.
pub const MAPPING: &str = include_str!("../robot/so100.toml");

/// Registers the embodiment `so100` (config keys `urdf`, `mapping`, `action` optional).
pub struct So100Plugin;

impl Plugin for So100Plugin {
    fn name(&self) -> &str {
        "zima-robot-so100"
    }

    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError> {
        zima_embodiments::builtin::register_urdf_embodiment(registry, "so100", URDF, MAPPING)
    }
}

/// Builds the SO-100 embodiment directly (without a registry).
pub fn so100() -> Result<zima_embodiments::UrdfEmbodiment, zima_embodiments::EmbodimentsError> {
    let m = zima_embodiments::Mapping::from_toml(MAPPING, "so100.toml")?;
    Ok(zima_embodiments::UrdfEmbodiment::from_urdf_str(URDF, Some(&m))?.with_name("so100"))
}
