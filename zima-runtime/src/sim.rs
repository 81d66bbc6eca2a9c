//! The built-in tabletop simulator (`plugins/zima-sim-tabletop`) as a [`Robot`] the executor
//! drives exactly like a real one: each command advances the simulator by one control period,
//! each observation renders its three views.
//!
//! The simulator is shared behind a mutex so that evaluation code (success checks, experts that
//! plan from privileged state) can look at the same world the executor controls.

use crate::executor::{Robot, RobotObservation};
use std::sync::{Arc, Mutex};
use zima_sim_tabletop::TabletopSim;

/// A shared simulator.
pub type SharedSim = Arc<Mutex<TabletopSim>>;

/// The simulator as robot I/O.
pub struct SimRobot {
    sim: SharedSim,
}

impl SimRobot {
    /// Wraps a shared simulator.
    pub fn new(sim: SharedSim) -> SimRobot {
        SimRobot { sim }
    }

    /// The shared simulator.
    pub fn sim(&self) -> SharedSim {
        self.sim.clone()
    }
}

impl Robot for SimRobot {
    fn observe(&mut self) -> Result<RobotObservation, String> {
        let sim = self.sim.lock().map_err(|_| "simulator lock poisoned".to_string())?;
        let o = sim.observe().map_err(|e| e.to_string())?;
        Ok(RobotObservation { views: o.views, state: o.state, velocity: None, instruction: o.instruction, stamp: o.stamp })
    }

    fn command(&mut self, command: &[f64]) -> Result<(), String> {
        let mut sim = self.sim.lock().map_err(|_| "simulator lock poisoned".to_string())?;
        sim.step(command).map(|_| ()).map_err(|e| e.to_string())
    }
}
