//! The built-in tabletop simulator (`plugins/zima-sim-tabletop`) as a [`Robot`] the executor
//! drives exactly like a real one: each command advances the simulator by one control period,
//! each observation renders its three views.
//!
//! The simulator is shared behind a mutex so that evaluation code (success checks, experts that
//! plan from privileged state) can look at the same world the executor controls.

use crate::executor::{Robot, RobotObservation, RuntimeError};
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
    fn observe(&mut self) -> Result<RobotObservation, RuntimeError> {
        let sim = self.sim.lock().map_err(|_| RuntimeError::robot("simulator lock poisoned"))?;
        let o = sim.observe().map_err(|e| RuntimeError::robot(e.to_string()))?;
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
