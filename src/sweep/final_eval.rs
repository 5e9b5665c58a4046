//! `[report] final_episodes = N`: every finished training cell's final checkpoint evaluated
//! again over N episodes, the same N for every cell of the sweep. A cell's own last
//! evaluation (`eval_episodes`, the paper's 10) runs on episodes drawn from the cell's seed,
//! so it mixes the policy's quality with how easy those few episodes are; on MPE Spread the
//! spread of a 10-episode mean is about as large as the gaps between the algorithms
//! (docs/results.md).
use super::{Cell, CellStatus, Grid};
use crate::fsutil::atomic_write;
use crate::seeds::{Stream, seed_of};
use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// In the cell's folder, beside its `report.json` (committed with the cell's records).
pub const FILE: &str = "final_eval.json";

/// `final_eval.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FinalEval {
    pub episodes: usize,
    /// The episodes' reset seed ([`episodes_seed`]).
    pub seed: u64,
    pub mean_return: f64,
    pub std_return: f64,
    /// The checkpoint evaluated (the cell's `checkpoint.safetensors`).
    pub checkpoint_sha256: String,
}

/// One seed for the whole sweep, whatever the cell's training seed: every cell meets the
/// same episodes, so the algorithms are compared on equal ground.
pub fn episodes_seed() -> u64 {
    seed_of(0, Stream::Evaluation, 2)
}

/// The cell's `final_eval.json` if it holds `episodes` episodes.
pub fn load(dir: &Path, episodes: usize) -> Option<FinalEval> {
    let text = std::fs::read_to_string(dir.join(FILE)).ok()?;
    let e: FinalEval = serde_json::from_str(&text).ok()?;
    (e.episodes == episodes && e.seed == episodes_seed()).then_some(e)
}

/// Writes the final evaluation of a finished training cell that has no current
/// `final_eval.json`: none, or one of another episode count, or of another checkpoint than
/// the one in the folder (a fresh clone has the records but not the checkpoints, and keeps
/// the records). Returns the line to show, or `None` where there was nothing to evaluate.
pub fn evaluate_cell(grid: &Grid, cell: &Cell) -> Result<Option<String>> {
    let episodes = grid.report.final_episodes;
    let checkpoint = cell.dir.join("checkpoint.safetensors");
    if episodes == 0 || cell.graph || cell.status() != CellStatus::Done || !checkpoint.exists() {
        return Ok(None);
    }
    let sha = crate::datasets::sha256_file(&checkpoint)?;
    if load(&cell.dir, episodes).is_some_and(|e| e.checkpoint_sha256 == sha) {
        return Ok(None);
    }
    let ds = &grid.datasets[cell.dataset];
    let r = crate::train::eval_checkpoint(
        &checkpoint,
        &ds.env,
        episodes,
        episodes_seed(),
        crate::nn::DeviceKind::Flex,
        ds.agent_obsk,
    )
    .with_context(|| format!("the final evaluation of {}", cell.dir.display()))?;
    let e = FinalEval {
        episodes,
        seed: episodes_seed(),
        mean_return: r.mean_return,
        std_return: r.std_return,
        checkpoint_sha256: sha,
    };
    atomic_write(&cell.dir.join(FILE), serde_json::to_string_pretty(&e)?.as_bytes())?;
    Ok(Some(format!(
        "final  {} {} seed{}: {:.2} over {episodes} episodes",
        ds.name, grid.algos[cell.algo].name, cell.seed, e.mean_return
    )))
}
