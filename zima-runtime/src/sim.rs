//! The built-in tabletop simulator (`plugins/zima-sim-tabletop`) as a [`Robot`] the executor
//! drives exactly like a real one: each command advances the simulator by one control period,
//! each observation renders its three views.
//!
//! The simulator is shared behind a mutex so that evaluation code (success checks, experts that
//! plan from privileged state) can look at the same world the executor controls.

use crate::executor::{FastBranch, Robot, RobotObservation, RuntimeError};
use std::sync::{Arc, Mutex};
use zima_sim_tabletop::TabletopSim;

/// A shared simulator.
pub type SharedSim = Arc<Mutex<TabletopSim>>;

/// The simulator as robot I/O.
pub struct SimRobot {
    sim: SharedSim,
    snapshots: Option<Snapshots>,
}

impl SimRobot {
    /// Wraps a shared simulator.
    pub fn new(sim: SharedSim) -> SimRobot {
        SimRobot { sim, snapshots: None }
    }

    /// The shared simulator.
    pub fn sim(&self) -> SharedSim {
        self.sim.clone()
    }
}

impl Robot for SimRobot {
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError> {
        let sim = self.sim.lock().map_err(|_| RuntimeError::robot("simulator lock poisoned"))?;
        let o = sim.observe().map_err(|e| RuntimeError::robot(e.to_string()))?;
        if let Some(ring) = &self.snapshots {
            let mut ring = ring.lock().map_err(|_| RuntimeError::robot("snapshot lock poisoned"))?;
            if ring.len() == SNAPSHOTS {
                ring.pop_front();
            }
            ring.push_back(sim.clone());
        }
        Ok(RobotObservation {
            views: o.views,
            state: o.state,
            velocity: None,
            instruction: o.instruction,
            stamp: o.stamp,
        })
    }

    fn command(&mut self, command: &[f64]) -> Result<(), RuntimeError> {
        let mut sim = self.sim.lock().map_err(|_| RuntimeError::robot("simulator lock poisoned"))?;
        sim.step(command).map(|_| ()).map_err(|e| RuntimeError::robot(e.to_string()))
    }
}

/// The simulator's states at its latest observations, oldest first ([`SimRobot::with_snapshots`]).
pub type Snapshots = Arc<Mutex<std::collections::VecDeque<TabletopSim>>>;

/// Observations a [`Snapshots`] ring keeps.
const SNAPSHOTS: usize = 64;

impl SimRobot {
    /// Wraps a shared simulator and keeps a copy of it at each of its latest observations, so a
    /// branch that plans from privileged state ([`ExpertBranch`]) plans from the scene its
    /// observation showed, not from wherever the control clock has moved it since.
    pub fn with_snapshots(sim: SharedSim, snapshots: Snapshots) -> SimRobot {
        SimRobot { sim, snapshots: Some(snapshots) }
    }
}

/// The scripted expert as the executor's Fast branch: the upper bound of what a chunked policy
/// can do through the runtime (executor, prefix, execution horizon, safety projection).
///
/// Each chunk is the expert's own rollout on a copy of the simulator as the chunk's observation
/// saw it: the committed prefix is stepped first (the expert watching), then the expert's
/// commands. One expert plans the whole episode: each chunk continues from the expert's state
/// at its observation's step in the previous rollout, so the plan is made once, as in the
/// expert's own episodes. With `ticks_per_action` set, the chunk keeps only the commands at a
/// model chunk's steps ([`crate::policy::action_ticks`]) and interpolates between them
/// ([`crate::policy::spread_over_ticks`]), as a trained head's chunk is executed.
pub struct ExpertBranch {
    snapshots: Snapshots,
    horizon: usize,
    model_steps: Option<(usize, usize)>,
    track: Mutex<Option<(usize, Vec<zima_sim_tabletop::Expert>)>>,
}

impl ExpertBranch {
    /// An expert branch over `snapshots` (the ones its episode's [`SimRobot::with_snapshots`] records), with
    /// chunks of `horizon` ticks; `model_steps = Some((h, r))`: keep `h` commands at the ticks
    /// of a model chunk with `r` ticks per action and interpolate between them.
    pub fn new(snapshots: Snapshots, horizon: usize, model_steps: Option<(usize, usize)>) -> ExpertBranch {
        let horizon = match model_steps {
            Some((h, r)) => crate::policy::action_ticks(h, r.max(1)).last().map_or(0, |t| t + 1),
            None => horizon,
        };
        ExpertBranch { snapshots, horizon, model_steps, track: Mutex::new(None) }
    }

    fn snapshot(&self, state: &[f64]) -> Result<TabletopSim, RuntimeError> {
        let ring = self.snapshots.lock().map_err(|_| RuntimeError::robot("snapshot lock poisoned"))?;
        ring.iter()
            .rev()
            .find(|s| s.state().as_slice() == state)
            .cloned()
            .ok_or_else(|| RuntimeError::robot("no simulator snapshot for this observation"))
    }
}

impl FastBranch for ExpertBranch {
    fn horizon(&self) -> usize {
        self.horizon
    }

    fn label(&self) -> &str {
        "expert"
    }

    fn chunk(
        &self,
        obs: &RobotObservation,
        _guidance: Option<&zima_core::model::Guidance>,
        prefix: &[Vec<f64>],
        _seed: u64,
    ) -> Result<zima_core::embodiment::NativeChunk, RuntimeError> {
        let mut sim = self.snapshot(&obs.state)?;
        let start = sim.steps();
        let mut track = self.track.lock().map_err(|_| RuntimeError::robot("expert lock poisoned"))?;
        let mut expert = match track.as_ref() {
            Some((s0, states)) if start >= *s0 && start - s0 < states.len() => states[start - s0].clone(),
            _ => zima_sim_tabletop::Expert::new(),
        };
        let mut states = vec![expert.clone()];
        let mut values = Vec::new();
        let mut dim = 0;
        for t in 0..self.horizon {
            let own = expert.act(&sim).map_err(|e| RuntimeError::robot(e.to_string()))?;
            let cmd = prefix.get(t).cloned().unwrap_or(own);
            dim = cmd.len();
            sim.step(&cmd).map_err(|e| RuntimeError::robot(e.to_string()))?;
            values.extend_from_slice(&cmd);
            states.push(expert.clone());
        }
        *track = Some((start, states));
        if let Some((h, r)) = self.model_steps {
            let at = crate::policy::action_ticks(h, r.max(1));
            let steps: Vec<f64> = at.iter().flat_map(|&t| values[t * dim..(t + 1) * dim].to_vec()).collect();
            let mut spread = crate::policy::spread_over_ticks(&steps, dim, &at);
            for (k, p) in prefix.iter().enumerate() {
                if p.len() == dim && (k + 1) * dim <= spread.len() {
                    spread[k * dim..(k + 1) * dim].copy_from_slice(p);
                }
            }
            values = spread;
        }
        Ok(zima_core::embodiment::NativeChunk { dim, values })
    }
}
