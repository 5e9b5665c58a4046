//! `macflow`: the command-line front door. Argument parsing and wiring only; the
//! work is done by the library (`macflow::env`, `macflow::data`, `macflow::bench`).
use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use macflow::data::{Dataset, collect::collect};
use macflow::env::{EnvOptions, make_env, registry};
use std::path::{Path, PathBuf};

#[derive(Parser)]
#[command(name = "macflow", version, about = "MAC-Flow: multi-agent coordination via flow matching")]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
}

/// The environment a command runs on.
#[derive(clap::Args)]
struct EnvArgs {
    /// An environment id (`macflow env list`).
    #[arg(long)]
    env: String,
    /// MA-MuJoCo observation depth k.
    #[arg(long, default_value_t = 1)]
    agent_obsk: usize,
}

impl EnvArgs {
    fn options(&self) -> EnvOptions {
        EnvOptions { agent_obsk: self.agent_obsk }
    }
}

/// The seed and tensor backend of a command that trains or evaluates.
#[derive(clap::Args)]
struct RunArgs {
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Tensor backend.
    #[arg(long, value_enum, default_value = "flex")]
    device: macflow::nn::DeviceKind,
}

/// Every algorithm name of `macflow train --algo`, with its description as the help.
fn algorithm_names() -> clap::builder::PossibleValuesParser {
    clap::builder::PossibleValuesParser::new(
        macflow::algo::ALGORITHMS
            .iter()
            .map(|(name, about)| clap::builder::PossibleValue::new(*name).help(*about)),
    )
}

#[derive(Subcommand)]
enum Command {
    /// Roll a behaviour policy out and write a dataset.
    Collect {
        #[command(flatten)]
        env: EnvArgs,
        /// `random`, a scripted generator of the env (`expert`, `biased`, `zeta=<z>`, `modes`),
        /// or the path of a checkpoint written by `macflow train`.
        #[arg(long, default_value = "random")]
        policy: String,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing file at --out.
        #[arg(long)]
        force: bool,
    },
    /// Inspect datasets.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Environments: list them, replay a trajectory.
    Env {
        #[command(subcommand)]
        command: EnvCommand,
    },
    /// Train an algorithm offline on a dataset.
    Train {
        #[arg(long, default_value = "macflow", value_parser = algorithm_names())]
        algo: String,
        #[command(flatten)]
        env: EnvArgs,
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long, default_value_t = 10000)]
        steps: usize,
        #[command(flatten)]
        run: RunArgs,
        #[arg(long, default_value_t = 64)]
        batch_size: usize,
        #[arg(long, default_value_t = 1000)]
        eval_every: usize,
        #[arg(long, default_value_t = 10)]
        eval_episodes: usize,
        #[arg(long, default_value_t = 200)]
        log_every: usize,
        #[arg(long)]
        out: PathBuf,
        /// Hidden sizes of every network, e.g. 512,512,512,512 (the paper's default).
        #[arg(long, value_delimiter = ',')]
        hidden: Option<Vec<usize>>,
        /// Matrix products of the Dense layers: f32, or bf16 on the CPU's AMX tiles or AVX-512
        /// BF16 (f32 where the CPU has neither); the config's `matmul` [default: f32].
        #[arg(long, value_enum)]
        matmul: Option<macflow::nn::Matmul>,
        /// Further config overrides as a JSON object, e.g. '{"alpha": 1.0, "td_actions": "one_step"}'.
        #[arg(long)]
        config: Option<String>,
        /// Continue the run in --out from its last evaluation (start it if there is none),
        /// with the same options it was started with.
        #[arg(long)]
        resume: bool,
    },
    /// Train a grid of algorithms × datasets × seeds at one budget (`configs/sweeps/`),
    /// resumably, then write its report; or `sweep report <out>` to aggregate a sweep.
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Sweep {
        #[command(subcommand)]
        command: Option<SweepCommand>,
        /// The sweep file.
        #[arg(required = true)]
        file: Option<PathBuf>,
        /// Cells trained at once (each is a `macflow train` process).
        #[arg(long, default_value_t = 1)]
        jobs: usize,
        /// The sweep's folder instead of the file's `out` (e.g. to sweep datasets made on
        /// this machine beside the committed cells of `results/sweeps/`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Evaluate a checkpoint in its environment, on the episodes a training run with the
    /// same `--seed` evaluates on (so the run's seed repeats its last evaluation).
    Eval {
        #[arg(long)]
        checkpoint: PathBuf,
        #[command(flatten)]
        env: EnvArgs,
        #[arg(long, default_value_t = 10)]
        episodes: usize,
        #[command(flatten)]
        run: RunArgs,
    },
    /// The statistics an update logs (losses, Q values, penalties) at a checkpoint's
    /// parameters, averaged over fresh batches of a dataset; trains nothing.
    Probe {
        #[arg(long)]
        checkpoint: PathBuf,
        #[command(flatten)]
        env: EnvArgs,
        /// The dataset the batches are drawn from (usually the run's).
        #[arg(long)]
        dataset: PathBuf,
        #[arg(long, default_value_t = 20)]
        batches: usize,
        #[arg(long, default_value_t = 256)]
        batch_size: usize,
        /// Also write the figures as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
        #[command(flatten)]
        run: RunArgs,
    },
    /// Run one of the paper's didactic experiments and write its report.
    Experiment {
        #[arg(value_parser = clap::builder::PossibleValuesParser::new(macflow::experiment::EXPERIMENTS))]
        name: String,
        #[arg(long)]
        report: PathBuf,
        /// Updates per trained model [default: 3000; landmark 1000, as in appendix H.4].
        #[arg(long)]
        steps: Option<usize>,
        #[command(flatten)]
        run: RunArgs,
        #[arg(long, value_delimiter = ',', default_value = "256,256")]
        hidden: Vec<usize>,
        /// Matrix products in training: f32, or bf16 on the CPU's AMX tiles or AVX-512 BF16.
        #[arg(long, value_enum, default_value = "f32")]
        matmul: macflow::nn::Matmul,
        /// Landmark only: agent counts to run [default: 3,40].
        #[arg(long, value_delimiter = ',')]
        agents: Option<Vec<usize>>,
        /// Landmark only: updates between checkpoints [default: 100].
        #[arg(long)]
        checkpoint_every: Option<usize>,
    },
    /// Benchmarks (figures for the README).
    Bench {
        #[command(subcommand)]
        command: BenchCommand,
    },
    /// Launch a process graph (env, one actor per agent, learner over iceoryx2) and
    /// supervise it: offline training, then online fine-tuning.
    Run {
        /// The graph, e.g. configs/quickstart.toml.
        #[arg(required_unless_present = "resume")]
        graph: Option<PathBuf>,
        /// Continue the run in this directory, whose processes all died (a killed
        /// supervisor, a restarted machine), from its last checkpoint and its journal.
        #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["graph", "prepare"])]
        resume: Option<PathBuf>,
        /// Run in this directory (it must not hold a run yet) instead of a new
        /// `<out>/<name>-<run id>/`.
        #[arg(long, value_name = "DIR", requires = "graph")]
        run_dir: Option<PathBuf>,
        /// No status line.
        #[arg(long)]
        quiet: bool,
        /// Only prepare the run directory and print the commands that start its processes
        /// by hand (each in its own terminal, in any order).
        #[arg(long)]
        prepare: bool,
    },
    /// This machine's share of a graph that spans hosts ([[hosts]]): its processes and the
    /// zenoh bridge to the other host. Start it on each host, in any order.
    Host {
        #[arg(required_unless_present = "resume")]
        graph: Option<PathBuf>,
        /// Which of the graph's hosts this machine is.
        #[arg(long, required_unless_present = "resume")]
        name: Option<String>,
        /// Continue this host's share of a run (its directory), whose processes all died,
        /// while the other host goes on.
        #[arg(long, value_name = "RUN_DIR", conflicts_with_all = ["graph", "name", "run_dir"])]
        resume: Option<PathBuf>,
        /// Run in this directory (it must not hold a run yet) instead of
        /// `<out>/<name>-<run id>/<host>/`.
        #[arg(long, value_name = "DIR")]
        run_dir: Option<PathBuf>,
        /// No status line.
        #[arg(long)]
        quiet: bool,
    },
    /// Per-agent latency of a run: prints p50/p90/p99/max, writes profile.json and latency.png.
    Profile { run_dir: PathBuf },
}

#[derive(Subcommand)]
enum DatasetCommand {
    /// Print a dataset's metadata (with its provenance) and statistics.
    Info { file: PathBuf },
    /// Make a scenario's benchmark datasets by its recipe (configs/datasets/): trains the
    /// behaviour policies through the runtime, picks Expert and Medium, collects, cuts and
    /// concatenates. Resumes where a killed call stopped; skips what is made.
    Make {
        /// The recipe, e.g. configs/datasets/hopper-3x1.toml.
        recipe: PathBuf,
        /// Make only these kinds (and what they need), e.g. medium,expert.
        #[arg(long, value_delimiter = ',')]
        kinds: Option<Vec<String>>,
        /// The whole pipeline at toy size, into <scenario>-tiny folders.
        #[arg(long)]
        tiny: bool,
        /// Go on where a kind's data differ from the recipe's `published` digest (the
        /// datasets docs/datasets.md lists), rather than stop there.
        #[arg(long)]
        allow_unpublished: bool,
    },
    /// Write A's rows followed by B's (datasets of one env) as one dataset.
    Concat {
        a: PathBuf,
        b: PathBuf,
        #[arg(long)]
        out: PathBuf,
        /// Replace an existing file at --out.
        #[arg(long)]
        force: bool,
    },
}

#[derive(Subcommand)]
enum EnvCommand {
    /// List environment ids, their agents and behaviour policies.
    List,
    /// Set a state, step through actions, print what the env returns (JSON).
    Replay {
        #[command(flatten)]
        env: EnvArgs,
        #[arg(long)]
        input: PathBuf,
    },
}

#[derive(Subcommand)]
enum SweepCommand {
    /// Aggregate a sweep's cells (done, running or failed) into results.md, results.csv,
    /// results.json and a learning-curve figure per dataset.
    Report {
        out: PathBuf,
        /// Further sweep folders over the same data, seeds and budget, whose columns join
        /// the table after `out`'s (with `--to`).
        #[arg(long = "with", value_name = "OUT")]
        with: Vec<PathBuf>,
        /// Where the merged report goes (not a sweep's own folder).
        #[arg(long, requires = "with")]
        to: Option<PathBuf>,
        /// Further columns of the cells' metrics.csv (e.g. `q_policy,q_mean`) to report
        /// beside the sweep file's `[report] metrics`: each seed's last, least and greatest
        /// value, and a figure per dataset.
        #[arg(long, value_delimiter = ',', value_name = "NAME,...")]
        metrics: Vec<String>,
    },
}

#[derive(Subcommand)]
enum BenchCommand {
    /// Per-agent action latency at batch 1: MAC-Flow's one-step policy vs Flow BC (10 Euler
    /// steps) vs Diffusion BC (200 DDPM steps), p50 and p99, all on the lean path (and the
    /// one-step and flow policies through burn too).
    Inference {
        #[arg(long, default_value = "halfcheetah-6x1")]
        env: String,
        #[arg(long, value_delimiter = ',', default_value = "512,512,512,512")]
        hidden: Vec<usize>,
        #[arg(long, default_value_t = 2000)]
        calls: usize,
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// Milliseconds per update: MAC-Flow's (paper configuration by default, with its
    /// variants and phases), or any other algorithm's (`--algo`, e.g. matd3).
    Train {
        #[arg(long, default_value = "macflow", value_parser = algorithm_names())]
        algo: String,
        #[arg(long, default_value = "halfcheetah-6x1")]
        env: String,
        #[arg(long, value_delimiter = ',', default_value = "512,512,512,512")]
        hidden: Vec<usize>,
        #[arg(long, default_value_t = 64)]
        batch_size: usize,
        #[arg(long, default_value_t = 10)]
        updates: usize,
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// Decision round trip over iceoryx2 vs a Unix-domain socket, every wait strategy,
    /// with one echo process per agent and busy load processes (oversubscribed cores).
    Ipc {
        #[arg(long, default_value_t = 6)]
        agents: usize,
        #[arg(long, default_value_t = 2000)]
        rounds: usize,
        /// Busy processes standing in for the learner.
        #[arg(long, default_value_t = 1)]
        load: usize,
        /// Nice value of the load processes (0 to 19; the runtime's learner runs at 0).
        #[arg(long, default_value_t = 0)]
        load_nice: i32,
        #[arg(long, default_value_t = 50)]
        spin_us: u64,
        /// The strategy whose figures go under the top-level keys.
        #[arg(long, value_enum, default_value = "futex")]
        strategy: macflow::runtime::wait::WaitStrategy,
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// (internal) An echo actor or a load process of `bench ipc`.
    #[command(hide = true)]
    IpcEcho {
        #[arg(long)]
        burn: bool,
        /// The load process's nice value.
        #[arg(long, default_value_t = 0)]
        nice: i32,
        #[arg(long, value_enum, default_value = "iceoryx2")]
        transport: macflow::runtime::bench_ipc::Transport,
        #[arg(long, value_enum, default_value = "hybrid")]
        strategy: macflow::runtime::wait::WaitStrategy,
        #[arg(long, default_value_t = 0)]
        agent: usize,
        #[arg(long, default_value_t = 0)]
        run_id: u64,
        #[arg(long, default_value_t = 50)]
        spin_us: u64,
        #[arg(long, default_value = "/tmp")]
        dir: PathBuf,
    },
    /// A matrix product with normal against 30%-subnormal inputs, with subnormals kept
    /// (IEEE) and flushed to zero (what every macflow compute thread does).
    Subnormals {
        #[arg(long, default_value_t = 768)]
        rows: usize,
        #[arg(long, default_value_t = 256)]
        width: usize,
        #[arg(long, default_value_t = 20)]
        reps: usize,
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// GFLOP/s of a Dense layer's three matrix products (forward, input and weight
    /// gradients) in f32 (burn-flex) and in bf16 on the CPU's bf16 engine, beside both engines' peaks.
    Matmul {
        /// Batch sizes (rows of X).
        #[arg(long, value_delimiter = ',', default_value = "64,256,1536")]
        rows: Vec<usize>,
        /// The layer's input and output width.
        #[arg(long, default_value_t = 512)]
        width: usize,
        #[arg(long, default_value_t = 50)]
        reps: usize,
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// Per-layer gradient error of bf16 products against f32 at MAC-Flow's critic and
    /// joint-flow shapes, on the same weights and batch (the bf16 numerics study).
    Bf16Grads {
        #[arg(long, default_value = "halfcheetah-6x1")]
        env: String,
        #[arg(long, value_delimiter = ',', default_value = "512,512,512,512")]
        hidden: Vec<usize>,
        #[arg(long, default_value_t = 64)]
        batch_size: usize,
        #[arg(long)]
        report: Option<PathBuf>,
    },
    /// In-process env steps/s against the raw mj_step rate of the same model.
    Env {
        #[arg(long, default_value = "halfcheetah-6x1")]
        env: String,
        #[arg(long, default_value_t = 20000)]
        steps: usize,
        #[arg(long, default_value_t = 5)]
        rounds: usize,
        #[arg(long)]
        report: Option<PathBuf>,
    },
}

fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    macflow::fsutil::atomic_write(path, text.as_bytes())
}

/// Prints a benchmark's figures and writes them to `--report` when given.
fn report(value: &impl serde::Serialize, path: Option<PathBuf>) -> Result<()> {
    println!("{}", serde_json::to_string_pretty(value)?);
    match path {
        Some(p) => write_json(&p, value),
        None => Ok(()),
    }
}

fn run_collect(
    env_args: &EnvArgs,
    policy: &str,
    episodes: usize,
    seed: u64,
    out: &Path,
    force: bool,
) -> Result<()> {
    if out.exists() && !force {
        bail!("{} already exists; pass --force to replace it", out.display());
    }
    let (env_id, k) = (env_args.env.as_str(), env_args.agent_obsk);
    let mut env = make_env(env_id, &env_args.options())?;
    // An existing file is a checkpoint; anything else names a behaviour policy.
    let mut behaviour: Box<dyn macflow::env::BehaviourPolicy> = if Path::new(policy).is_file() {
        Box::new(macflow::train::CheckpointPolicy::load(
            Path::new(policy),
            env.spec(),
            macflow::nn::DeviceKind::Flex,
        )?)
    } else {
        registry::behaviour_policy(env_id, policy)?
    };
    let bar = indicatif::ProgressBar::new(episodes as u64).with_style(
        indicatif::ProgressStyle::with_template("collect {bar:30} {pos}/{len} episodes  {msg}")
            .expect("template"),
    );
    let ds = collect(env.as_mut(), behaviour.as_mut(), episodes, seed, k, |_, ret| {
        bar.inc(1);
        bar.set_message(format!("last return {ret:.2}"));
    })?;
    bar.finish_and_clear();
    ds.save(out)?;
    println!("wrote {}\n{}", out.display(), ds.summary());
    Ok(())
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    macflow::nn::kernels_pinned_to_avx2()?; // an unknown value is an error before anything runs
    let kernels_chosen = std::env::var_os(macflow::nn::KERNELS_VAR).is_some();
    macflow::nn::flush_subnormals();
    match cli.command {
        None => {
            // A bare `macflow` writes nothing: it says what it can do.
            use clap::CommandFactory;
            Cli::command().print_help()?;
            println!();
            Ok(())
        }
        Some(Command::Collect { env, policy, episodes, seed, out, force }) => {
            run_collect(&env, &policy, episodes, seed, &out, force)
        }
        Some(Command::Dataset { command: DatasetCommand::Info { file } }) => {
            let ds = Dataset::load(&file)?;
            println!("{}\n{}\ndata sha256: {}", file.display(), ds.summary(), Dataset::data_sha256(&file)?);
            Ok(())
        }
        Some(Command::Dataset { command: DatasetCommand::Make { recipe, .. } }) if !kernels_chosen => {
            // A making runs on the kernels its recipe names (AVX2 unless it says otherwise),
            // so that every CPU with them makes the same datasets. The variable must be set
            // before the first kernel runs (so in a new process), and the graph's processes
            // inherit it.
            let kernels = macflow::datasets::Recipe::load(&recipe)?.kernels;
            let mut making = std::process::Command::new(std::env::current_exe()?);
            making.args(std::env::args_os().skip(1)).env(macflow::nn::KERNELS_VAR, kernels.var_value());
            macflow::runtime::supervisor::die_with_parent(&mut making);
            std::process::exit(making.status()?.code().unwrap_or(1));
        }
        Some(Command::Dataset {
            command: DatasetCommand::Make { recipe: path, kinds, tiny, allow_unpublished },
        }) => {
            let mut recipe = macflow::datasets::Recipe::load(&path)?;
            if tiny {
                recipe = recipe.tiny();
            }
            let r = macflow::datasets::make(&path, &recipe, kinds.as_deref(), allow_unpublished, true)?;
            println!(
                "{}: made {:?}, already present {:?}; index {}",
                recipe.scenario,
                r.made,
                r.already_present,
                macflow::datasets::Index::path(&r.out_dir).display()
            );
            for (same, what) in
                [(true, "the published making's data"), (false, "other data than the published making's")]
            {
                let kinds: Vec<&str> =
                    r.published.iter().filter(|(_, s)| **s == same).map(|(k, _)| k.as_str()).collect();
                if !kinds.is_empty() {
                    println!("{what}: {kinds:?}");
                }
            }
            if let Some(refs) = r.references {
                println!(
                    "normalization references over {} episodes: random {:.2} ± {:.2}, expert {:.2} ± {:.2}",
                    refs.episodes, refs.random, refs.random_std, refs.expert, refs.expert_std
                );
            }
            Ok(())
        }
        Some(Command::Dataset { command: DatasetCommand::Concat { a, b, out, force } }) => {
            if out.exists() && !force {
                bail!("{} already exists; pass --force to replace it", out.display());
            }
            let (da, db) = (Dataset::load(&a)?, Dataset::load(&b)?);
            let ds = da
                .concat(&db)
                .with_context(|| format!("cannot concatenate {} and {}", a.display(), b.display()))?;
            ds.save(&out)?;
            println!("wrote {}\n{}", out.display(), ds.summary());
            Ok(())
        }
        Some(Command::Env { command: EnvCommand::List }) => {
            print!("{}", registry::describe_all());
            Ok(())
        }
        Some(Command::Env { command: EnvCommand::Replay { env, input } }) => {
            let text = std::fs::read_to_string(&input)
                .with_context(|| format!("cannot read {}", input.display()))?;
            let value: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not valid JSON", input.display()))?;
            let out = macflow::env::replay::replay(&env.env, &env.options(), &value)
                .with_context(|| format!("replaying {}", input.display()))?;
            println!("{}", serde_json::to_string(&out)?);
            Ok(())
        }
        Some(Command::Train {
            algo,
            env,
            dataset,
            steps,
            run,
            batch_size,
            eval_every,
            eval_episodes,
            log_every,
            out,
            hidden,
            matmul,
            config,
            resume,
        }) => {
            let mut overrides = match &config {
                Some(text) => {
                    serde_json::from_str::<serde_json::Value>(text).context("--config is not valid JSON")?
                }
                None => serde_json::json!({}),
            };
            if let Some(h) = hidden {
                overrides["hidden"] = serde_json::json!(h);
            }
            if let Some(m) = matmul {
                overrides["matmul"] = serde_json::json!(m.name());
            }
            let opts = macflow::train::TrainOptions {
                algo,
                env: env.env,
                dataset,
                steps,
                seed: run.seed,
                batch_size,
                eval_every,
                eval_episodes,
                log_every,
                out: out.clone(),
                device: run.device,
                overrides: Some(overrides),
                agent_obsk: env.agent_obsk,
                progress: true,
                resume,
            };
            let r = macflow::train::train(&opts)?;
            println!(
                "{} on {}: {} steps in {:.1} s ({:.1} ms/update); final return {:.3} ± {:.3} (dataset {:.3}); run in {}",
                r.algo,
                r.env,
                r.steps,
                r.seconds,
                r.ms_per_update,
                r.final_eval.mean_return,
                r.final_eval.std_return,
                r.dataset_mean_return,
                out.display()
            );
            Ok(())
        }
        Some(Command::Sweep { command: Some(SweepCommand::Report { out, with, to, metrics }), .. }) => {
            let written = if with.is_empty() {
                macflow::sweep::report(&out, &metrics)?;
                out
            } else {
                let to = to.context("--with needs --to: the folder the merged report goes to")?;
                macflow::sweep::report_merged(&[vec![out], with].concat(), &to, &metrics)?;
                to
            };
            println!("{}", std::fs::read_to_string(written.join("results.md"))?);
            Ok(())
        }
        Some(Command::Sweep { command: None, file, jobs, out }) => {
            let file = file.context("a sweep file")?;
            let mut grid = macflow::sweep::Grid::load(&file)?;
            if let Some(out) = out {
                grid.out = out;
            }
            for name in grid.bf16_without_engine() {
                eprintln!(
                    "warning: column {name} asks for bf16 products, but this CPU has no bf16 engine (AMX or AVX-512 BF16): it trains with f32 products"
                );
            }
            let out = grid.out.clone();
            let exe = std::env::current_exe().context("the macflow executable")?;
            let failed = macflow::sweep::run(&grid, &out, &exe, jobs)?;
            macflow::sweep::report(&out, &[])?;
            println!("{}", std::fs::read_to_string(out.join("results.md"))?);
            if failed > 0 {
                bail!("{failed} cell(s) failed; see failed.json in their folders (a rerun retries them)");
            }
            Ok(())
        }
        Some(Command::Eval { checkpoint, env, episodes, run }) => {
            let r = macflow::train::eval_checkpoint(
                &checkpoint,
                &env.env,
                episodes,
                macflow::seeds::seed_of(run.seed, macflow::seeds::Stream::Evaluation, 0),
                run.device,
                env.agent_obsk,
            )?;
            println!("{}", serde_json::to_string_pretty(&r)?);
            Ok(())
        }
        Some(Command::Probe { checkpoint, env, dataset, batches, batch_size, json, run }) => {
            let report = macflow::probe::probe(&macflow::probe::ProbeOptions {
                checkpoint,
                env: env.env,
                agent_obsk: env.agent_obsk,
                dataset,
                batches,
                batch_size,
                seed: run.seed,
                device: run.device,
            })?;
            if let Some(path) = json {
                macflow::probe::write_json(&report, &path)?;
            }
            print!("{}", macflow::probe::render(&report));
            Ok(())
        }
        Some(Command::Experiment { name, report, steps, run, hidden, matmul, agents, checkpoint_every }) => {
            let defaults = macflow::experiment::ExperimentOptions::for_experiment(&name);
            let opts = macflow::experiment::ExperimentOptions {
                steps: steps.unwrap_or(defaults.steps),
                seed: run.seed,
                hidden,
                device: run.device,
                matmul,
                ..defaults
            };
            let value = if name == "landmark" {
                let defaults = macflow::experiment::landmark::LandmarkSettings::default();
                let settings = macflow::experiment::landmark::LandmarkSettings {
                    agents: agents.unwrap_or(defaults.agents),
                    checkpoint_every: checkpoint_every.unwrap_or(defaults.checkpoint_every),
                    ..defaults
                };
                serde_json::to_value(macflow::experiment::landmark::run_with(&opts, &settings)?)?
            } else {
                if agents.is_some() || checkpoint_every.is_some() {
                    bail!("--agents and --checkpoint-every are options of the landmark experiment");
                }
                macflow::experiment::run(&name, &opts)?
            };
            println!("{}", serde_json::to_string_pretty(&value)?);
            write_json(&report, &value)
        }
        Some(Command::Bench {
            command: BenchCommand::Inference { env, hidden, calls, report: report_path },
        }) => report(&macflow::bench::bench_inference(&env, &hidden, calls)?, report_path),
        Some(Command::Bench {
            command:
                BenchCommand::Train { algo, env, hidden, batch_size, updates, rounds, report: report_path },
        }) => {
            if algo == "macflow" {
                report(&macflow::bench::bench_train(&env, &hidden, batch_size, updates, rounds)?, report_path)
            } else {
                let r = macflow::bench::bench_train_algo(&algo, &env, &hidden, batch_size, updates, rounds)
                    .with_context(|| format!("--algo {algo}"))?;
                report(&r, report_path)
            }
        }
        Some(Command::Bench {
            command: BenchCommand::Subnormals { rows, width, reps, report: report_path },
        }) => report(&macflow::bench::bench_subnormals(rows, width, reps)?, report_path),
        Some(Command::Bench {
            command: BenchCommand::Bf16Grads { env, hidden, batch_size, report: report_path },
        }) => report(&macflow::bench::bench_bf16_gradients(&env, &hidden, batch_size)?, report_path),
        Some(Command::Bench { command: BenchCommand::Matmul { rows, width, reps, report: report_path } }) => {
            report(&macflow::bench::bench_matmul(&rows, width, reps)?, report_path)
        }
        Some(Command::Bench { command: BenchCommand::Env { env, steps, rounds, report: report_path } }) => {
            report(&macflow::bench::bench_env(&env, steps, rounds)?, report_path)
        }
        Some(Command::Bench {
            command: BenchCommand::Ipc { agents, rounds, load, load_nice, spin_us, strategy, report: path },
        }) => {
            let opts = macflow::runtime::bench_ipc::IpcBenchOptions {
                agents,
                rounds,
                load,
                load_nice,
                spin_us,
                default_strategy: strategy,
            };
            report(&macflow::runtime::bench_ipc::run(&opts)?, path)
        }
        Some(Command::Bench {
            command: BenchCommand::IpcEcho { burn, nice, transport, strategy, agent, run_id, spin_us, dir },
        }) => {
            if burn {
                match macflow::runtime::bench_ipc::burn(nice)? {}
            }
            macflow::runtime::bench_ipc::echo(transport, strategy, agent, run_id, &dir, spin_us)
        }
        Some(Command::Run { graph: Some(graph), prepare: true, run_dir, .. }) => {
            let p = macflow::runtime::supervisor::prepare_in(&graph, run_dir.as_deref(), true)?;
            for c in p.commands() {
                println!("{c}");
            }
            Ok(())
        }
        Some(Command::Run { graph, resume, quiet, run_dir, .. }) => {
            let r = match (graph, resume) {
                (_, Some(run_dir)) => macflow::runtime::supervisor::resume(&run_dir, !quiet)?,
                (Some(graph), None) => match run_dir {
                    Some(dir) => macflow::runtime::supervisor::run_in(&graph, &dir, !quiet)?,
                    None => macflow::runtime::supervisor::run(&graph, !quiet)?,
                },
                (None, None) => bail!("macflow run needs a graph file or --resume <run dir>"),
            };
            print_run_summary(&r);
            Ok(())
        }
        Some(Command::Host { graph, name, resume, run_dir, quiet }) => {
            let r = match (graph, name, resume) {
                (_, _, Some(dir)) => macflow::runtime::supervisor::resume(&dir, !quiet)?,
                (Some(graph), Some(name), None) => {
                    macflow::runtime::supervisor::host(&graph, &name, run_dir.as_deref(), !quiet)?
                }
                _ => bail!("macflow host needs a graph and --name, or --resume <run dir>"),
            };
            print_run_summary(&r);
            Ok(())
        }
        Some(Command::Profile { run_dir }) => {
            let prof = macflow::runtime::supervisor::write_profile(&run_dir)?;
            println!("{}", macflow::runtime::latency::table(&prof));
            let evals = macflow::eval::EvalLog::open(&run_dir)?;
            println!("{}", phase_ends(&macflow::eval::PhaseEnds::of(evals.rows())));
            println!(
                "wrote {} and {}",
                run_dir.join("profile.json").display(),
                run_dir.join("latency.png").display()
            );
            Ok(())
        }
    }
}

/// What `macflow run` and `macflow host` print at the end.
fn print_run_summary(r: &macflow::runtime::supervisor::RunReport) {
    let prof = macflow::runtime::latency::Profile {
        latency: r.latency.clone(),
        learner: r.learner_latency.clone(),
        bridge: r.bridge_latency.clone(),
        env_throughput: r.env_throughput.clone(),
        ..Default::default()
    };
    println!("{}", macflow::runtime::latency::table(&prof));
    println!(
        "{}; restarts {}; {:.0} s; report {}",
        phase_ends(&r.evals),
        r.restarts.len(),
        r.seconds,
        r.run_dir.join("report.json").display()
    );
}

/// The evaluation returns either side of the offline/online switch, in one line.
fn phase_ends(e: &macflow::eval::PhaseEnds) -> String {
    let fmt = |x: Option<f64>| x.map_or("n/a".to_string(), |v| format!("{v:.2}"));
    format!(
        "eval return at the end of offline {}, best online {}, final online {}",
        fmt(e.offline_end),
        fmt(e.online_best),
        fmt(e.online_end)
    )
}
