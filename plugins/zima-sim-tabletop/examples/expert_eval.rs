//! Expert success rate per task: `cargo run --release -p zima-sim-tabletop --example expert_eval -- [seeds]`.

use zima_sim_tabletop::{run_episode, tasks, SimConfig, TabletopSim};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let seeds: u64 = std::env::args().nth(1).map(|s| s.parse()).transpose()?.unwrap_or(50);
    let mut sim = TabletopSim::new(SimConfig::default())?;
    let t = std::time::Instant::now();
    let mut total_steps = 0;
    for task in tasks::all() {
        let mut ok = 0;
        let mut fails = Vec::new();
        let mut steps = 0;
        for seed in 0..seeds {
            let r = run_episode(&mut sim, &task, seed)?;
            steps += r.steps;
            if r.success {
                ok += 1
            } else {
                fails.push(seed)
            }
        }
        total_steps += steps;
        println!(
            "{:<45} {:>5.1}%  mean steps {:>5.1}  failed seeds {:?}",
            task.name,
            100.0 * ok as f64 / seeds as f64,
            steps as f64 / seeds as f64,
            &fails[..fails.len().min(10)]
        );
    }
    let dt = t.elapsed().as_secs_f64();
    println!("{} steps in {:.2} s ({:.1} us/step incl. expert IK)", total_steps, dt, dt * 1e6 / total_steps as f64);
    Ok(())
}
