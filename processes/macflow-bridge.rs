//! `macflow-bridge --run-dir <dir>`: the bridge of one host in a graph that spans two
//! (see `macflow::runtime::bridge`).
use clap::Parser;
use std::path::PathBuf;

#[derive(Parser)]
#[command(about = "The bridge of a macflow host: relays transitions, weights and statuses over zenoh")]
struct Args {
    /// The host's run directory written by `macflow host` (holds run.json).
    #[arg(long)]
    run_dir: PathBuf,
}

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let r = macflow::runtime::bridge::run(&args.run_dir)?;
    eprintln!(
        "bridge ({}): {} rows ({} resent, {} repeated), {} weights versions",
        r.side, r.rows, r.rows_resent, r.rows_repeated, r.weights_versions
    );
    Ok(())
}
