//! `navsim` — the simulator's command line: fuzzy table, scenario replay, rendering,
//! benchmarks and baseline evaluation. Input errors exit with status 2.

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};
use rand::{RngExt, SeedableRng};
use rand_pcg::Pcg64Mcg;
use serde::Serialize;
use std::collections::BTreeMap;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use sim_core::render::{FigureGeometry, render_episode};
use sim_core::{
    Baseline, Detour, EnvKind, EpisodeSummary, FuzzyReward, RewardModel, Scenario, SimConfig,
    StepBatch, Table4, Trace, VecEnv, World, derive_seed, evaluate, table4,
};

/// The fuzzynav simulator: the Bingol (2025) navigation world in 2D.
#[derive(Parser)]
#[command(name = "navsim", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Evaluate the fuzzy reward's Mamdani engine.
    Fuzzy(FuzzyArgs),
    /// Replay a scenario file and print one JSON object per step.
    Replay(ReplayArgs),
    /// Measure environment steps per second.
    Bench(BenchArgs),
    /// Draw an episode like the paper's Figures 10–12 (PNG and SVG).
    Render(RenderArgs),
    /// Evaluate a controller over test episodes and print the Table 4 figures.
    Eval(EvalArgs),
}

#[derive(Args)]
struct ConfigArg {
    /// Simulator config (TOML with [world] and [reward]); defaults are SPEC.md's.
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
}

#[derive(Args)]
#[command(allow_negative_numbers = true)]
struct FuzzyArgs {
    /// The de input (switch output on [−100, 100]).
    #[arg(long, required_unless_present = "table", conflicts_with = "table")]
    de: Option<f64>,
    /// The dγ input.
    #[arg(long, required_unless_present = "table", conflicts_with = "table")]
    dgamma: Option<f64>,
    /// The dθ input.
    #[arg(long, required_unless_present = "table", conflicts_with = "table")]
    dtheta: Option<f64>,
    /// Print the eight ±magnitude corners as a table instead.
    #[arg(long)]
    table: bool,
    /// Fuzzy spec: `progress`, `paper`, `strict` or a TOML file.
    #[arg(long, default_value = "progress", value_name = "FILE")]
    spec: String,
}

#[derive(Args)]
struct ReplayArgs {
    /// Scenario JSON file, or `-` for standard input.
    scenario: PathBuf,
    #[command(flatten)]
    config: ConfigArg,
}

#[derive(Args)]
struct BenchArgs {
    /// Environment 1–4.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(1..=4))]
    env: u8,
    /// Environments stepped together.
    #[arg(long, default_value_t = 64, value_parser = clap::value_parser!(u64).range(1..))]
    envs: u64,
    /// Total environment steps to time (rounded up to a multiple of --envs).
    #[arg(long, default_value_t = 2_000_000, value_parser = clap::value_parser!(u64).range(1..))]
    steps: u64,
    /// LiDAR noise σ (m); default: the config's (0.015).
    #[arg(long)]
    noise: Option<f32>,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    config: ConfigArg,
}

#[derive(Clone, Copy, ValueEnum)]
enum Controller {
    /// The reactive go-to-goal controller of sim-core's `baseline` module.
    Baseline,
    /// The controller of sim-core's `detour` module: an arc round the start–goal midpoint.
    Detour,
}

impl Controller {
    fn name(self) -> &'static str {
        match self {
            Controller::Baseline => "baseline",
            Controller::Detour => "detour",
        }
    }

    fn controller(self) -> Box<dyn sim_core::Controller> {
        match self {
            Controller::Baseline => Box::new(Baseline::default()),
            Controller::Detour => Box::new(Detour::default()),
        }
    }
}

#[derive(Args)]
struct RenderArgs {
    /// Controller that drives the episode (ignored with --scenario).
    #[arg(long, value_enum, default_value = "baseline")]
    controller: Controller,
    /// Replay this scenario's actions instead of running a controller.
    #[arg(long, value_name = "FILE")]
    scenario: Option<PathBuf>,
    /// Environment 1–4 (with --controller).
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(1..=4))]
    env: u8,
    /// Seed of the episode's layout (with --controller).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Which episode of that seed: `eval --seed S`'s N-th test episode (from 0).
    #[arg(long, default_value_t = 0)]
    episode: u64,
    /// Output path without extension; writes OUT.png and OUT.svg.
    #[arg(long, default_value = "episode")]
    out: PathBuf,
    #[command(flatten)]
    config: ConfigArg,
}

#[derive(Args)]
struct EvalArgs {
    /// Controller to evaluate.
    #[arg(long, value_enum, default_value = "baseline")]
    controller: Controller,
    /// Environment 1–4.
    #[arg(long, default_value_t = 4, value_parser = clap::value_parser!(u8).range(1..=4))]
    env: u8,
    /// Test episodes.
    #[arg(long, default_value_t = 100, value_parser = clap::value_parser!(u64).range(1..))]
    episodes: u64,
    /// Robots per world (SPEC §4 multi-robot when > 1).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=16))]
    robots: u64,
    /// Seed of the test layouts.
    #[arg(long, default_value_t = 1_000_000)]
    seed: u64,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    config: ConfigArg,
}

/// An error in what the user gave us (exit status 2).
#[derive(Debug)]
struct InputError(String);

impl std::fmt::Display for InputError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for InputError {}

fn input_err(e: impl std::fmt::Display) -> anyhow::Error {
    InputError(e.to_string()).into()
}

fn load_config(arg: &ConfigArg) -> Result<SimConfig> {
    match &arg.config {
        None => Ok(SimConfig::default()),
        Some(p) => SimConfig::load(p).map_err(input_err),
    }
}

fn model(cfg: &SimConfig) -> Result<Arc<RewardModel>> {
    Ok(Arc::new(
        RewardModel::new(cfg.reward.clone()).map_err(input_err)?,
    ))
}

fn env_kind(n: u8) -> EnvKind {
    EnvKind::from_number(n).expect("clap checked the range")
}

fn fuzzy(args: FuzzyArgs) -> Result<()> {
    let reward = FuzzyReward::load(&args.spec).map_err(input_err)?;
    let engine = reward.engine();
    let names: Vec<&str> = engine.input_names().collect();
    let by_name = |want: &str, x: &[f64; 3]| {
        x[["de", "dgamma", "dtheta"]
            .iter()
            .position(|n| *n == want)
            .expect("known input")]
    };
    let ordered = |x: [f64; 3]| names.iter().map(|n| by_name(n, &x)).collect::<Vec<f64>>();
    if args.table {
        println!("de\tdgamma\tdtheta\toutput");
        for (x, _) in reward.corners() {
            let y = engine.evaluate(&ordered(x)).map_err(input_err)?;
            println!("{}\t{}\t{}\t{y}", x[0], x[1], x[2]);
        }
    } else {
        let x = [
            args.de.expect("clap"),
            args.dgamma.expect("clap"),
            args.dtheta.expect("clap"),
        ];
        println!("{}", engine.evaluate(&ordered(x)).map_err(input_err)?);
    }
    Ok(())
}

#[derive(Serialize)]
struct ReplayLine {
    k: u32,
    state: [f32; 11],
    pose: [f32; 3],
    velocity: [f32; 2],
    action: [f32; 2],
    gamma: f32,
    theta: f32,
    reward_fuzzy: f32,
    reward_classic: f32,
    outcome: &'static str,
    crash_cause: Option<&'static str>,
    dynamic: Vec<[f32; 2]>,
}

fn read_scenario(path: &Path) -> Result<Scenario> {
    let text = if path == Path::new("-") {
        std::io::read_to_string(std::io::stdin())
            .context("reading the scenario from standard input")?
    } else {
        std::fs::read_to_string(path)
            .map_err(|e| input_err(format!("cannot read scenario `{}`: {e}", path.display())))?
    };
    Scenario::from_json(&text).map_err(|e| input_err(format!("scenario `{}`: {e}", path.display())))
}

fn scenario_world(cfg: &mut SimConfig, scenario: &Scenario) -> Result<World> {
    cfg.world.lidar.noise_std = scenario.noise;
    let mut world =
        World::new(Arc::new(cfg.world.clone()), model(cfg)?, scenario.env, 1).map_err(input_err)?;
    world
        .reset_to(&scenario.layout, scenario.seed)
        .map_err(|e| input_err(format!("scenario: {e}")))?;
    Ok(world)
}

fn replay(args: ReplayArgs) -> Result<()> {
    let mut cfg = load_config(&args.config)?;
    let scenario = read_scenario(&args.scenario)?;
    let mut world = scenario_world(&mut cfg, &scenario)?;
    let mut actions = scenario.actions.iter();
    let trace = Trace::record(&mut world, |_| actions.next().copied());
    let stdout = std::io::stdout();
    let mut out = BufWriter::new(stdout.lock());
    for (k, s) in trace.steps.iter().enumerate() {
        let line = ReplayLine {
            k: k as u32 + 1,
            state: s.info.state,
            pose: [s.pose.x, s.pose.y, s.pose.heading],
            velocity: [s.info.state[5], s.info.state[6]],
            action: s.action,
            gamma: s.info.gamma,
            theta: s.info.theta,
            reward_fuzzy: s.info.reward_fuzzy,
            reward_classic: s.info.reward_classic,
            outcome: s.info.outcome.as_str(),
            crash_cause: s.info.crash_cause.map(|c| c.as_str()),
            dynamic: s.dynamic.iter().map(|p| [p.x, p.y]).collect(),
        };
        serde_json::to_writer(&mut out, &line)?;
        out.write_all(b"\n")?;
    }
    out.flush()?;
    Ok(())
}

#[derive(Serialize)]
struct BenchReport {
    env: u8,
    envs: u64,
    steps: u64,
    seconds: f64,
    steps_per_second: f64,
    noise_std: f32,
    episodes: u64,
    threads: u32,
}

fn bench(args: BenchArgs) -> Result<()> {
    let mut cfg = load_config(&args.config)?;
    if let Some(n) = args.noise {
        if !(n.is_finite() && n >= 0.0) {
            return Err(input_err(format!(
                "--noise must be a finite σ ≥ 0 m, got {n}"
            )));
        }
        cfg.world.lidar.noise_std = n;
    }
    let n = args.envs as usize;
    let mut envs = VecEnv::new(
        Arc::new(cfg.world.clone()),
        model(&cfg)?,
        env_kind(args.env),
        n,
        args.seed,
    )
    .map_err(input_err)?;
    let iterations = args.steps.div_ceil(args.envs);
    let mut rng = Pcg64Mcg::seed_from_u64(derive_seed(args.seed, u64::MAX));
    let mut actions = vec![[0.0f32; 2]; n];
    let mut batch = StepBatch::default();
    let mut episodes = 0u64;
    let start = Instant::now();
    for _ in 0..iterations {
        for a in actions.iter_mut() {
            *a = [
                rng.random::<f32>() * 2.0 - 1.0,
                rng.random::<f32>() * 2.0 - 1.0,
            ];
        }
        envs.step(&actions, &mut batch)?;
        episodes += batch.episodes.len() as u64;
    }
    let seconds = start.elapsed().as_secs_f64();
    let steps = iterations * args.envs;
    let report = BenchReport {
        env: args.env,
        envs: args.envs,
        steps,
        seconds,
        steps_per_second: steps as f64 / seconds,
        noise_std: cfg.world.lidar.noise_std,
        episodes,
        threads: 1,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "Env {}: {} steps over {} envs in {:.3} s = {:.0} steps/s on one thread (noise σ = {} m, {} episodes)",
            report.env,
            report.steps,
            report.envs,
            report.seconds,
            report.steps_per_second,
            report.noise_std,
            report.episodes
        );
    }
    Ok(())
}

fn render(args: RenderArgs) -> Result<()> {
    let mut cfg = load_config(&args.config)?;
    let (trace, title) = match &args.scenario {
        Some(path) => {
            let scenario = read_scenario(path)?;
            let mut world = scenario_world(&mut cfg, &scenario)?;
            let mut actions = scenario.actions.iter();
            let trace = Trace::record(&mut world, |_| actions.next().copied());
            (
                trace,
                format!(
                    "Env {} — scenario {}",
                    scenario.env.number(),
                    path.display()
                ),
            )
        }
        None => {
            let env = env_kind(args.env);
            let mut world =
                World::new(Arc::new(cfg.world.clone()), model(&cfg)?, env, 1).map_err(input_err)?;
            world.reset(&mut Pcg64Mcg::seed_from_u64(derive_seed(
                args.seed,
                args.episode,
            )))?;
            let controller = args.controller.controller();
            let trace = Trace::record(&mut world, |s| Some(controller.act(s)));
            let episode = match args.episode {
                0 => String::new(),
                n => format!(", episode {n}"),
            };
            (
                trace,
                format!(
                    "Env {} — {} controller, seed {}{episode}",
                    env.number(),
                    args.controller.name(),
                    args.seed
                ),
            )
        }
    };
    let geometry = FigureGeometry::of(&cfg.world);
    let title = format!(
        "{title}: {} after {} steps",
        trace.outcome().as_str(),
        trace.steps.len()
    );
    let (png, svg) = render_episode(&trace, &geometry, &title, &args.out)?;
    println!("{}\n{}", png.display(), svg.display());
    Ok(())
}

#[derive(Serialize)]
struct EvalReport {
    controller: &'static str,
    env: u8,
    episodes: u64,
    robots: u64,
    seed: u64,
    table4: Table4,
    crash_causes: BTreeMap<&'static str, u32>,
}

fn print_table4(r: &EvalReport) {
    let t = &r.table4;
    println!(
        "Table 4 — {} controller, Env {}, {} episode(s) × {} robot(s), seed {}",
        r.controller, r.env, r.episodes, r.robots, r.seed
    );
    print!("{t}");
    if !r.crash_causes.is_empty() {
        let causes: Vec<String> = r
            .crash_causes
            .iter()
            .map(|(k, v)| format!("{k} {v}"))
            .collect();
        println!("  crash causes: {}", causes.join(", "));
    }
}

fn eval(args: EvalArgs) -> Result<()> {
    let cfg = load_config(&args.config)?;
    let env = env_kind(args.env);
    let mut world = World::new(
        Arc::new(cfg.world.clone()),
        model(&cfg)?,
        env,
        args.robots as usize,
    )
    .map_err(input_err)?;
    let controller = args.controller.controller();
    let episodes: Vec<EpisodeSummary> =
        evaluate(&mut world, args.episodes as usize, args.seed, |s| {
            controller.act(s)
        })
        .map_err(input_err)?;
    let mut crash_causes = BTreeMap::new();
    for e in &episodes {
        if let Some(c) = e.crash_cause {
            *crash_causes.entry(c.as_str()).or_insert(0) += 1;
        }
    }
    let report = EvalReport {
        controller: args.controller.name(),
        env: args.env,
        episodes: args.episodes,
        robots: args.robots,
        seed: args.seed,
        table4: table4(&episodes),
        crash_causes,
    };
    if args.json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        print_table4(&report);
    }
    Ok(())
}

/// Every command here only writes its report, so a reader that goes away ends it quietly
/// (`navsim fuzzy --table | head -1`), as Unix tools end: Rust ignores SIGPIPE, and the next
/// `println!` into the closed pipe would panic.
fn end_quietly_when_the_reader_goes() {
    #[cfg(unix)]
    // SAFETY: no other thread runs yet, and restoring a signal's default disposition touches
    // nothing else of the process.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

fn main() {
    end_quietly_when_the_reader_goes();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Fuzzy(a) => fuzzy(a),
        Command::Replay(a) => replay(a),
        Command::Bench(a) => bench(a),
        Command::Render(a) => render(a),
        Command::Eval(a) => eval(a),
    };
    if let Err(e) = result {
        eprintln!("navsim: error: {e:#}");
        std::process::exit(if e.is::<InputError>() { 2 } else { 1 });
    }
}
