//! Plugins, the component registry, and building a [`Pipeline`] from a [`PipelineConfig`].
//!
//! A [`Plugin`] registers named factories for any of the core traits; plugins declare the
//! plugins they depend on and [`Registry::with_plugins`] builds them in dependency order
//! (never in list order). Everything is linked statically; there is no dylib loading.
//!
//! ```
//! use zima_core::plugin::{Plugin, Registry, RegistryError};
//! use zima_core::scheduler::Scheduler;
//!
//! struct Mine;
//! impl Plugin for Mine {
//!     fn name(&self) -> &str { "mine" }
//!     fn build(&self, _registry: &mut Registry) -> Result<(), RegistryError> { Ok(()) }
//! }
//! let reg = Registry::with_plugins(vec![Box::new(Mine)]).unwrap();
//! assert_eq!(reg.plugins(), ["mine"]);
//! assert!(reg.names::<dyn Scheduler>().is_empty());
//! ```

use crate::config::{ComponentParams, ConfigError, PipelineConfig};
use crate::distill::Distiller;
use crate::embodiment::Embodiment;
use crate::model::{ActionHead, TextEncoder, Tokenizer, WorldModel};
use crate::scheduler::Scheduler;
use std::any::{Any, TypeId};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Errors of plugin registration.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum RegistryError {
    /// Two plugins with one name.
    #[error("plugin '{0}' is listed twice")]
    DuplicatePlugin(String),
    /// A declared dependency is not in the list.
    #[error("plugin '{plugin}' depends on '{dependency}', which is not among the plugins [{}]", available.join(", "))]
    MissingDependency {
        /// The plugin.
        plugin: String,
        /// Its missing dependency.
        dependency: String,
        /// Plugins that are present.
        available: Vec<String>,
    },
    /// Dependencies form a cycle.
    #[error("plugin dependencies form a cycle: {}", .0.join(" -> "))]
    DependencyCycle(Vec<String>),
    /// Two factories with the same role and name.
    #[error("{kind} '{name}' registered by plugin '{second}' was already registered by '{first}'")]
    DuplicateComponent {
        /// Role.
        kind: &'static str,
        /// Component name.
        name: String,
        /// First registrant.
        first: String,
        /// Second registrant.
        second: String,
    },
    /// A plugin's build failed.
    #[error("plugin '{plugin}' failed to build: {message}")]
    Build {
        /// The plugin.
        plugin: String,
        /// Why.
        message: String,
    },
}

/// A bundle of components, registered into a [`Registry`].
pub trait Plugin {
    /// Unique plugin name.
    fn name(&self) -> &str;
    /// Names of plugins that must be built before this one.
    fn dependencies(&self) -> Vec<String> {
        Vec::new()
    }
    /// Registers this plugin's factories.
    fn build(&self, registry: &mut Registry) -> Result<(), RegistryError>;
}

/// Depth-first topological ordering of plugins by declared dependencies.
struct Topo<'a> {
    plugins: &'a [Box<dyn Plugin>],
    by_name: &'a BTreeMap<String, usize>,
    done_before: &'a [String],
    available: &'a [String],
    /// 0 = unvisited, 1 = on the stack, 2 = done.
    state: Vec<u8>,
    stack: Vec<String>,
    order: Vec<usize>,
}

impl Topo<'_> {
    fn visit(&mut self, i: usize) -> Result<(), RegistryError> {
        if self.state[i] == 2 {
            return Ok(());
        }
        let name = self.plugins[i].name().to_string();
        if self.state[i] == 1 {
            let start = self.stack.iter().position(|s| *s == name).unwrap_or(0);
            let mut cycle = self.stack[start..].to_vec();
            cycle.push(name);
            return Err(RegistryError::DependencyCycle(cycle));
        }
        self.state[i] = 1;
        self.stack.push(name.clone());
        for dep in self.plugins[i].dependencies() {
            if self.done_before.contains(&dep) {
                continue;
            }
            match self.by_name.get(&dep) {
                Some(&j) => self.visit(j)?,
                None => {
                    return Err(RegistryError::MissingDependency {
                        plugin: name,
                        dependency: dep,
                        available: self.available.to_vec(),
                    })
                }
            }
        }
        self.stack.pop();
        self.state[i] = 2;
        self.order.push(i);
        Ok(())
    }
}

/// What a factory can see: the components built before it in the same pipeline.
#[derive(Clone, Copy, Default)]
pub struct BuildContext<'a> {
    /// The pipeline's embodiment, when built.
    pub embodiment: Option<&'a dyn Embodiment>,
    /// The pipeline's tokenizer, when built.
    pub tokenizer: Option<&'a dyn Tokenizer>,
    /// The pipeline's text encoder, when built.
    pub text_encoder: Option<&'a dyn TextEncoder>,
    /// The pipeline's world model, when built.
    pub world_model: Option<&'a dyn WorldModel>,
}

/// A factory of one component kind `T` (a trait object type).
pub type Factory<T> = Arc<dyn Fn(&ComponentParams, &BuildContext<'_>) -> Result<Box<T>, ConfigError> + Send + Sync>;

/// Named factories of one kind, with the plugin that registered each.
pub struct Factories<T: ?Sized> {
    map: BTreeMap<String, (String, Factory<T>)>,
}

impl<T: ?Sized> Default for Factories<T> {
    fn default() -> Self {
        Factories { map: BTreeMap::new() }
    }
}

/// A role a component can fill; implemented for each core trait object type, and by other
/// crates for roles of their own (an *extension role*: the runtime's robot I/O is one):
///
/// ```
/// use zima_core::plugin::{ComponentKind, Factories, Registry};
///
/// /// A role defined outside zima-core.
/// pub trait Gripper: Send + Sync {
///     fn width_m(&self) -> f64;
/// }
/// impl ComponentKind for dyn Gripper {
///     const KIND: &'static str = "gripper";
///     fn factories(r: &Registry) -> Option<&Factories<Self>> {
///         r.extension::<Self>()
///     }
///     fn factories_mut(r: &mut Registry) -> Option<&mut Factories<Self>> {
///         r.extension_mut::<Self>()
///     }
/// }
///
/// struct Parallel;
/// impl Gripper for Parallel {
///     fn width_m(&self) -> f64 { 0.08 }
/// }
/// let mut reg = Registry::new();
/// reg.register::<dyn Gripper>("parallel", |_, _| Ok(Box::new(Parallel))).unwrap();
/// assert_eq!(reg.names::<dyn Gripper>(), ["parallel"]);
/// assert!(reg.catalogue().iter().any(|(role, name, _)| *role == "gripper" && name == "parallel"));
/// ```
pub trait ComponentKind: 'static {
    /// The role's config section / display name.
    const KIND: &'static str;
    /// The registry's factories of this kind (`None`: an extension role nothing registered).
    fn factories(r: &Registry) -> Option<&Factories<Self>>;
    /// The registry's factories of this kind, mutably (an extension role's created empty when
    /// missing; `None` only if the registry's own bookkeeping is broken).
    fn factories_mut(r: &mut Registry) -> Option<&mut Factories<Self>>;
}

/// Implements [`ComponentKind`] for an extension role (a role trait defined outside zima-core;
/// see [`ComponentKind`]): `zima_core::extension_role!(dyn Gripper, "gripper");`.
#[macro_export]
macro_rules! extension_role {
    ($t:ty, $kind:literal) => {
        impl $crate::plugin::ComponentKind for $t {
            const KIND: &'static str = $kind;
            fn factories(r: &$crate::plugin::Registry) -> Option<&$crate::plugin::Factories<Self>> {
                r.extension::<Self>()
            }
            fn factories_mut(r: &mut $crate::plugin::Registry) -> Option<&mut $crate::plugin::Factories<Self>> {
                r.extension_mut::<Self>()
            }
        }
    };
}

macro_rules! component_kind {
    ($t:ty, $kind:literal, $field:ident) => {
        impl ComponentKind for $t {
            const KIND: &'static str = $kind;
            fn factories(r: &Registry) -> Option<&Factories<Self>> {
                Some(&r.$field)
            }
            fn factories_mut(r: &mut Registry) -> Option<&mut Factories<Self>> {
                Some(&mut r.$field)
            }
        }
    };
}

/// The factories of one extension role, type-erased, with what [`Registry::catalogue`] lists.
struct Extension {
    kind: &'static str,
    factories: Box<dyn Any + Send + Sync>,
    /// `(name, plugin)` of every factory.
    list: fn(&(dyn Any + Send + Sync)) -> Vec<(String, String)>,
}

fn list_factories<T: ?Sized + 'static>(f: &(dyn Any + Send + Sync)) -> Vec<(String, String)> {
    match f.downcast_ref::<Factories<T>>() {
        Some(f) => f.map.iter().map(|(n, (p, _))| (n.clone(), p.clone())).collect(),
        None => Vec::new(),
    }
}

/// Named factories for every core trait, filled by plugins.
#[derive(Default)]
pub struct Registry {
    plugins: Vec<String>,
    building: String,
    embodiments: Factories<dyn Embodiment>,
    tokenizers: Factories<dyn Tokenizer>,
    text_encoders: Factories<dyn TextEncoder>,
    world_models: Factories<dyn WorldModel>,
    action_heads: Factories<dyn ActionHead>,
    schedulers: Factories<dyn Scheduler>,
    distillers: Factories<dyn Distiller>,
    /// Roles defined outside zima-core, by the role's type.
    extensions: BTreeMap<TypeId, Extension>,
}

component_kind!(dyn Embodiment, "embodiment", embodiments);
component_kind!(dyn Tokenizer, "tokenizer", tokenizers);
component_kind!(dyn TextEncoder, "text_encoder", text_encoders);
component_kind!(dyn WorldModel, "world_model", world_models);
component_kind!(dyn ActionHead, "action_head", action_heads);
component_kind!(dyn Scheduler, "scheduler", schedulers);
component_kind!(dyn Distiller, "distiller", distillers);

impl Registry {
    /// An empty registry (no plugins).
    pub fn new() -> Registry {
        Registry::default()
    }

    /// Builds every plugin in dependency order.
    pub fn with_plugins(plugins: Vec<Box<dyn Plugin>>) -> Result<Registry, RegistryError> {
        let mut reg = Registry::new();
        reg.add_plugins(plugins)?;
        Ok(reg)
    }

    /// Adds plugins (in dependency order; dependencies may also be plugins added before).
    pub fn add_plugins(&mut self, plugins: Vec<Box<dyn Plugin>>) -> Result<(), RegistryError> {
        let mut by_name: BTreeMap<String, usize> = BTreeMap::new();
        for (i, p) in plugins.iter().enumerate() {
            let n = p.name().to_string();
            if by_name.insert(n.clone(), i).is_some() || self.plugins.contains(&n) {
                return Err(RegistryError::DuplicatePlugin(n));
            }
        }
        let available: Vec<String> = self.plugins.iter().cloned().chain(by_name.keys().cloned()).collect();
        let mut topo = Topo {
            plugins: &plugins,
            by_name: &by_name,
            done_before: &self.plugins,
            available: &available,
            state: vec![0u8; plugins.len()],
            stack: Vec::new(),
            order: Vec::with_capacity(plugins.len()),
        };
        for i in 0..plugins.len() {
            topo.visit(i)?;
        }
        let order = topo.order;
        for i in order {
            let p = &plugins[i];
            self.building = p.name().to_string();
            p.build(self)?;
            self.plugins.push(p.name().to_string());
        }
        self.building.clear();
        Ok(())
    }

    /// Plugin names in the order they were built.
    pub fn plugins(&self) -> &[String] {
        &self.plugins
    }

    /// Registers a factory for role `T` under `name`.
    pub fn register<T: ComponentKind + ?Sized>(
        &mut self,
        name: &str,
        factory: impl Fn(&ComponentParams, &BuildContext<'_>) -> Result<Box<T>, ConfigError> + Send + Sync + 'static,
    ) -> Result<(), RegistryError> {
        let plugin = if self.building.is_empty() { "<direct>".to_string() } else { self.building.clone() };
        let Some(f) = T::factories_mut(self) else {
            return Err(RegistryError::Build {
                plugin,
                message: format!("the registry has no factories of role '{}'", T::KIND),
            });
        };
        if let Some((first, _)) = f.map.get(name) {
            return Err(RegistryError::DuplicateComponent {
                kind: T::KIND,
                name: name.into(),
                first: first.clone(),
                second: plugin,
            });
        }
        f.map.insert(name.to_string(), (plugin, Arc::new(factory)));
        Ok(())
    }

    /// Registered names of role `T`, sorted.
    pub fn names<T: ComponentKind + ?Sized>(&self) -> Vec<String> {
        T::factories(self).map(|f| f.map.keys().cloned().collect()).unwrap_or_default()
    }

    /// The plugin that registered component `name` of role `T`.
    pub fn provider<T: ComponentKind + ?Sized>(&self, name: &str) -> Option<&str> {
        T::factories(self)?.map.get(name).map(|(p, _)| p.as_str())
    }

    /// The factories of the extension role `T` (see [`ComponentKind`]), if any were registered.
    pub fn extension<T: ComponentKind + ?Sized>(&self) -> Option<&Factories<T>> {
        self.extensions.get(&TypeId::of::<T>())?.factories.downcast_ref::<Factories<T>>()
    }

    /// The factories of the extension role `T`, created empty on first use (always `Some`: the
    /// entry under `T`'s type id is a `Factories<T>`).
    pub fn extension_mut<T: ComponentKind + ?Sized>(&mut self) -> Option<&mut Factories<T>> {
        let e = self.extensions.entry(TypeId::of::<T>()).or_insert_with(|| Extension {
            kind: T::KIND,
            factories: Box::new(Factories::<T>::default()),
            list: list_factories::<T>,
        });
        e.factories.downcast_mut::<Factories<T>>()
    }

    /// Every registered component as `(role, name, plugin)`.
    pub fn catalogue(&self) -> Vec<(&'static str, String, String)> {
        fn add<T: ComponentKind + ?Sized>(r: &Registry, out: &mut Vec<(&'static str, String, String)>) {
            for (n, (p, _)) in T::factories(r).iter().flat_map(|f| &f.map) {
                out.push((T::KIND, n.clone(), p.clone()));
            }
        }
        let mut out = Vec::new();
        add::<dyn Embodiment>(self, &mut out);
        add::<dyn Tokenizer>(self, &mut out);
        add::<dyn TextEncoder>(self, &mut out);
        add::<dyn WorldModel>(self, &mut out);
        add::<dyn ActionHead>(self, &mut out);
        add::<dyn Scheduler>(self, &mut out);
        add::<dyn Distiller>(self, &mut out);
        let mut ext: Vec<_> = self.extensions.values().collect();
        ext.sort_by_key(|e| e.kind);
        for e in ext {
            out.extend((e.list)(e.factories.as_ref()).into_iter().map(|(n, p)| (e.kind, n, p)));
        }
        out
    }

    /// Builds one component of role `T` from its config section.
    pub fn build<T: ComponentKind + ?Sized>(
        &self,
        params: &ComponentParams,
        ctx: &BuildContext<'_>,
    ) -> Result<Box<T>, ConfigError> {
        let name = params.component()?;
        match T::factories(self).and_then(|f| f.map.get(name)) {
            Some((_, f)) => f(params, ctx),
            None => Err(ConfigError::UnknownComponent {
                file: params.file().into(),
                key: params.key_path("component"),
                kind: T::KIND.into(),
                name: name.into(),
                registered: self.names::<T>(),
            }),
        }
    }

    fn build_opt<T: ComponentKind + ?Sized>(
        &self,
        config: &PipelineConfig,
        ctx: &BuildContext<'_>,
    ) -> Result<Option<Box<T>>, ConfigError> {
        config.section(T::KIND).map(|p| self.build::<T>(&p, ctx)).transpose()
    }

    /// Builds every role section present in `config`, in the order of
    /// [`crate::config::ROLE_SECTIONS`]; each factory sees the components built before it.
    pub fn build_pipeline(&self, config: &PipelineConfig) -> Result<Pipeline, ConfigError> {
        let mut ctx = BuildContext::default();
        let embodiment = self.build_opt::<dyn Embodiment>(config, &ctx)?;
        ctx.embodiment = embodiment.as_deref();
        let tokenizer = self.build_opt::<dyn Tokenizer>(config, &ctx)?;
        ctx.tokenizer = tokenizer.as_deref();
        let text_encoder = self.build_opt::<dyn TextEncoder>(config, &ctx)?;
        ctx.text_encoder = text_encoder.as_deref();
        let world_model = self.build_opt::<dyn WorldModel>(config, &ctx)?;
        ctx.world_model = world_model.as_deref();
        let action_head = self.build_opt::<dyn ActionHead>(config, &ctx)?;
        let scheduler = self.build_opt::<dyn Scheduler>(config, &ctx)?;
        let distiller = self.build_opt::<dyn Distiller>(config, &ctx)?;
        Ok(Pipeline {
            name: config.name.clone(),
            config: config.clone(),
            embodiment,
            tokenizer,
            text_encoder,
            world_model,
            action_head,
            scheduler,
            distiller,
        })
    }
}

/// The components a config chose, built.
pub struct Pipeline {
    /// Pipeline name.
    pub name: String,
    /// The config it was built from.
    pub config: PipelineConfig,
    /// `[embodiment]`.
    pub embodiment: Option<Box<dyn Embodiment>>,
    /// `[tokenizer]`.
    pub tokenizer: Option<Box<dyn Tokenizer>>,
    /// `[text_encoder]`.
    pub text_encoder: Option<Box<dyn TextEncoder>>,
    /// `[world_model]`.
    pub world_model: Option<Box<dyn WorldModel>>,
    /// `[action_head]`.
    pub action_head: Option<Box<dyn ActionHead>>,
    /// `[scheduler]`.
    pub scheduler: Option<Box<dyn Scheduler>>,
    /// `[distiller]`.
    pub distiller: Option<Box<dyn Distiller>>,
}

impl Pipeline {
    /// Errors naming the missing section when a command needs a role the config left out.
    pub fn require<'a, T: ?Sized>(
        &self,
        part: &'a Option<Box<T>>,
        section: &str,
        why: &str,
    ) -> Result<&'a T, ConfigError> {
        part.as_deref().ok_or_else(|| ConfigError::MissingKey {
            file: self.config.file.clone(),
            key: section.into(),
            expected: format!("a [{section}] section ({why})"),
        })
    }
}
