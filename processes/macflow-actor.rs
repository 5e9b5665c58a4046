//! `macflow-actor --run-dir <dir> --agent <i>`: agent i's actor process (see
//! `macflow::runtime::actor_node`).
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "The actor process of one agent: acts from that agent's observation alone")]
struct Args {
    #[arg(long)]
    run_dir: PathBuf,
    #[arg(long)]
    agent: usize,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    macflow::nn::flush_subnormals();
    let report = macflow::runtime::actor_node::run(&args.run_dir, args.agent)?;
    eprintln!(
        "actor {}: {} decisions, weights v{}",
        report.agent, report.decisions, report.last_weights_version
    );
    Ok(())
}
