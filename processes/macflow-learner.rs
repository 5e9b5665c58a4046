//! `macflow-learner --run-dir <dir> [--resume]`: the learner process of a run (see
//! `macflow::runtime::learner_node`).
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "The learner process: offline updates on the dataset, then online fine-tuning")]
struct Args {
    #[arg(long)]
    run_dir: PathBuf,
    /// Continue from the run's last checkpoint (after a crash).
    #[arg(long)]
    resume: bool,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    macflow::nn::flush_subnormals();
    let r = macflow::runtime::learner_node::run(&args.run_dir, args.resume)?;
    eprintln!(
        "learner: {} offline + {} online updates, weights v{}",
        r.offline_updates, r.online_updates, r.weights_version
    );
    Ok(())
}
