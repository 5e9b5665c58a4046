//! `macflow-env --run-dir <dir> [--instance <j>] [--resume]`: an env process of a run (see
//! `macflow::runtime::env_node`).
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "The env process of a macflow run: steps the environment, talks to actors and the learner")]
struct Args {
    /// Run directory written by `macflow run` (holds run.json).
    #[arg(long)]
    run_dir: PathBuf,
    /// Which of the graph's `env_instances` this process is.
    #[arg(long, default_value_t = 0)]
    instance: usize,
    /// Restarted after a crash: continue the rollouts from the instance's journal.
    #[arg(long)]
    resume: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    macflow::nn::flush_subnormals();
    let report = macflow::runtime::env_node::run(&args.run_dir, args.resume, args.instance)?;
    eprintln!(
        "env {}: {} steps, {} episodes, fallbacks {:?}",
        report.instance, report.env_steps, report.episodes, report.fallback_actions
    );
    Ok(())
}
