//! The `zima` command line over any set of plugins: [`main`] parses the arguments, builds the
//! registry from the plugins it is given and runs the command. The default `zima` binary
//! (`src/bin/zima.rs`) passes this repository's plugin group; a robot crate ships its own
//! binary the same way (`plugins/zima-robot-so100/examples/zima-so100.rs`).
//!
//! Run `zima --help` or `zima <command> --help` for what each command does.

use crate::cli;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;
use zima_core::plugin::{Plugin, Registry};

#[derive(Parser)]
#[command(
    name = "zima",
    version,
    about = "World Action Models in Rust: train, evaluate and run Slow/Fast robot policies."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List every plugin of this binary and the components it registers (JSON).
    Plugins,
    /// Build every component a pipeline config names and report them (JSON); fails with the
    /// file, key and expectation on a bad config.
    Check {
        /// The pipeline config (TOML).
        #[arg(long)]
        config: PathBuf,
    },
    /// Robots from URDF: print FK of every link, or the tree, slot mapping and mask.
    Embodiment {
        #[command(subcommand)]
        command: EmbodimentCommand,
    },
    /// Models: sizes and configs of the presets.
    Model {
        #[command(subcommand)]
        command: ModelCommand,
    },
    /// Datasets: inspect recordings.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Fit the normaliser (robust 1st/99th percentiles of states and chunk-relative actions)
    /// of the config's embodiment over MCAP episodes and write it as JSON.
    Stats {
        /// Pipeline config naming the `[embodiment]` (and optionally `[topics]`).
        #[arg(long)]
        config: PathBuf,
        /// Output file.
        #[arg(long, default_value = "normalizer.json")]
        out: PathBuf,
        /// Action horizon H of the chunks.
        #[arg(long, default_value_t = 24)]
        horizon: usize,
        /// MCAP files or rosbag2 folders (`metadata.yaml` + MCAP files).
        #[arg(required = true)]
        files: Vec<PathBuf>,
    },
    /// Serve a pipeline's policy over the openpi websocket protocol (what `openpi-client`'s
    /// `WebsocketClientPolicy` speaks), with `GET /healthz`. Prints `listening on HOST:PORT`.
    Serve {
        /// The pipeline config (TOML) with every model role and an optional `[policy]` section.
        #[arg(long)]
        config: PathBuf,
        /// Address to bind.
        #[arg(long, default_value = "127.0.0.1")]
        host: String,
        /// Port (0 = any free port).
        #[arg(long, default_value_t = 8000)]
        port: u16,
        /// Require this API key (`Authorization: Api-Key <key>`); also read from `ZIMA_API_KEY`.
        #[arg(long)]
        api_key: Option<String>,
    },
    /// Train one stage (tokenizer, video, video_action, post, fast, distill_slow, distill_fast)
    /// from a pipeline config with a `[train]` section; resumes from the run folder's last
    /// checkpoint; ends with one JSON line: stage, steps, first and last loss, samples/s. A
    /// `post` stage with `[train] adapter = { slots = […], … }` also learns a native ↔ unified
    /// adapter for a robot new to the model and writes `<out>/adapter.safetensors`.
    Train {
        /// The stage config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
        /// A wall-time budget in minutes, in place of the config's `[train] max_minutes`.
        #[arg(long)]
        max_minutes: Option<f64>,
    },
    /// DMD step distillation (docs/design.md §6), one stage per config: the `zima train` runner for a
    /// config whose `train.stage` is `distill_slow` or `distill_fast` (any other stage is an
    /// error). The order is sequential: first `distill_slow` distils the post-trained Slow
    /// (8 → 2 steps) into `<out>/slow.safetensors`; then `distill_fast`, with
    /// `[world_model] checkpoint` naming that distilled Slow, distils the Fast head, whose step
    /// `j` reads the guidance the distilled Slow exports at its step `j`. Resumes like
    /// `zima train` and ends with the same JSON line.
    Distill {
        /// The stage config (TOML) with `train.stage = "distill_slow"` or `"distill_fast"`.
        #[arg(long)]
        config: PathBuf,
        /// No progress bar.
        #[arg(long)]
        quiet: bool,
    },
    /// Run a pipeline's policy on a robot through the asynchronous executor (Slow thread, Fast
    /// thread, control clock, safety projection). The robot I/O is a registered `robot`
    /// component (`zima plugins` lists them): the built-in tabletop simulator `sim` (one task
    /// episode), a ROS 2 robot `ros2` (topics, QoS and domain from the config's `[ros2]`
    /// section; runs until `--seconds`, Ctrl-C or SIGTERM), or a plugin's own. Prints one JSON line:
    /// control rate, Fast latency, guidance rate, held ticks (and success, steps on the
    /// simulator).
    Run {
        /// The pipeline config (TOML) with every model role.
        #[arg(long)]
        config: PathBuf,
        /// The robot I/O by its registered name (default: the config's `[robot] component`,
        /// else `sim`).
        #[arg(long)]
        robot: Option<String>,
        /// Simulator task (`zima_sim_tabletop::tasks`); default the first seen task.
        #[arg(long)]
        task: Option<String>,
        /// Simulator scene seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Control rate (Hz).
        #[arg(long, default_value_t = 30.0)]
        control_hz: f64,
        /// Slow refresh rate (Hz).
        #[arg(long, default_value_t = 2.0)]
        slow_hz: f64,
        /// Committed prefix (ticks).
        #[arg(long, default_value_t = 2)]
        prefix: usize,
        /// Wall-time limit (s).
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// ROS 2: how long to wait for the first JointState (s).
        #[arg(long, default_value_t = 10.0)]
        wait: f64,
        /// The Slow-only baseline (no Fast head).
        #[arg(long)]
        slow_only: bool,
        /// Record the run to this MCAP file (replayable with `zima replay`).
        #[arg(long)]
        record: Option<PathBuf>,
    },
    /// Re-run a policy on a recording made by `zima run --record` (or `zima eval`'s recorder):
    /// every Slow rollout and Fast chunk on its recorded observation, prefix and noise seed,
    /// then the safety projection; reports whether the actions match as one JSON line and
    /// exits non-zero when they do not.
    Replay {
        /// The recording (MCAP).
        file: PathBuf,
        /// The policy's pipeline config (the same models and `[policy]` as the recorded run).
        #[arg(long)]
        config: PathBuf,
        /// Largest absolute difference accepted (native units).
        #[arg(long, default_value_t = 1e-9)]
        tolerance: f64,
    },
    /// Evaluate a policy config closed-loop on the simulator's seen, video-only and unseen
    /// splits (N episodes per task, scene seeds from `--seed`), with the random policy and the
    /// scripted expert on the same scenes; ends with one JSON line `{"seen": …, "video_only": …,
    /// "unseen": …, "random": {…}, "expert": {…}, "control_hz": x}` (per split: task-macro
    /// success, episodes, 95% Wilson interval, mean goal distance, per-task counts).
    Eval {
        /// The policy's pipeline config (TOML) with every model role and a `[policy]` section.
        #[arg(long)]
        config: PathBuf,
        /// The flags.
        #[command(flatten)]
        opts: cli::eval::EvalOptions,
    },
    /// The main job on the built-in default: runs every stage of the pipeline this build has
    /// (data, statistics, …), says which stages are not built yet, ends with one JSON line.
    Demo(DemoArgs),
}

#[derive(Subcommand)]
enum EmbodimentCommand {
    /// FK of every link frame (root at the origin) as JSON
    /// `{"links": {name: {"position": [x,y,z], "quaternion_xyzw": [x,y,z,w]}}}`.
    Fk {
        /// The robot's URDF.
        urdf: PathBuf,
        /// A JSON file with an object of joint name → position (unlisted joints are 0).
        #[arg(long)]
        joints: PathBuf,
    },
    /// The kinematic tree, the proposed (or overridden) slot mapping, the 100-D mask and the
    /// limits the safety projection enforces (per command dim; each arm's workspace box and
    /// floor) as JSON.
    Inspect {
        /// The robot's URDF, or a built-in robot's name (`franka_droid`, …).
        urdf: PathBuf,
        /// A mapping override file (TOML).
        #[arg(long)]
        mapping: Option<PathBuf>,
    },
}

#[derive(Subcommand)]
enum ModelCommand {
    /// Parameter counts of the Slow and Fast DiTs of a preset (`tiny`, `small`, `paper`),
    /// computed from shapes only (nothing is allocated), with a per-group breakdown, as JSON.
    Info {
        /// The preset.
        #[arg(long, default_value = zima_models::config::DEFAULT_PRESET)]
        preset: String,
    },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Episodes, per-topic message counts, duration, instructions with their time spans and
    /// the errors found, as JSON.
    Inspect {
        /// The MCAP file, a rosbag2 folder (`metadata.yaml` + MCAP files) or a LeRobot v3
        /// dataset folder (`meta/info.json`).
        file: PathBuf,
        /// A pipeline config whose `[topics]` section names the topics (and the action source).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Writes the complete robot episodes of recordings as a new LeRobot v3 dataset (cameras as
    /// `image` features) that `lerobot` loads; prints what it wrote as JSON.
    ExportLerobot {
        /// MCAP files, rosbag2 folders or LeRobot datasets.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// The new dataset folder (must not exist).
        #[arg(long)]
        out: PathBuf,
        /// A pipeline config whose `[topics]` section names the topics.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Frames per second (default: the first camera's frame rate, rounded).
        #[arg(long)]
        fps: Option<f64>,
        /// `robot_type` in `meta/info.json` (default: the episodes' embodiment).
        #[arg(long)]
        robot_type: Option<String>,
    },
}

/// `zima demo`: the whole pipeline on the built-in simulator (see [`cli::demo`]).
#[derive(clap::Args)]
struct DemoArgs {
    /// A much shorter run (used by CI): the reach tasks on two scenes each, evaluated on those
    /// training scenes; fails unless the trained Slow + Fast policy succeeds there more often
    /// than the random one.
    #[arg(long)]
    smoke: bool,
    /// Folder for run outputs.
    #[arg(long, default_value = "runs")]
    out: PathBuf,
    /// Seed of the generated data.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Evaluation episodes per task (new scenes; the smoke: its own training scenes).
    #[arg(long, default_value_t = 10)]
    episodes: usize,
    /// Evaluation episodes run at once (each with its own simulator and runtime threads).
    #[arg(long, default_value_t = 4)]
    eval_workers: usize,
    /// Multiply every training stage's step count (longer runs).
    #[arg(long, default_value_t = 1.0)]
    steps_scale: f64,
    /// Only these task kinds, comma-separated name prefixes (`reach`, `push`, `pick_place`,
    /// `stack`, `drawer`, or a whole name such as `reach/red_disc`), for data and evaluation.
    #[arg(long, value_delimiter = ',')]
    tasks: Option<Vec<String>>,
    /// Scene seeds of scripted data per task (default: 2 for --smoke, 8 otherwise).
    #[arg(long)]
    data_seeds: Option<u64>,
    /// The models' preset (`zima model info --preset P` counts it; default: the demo's).
    #[arg(long)]
    preset: Option<String>,
    /// The tokenizer: `vae` (trained by the demo) or `patch` (raw pixels, with a `-px` preset).
    #[arg(long, value_parser = ["vae", "patch"])]
    tokenizer: Option<String>,
    /// Gaussian noise on the normalised state the Fast heads read in training.
    #[arg(long)]
    state_noise: Option<f32>,
    /// How the Fast heads see the frames: `conv` (a CNN on the newest frame, no patch tokens;
    /// the default), `keypoints` (spatial-softmax keypoints and the patch tokens) or `tokens`
    /// (the patch tokens alone; the smoke's default).
    #[arg(long, value_parser = ["conv", "keypoints", "tokens"])]
    perception: Option<String>,
    /// Keypoints per view of `--perception keypoints` (0: none; default 16).
    #[arg(long)]
    keypoints: Option<usize>,
    /// Whether the Fast heads read the robot state (default false).
    #[arg(long)]
    fast_state: Option<bool>,
}

impl DemoArgs {
    fn options(self) -> cli::demo::DemoOptions {
        cli::demo::DemoOptions {
            smoke: self.smoke,
            out: self.out,
            seed: self.seed,
            episodes: self.episodes,
            eval_workers: self.eval_workers,
            steps_scale: self.steps_scale,
            tasks: self.tasks,
            data_seeds: self.data_seeds,
            preset: self.preset,
            tokenizer: self.tokenizer,
            state_noise: self.state_noise,
            perception: self.perception,
            keypoints: self.keypoints,
            fast_state: self.fast_state,
        }
    }
}

/// `zima demo`: runs it and prints its summary; the smoke fails on its learning check.
/// The `[topics]` of a pipeline config, or the defaults without one.
fn topic_map(config: Option<&std::path::Path>) -> anyhow::Result<zima_train::data::TopicMap> {
    Ok(match config {
        Some(c) => zima_train::data::TopicMap::from_config(&zima_core::config::PipelineConfig::from_file(c)?)?,
        None => zima_train::data::TopicMap::default(),
    })
}

fn demo(reg: &Registry, args: DemoArgs) -> anyhow::Result<()> {
    let smoke = args.smoke;
    let summary = cli::demo::run(reg, &args.options())?;
    crate::say!("{}", serde_json::to_string(&summary)?);
    if smoke && summary["learning_check"]["passed"] != true {
        anyhow::bail!("the smoke's learning check failed: the trained Slow + Fast policy did not solve more of its training scenes than the random one ({})", summary["learning_check"]);
    }
    Ok(())
}

fn run(cli: Cli, reg: &Registry) -> anyhow::Result<()> {
    match cli.command {
        Command::Plugins => {
            crate::say!("{}", serde_json::to_string_pretty(&cli::pipeline::plugins_report(reg))?);
        }
        Command::Check { config } => {
            crate::say!("{}", serde_json::to_string_pretty(&cli::pipeline::check_report(reg, &config)?)?);
        }
        Command::Embodiment { command } => {
            let report = match command {
                EmbodimentCommand::Fk { urdf, joints } => {
                    let text = std::fs::read_to_string(&joints)
                        .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", joints.display()))?;
                    zima_embodiments::fk_report(&urdf, &text)?
                }
                EmbodimentCommand::Inspect { urdf, mapping } => {
                    zima_embodiments::inspect_report(&urdf, mapping.as_deref())?
                }
            };
            crate::say!("{}", serde_json::to_string_pretty(&report)?);
        }
        Command::Model { command: ModelCommand::Info { preset } } => {
            let info = zima_models::config::model_info(&preset)?;
            crate::say!("{}", serde_json::to_string_pretty(&info)?);
        }
        Command::Dataset { command: DatasetCommand::Inspect { file, config } } => {
            let report = zima_train::data::inspect_report_with(&file, &topic_map(config.as_deref())?)?;
            crate::say!("{}", serde_json::to_string_pretty(&report)?);
        }
        Command::Dataset { command: DatasetCommand::ExportLerobot { files, out, config, fps, robot_type } } => {
            let options = zima_train::data::lerobot::ExportOptions { fps, robot_type };
            let report = zima_train::data::lerobot::export(&files, &topic_map(config.as_deref())?, &out, &options)?;
            crate::say!("{}", serde_json::to_string(&report)?);
        }
        Command::Stats { config, out, horizon, files } => {
            let report = cli::pipeline::stats(reg, &config, &files, horizon, &out)?;
            crate::say!("{}", serde_json::to_string(&report)?);
        }
        Command::Serve { config, host, port, api_key } => {
            let policy = crate::policy::PipelinePolicy::from_config(reg, &config)?;
            let api_key = api_key.or_else(|| std::env::var("ZIMA_API_KEY").ok().filter(|k| !k.is_empty()));
            let limits = crate::server::ServerLimits::from_config(&config)?;
            let server = crate::server::PolicyServer::start(
                std::sync::Arc::new(policy),
                crate::server::ServerConfig { host, port, api_key, limits },
            )?;
            crate::say!("listening on {}", server.addr());
            server.wait();
        }
        Command::Train { config, quiet, max_minutes } => {
            let job = cli::train::job()?;
            let (rank, ranks) = (job.comm.rank(), job.comm.size());
            match cli::train::train_in(reg, &config, !quiet && rank == 0, max_minutes, job.clone()) {
                Ok(summary) if rank == 0 => crate::say!("{}", serde_json::to_string(&summary)?),
                Ok(_) => {}
                // the other ranks wait in a collective: the job ends here, all of it
                Err(e) if ranks > 1 => {
                    eprintln!("zima: rank {rank} of {ranks}: {e:#}");
                    job.comm.abort(1)
                }
                Err(e) => return Err(e),
            }
        }
        Command::Distill { config, quiet } => {
            let summary = cli::train::distill(reg, &config, !quiet)?;
            crate::say!("{}", serde_json::to_string(&summary)?);
        }
        Command::Run { config, robot, task, seed, control_hz, slow_hz, prefix, seconds, wait, slow_only, record } => {
            let opts = cli::run::RunOptions {
                config,
                robot,
                task,
                seed,
                control_hz,
                slow_hz,
                prefix,
                seconds,
                wait_s: wait,
                record,
                slow_only,
            };
            let result = cli::run::run(reg, &opts)?;
            crate::say!("{}", serde_json::to_string(&result)?);
        }
        Command::Replay { file, config, tolerance } => {
            let report = cli::replay::replay(reg, &config, &file, tolerance)?;
            crate::say!("{}", serde_json::to_string(&report)?);
            if !report.matched {
                anyhow::bail!(
                    "{}: the replayed actions do not match the recording ({} mismatches, {} compared)",
                    file.display(),
                    report.mismatches.len(),
                    report.compared
                );
            }
        }
        Command::Eval { config, opts } => {
            let summary = cli::eval::eval(reg, &config, &opts)?;
            crate::say!("{}", serde_json::to_string(&summary)?);
        }
        Command::Demo(args) => demo(reg, args)?,
    }
    Ok(())
}

/// Keeps freed heap memory in the process (glibc): a training step allocates and frees the
/// same large activation buffers every step, and glibc's defaults hand every block above
/// 128 KiB back to the kernel on free, so the next step page-faults and zeroes it again (a
/// tenth of the CPU samples of a Meta-World Fast training run under `perf`, none with these
/// thresholds). Raising the mmap and trim thresholds keeps those blocks for reuse.
fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes allocator parameters; it is called before any other thread
    // exists and takes no pointers.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 256 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}

/// Runs the `zima` command line with `plugins` in its registry: parses the process arguments,
/// runs the command, and turns an error into one line on stderr and a failing exit code.
pub fn main(plugins: Vec<Box<dyn Plugin>>) -> ExitCode {
    keep_freed_memory();
    let cli = Cli::parse();
    let result = Registry::with_plugins(plugins).map_err(anyhow::Error::from).and_then(|reg| run(cli, &reg));
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            // One line: the cause chain, skipping causes the previous message already quotes.
            let mut line = String::new();
            for cause in e.chain() {
                let c = cause.to_string();
                if !line.contains(&c) {
                    if !line.is_empty() {
                        line.push_str(": ");
                    }
                    line.push_str(&c);
                }
            }
            eprintln!("zima: error: {}", line.replace('\n', " "));
            ExitCode::FAILURE
        }
    }
}
