//! `vgloc train --resume`: the state next to `--out`, refused when it was trained on
//! another model or on other units than the job asks for.

use anyhow::{ensure, Context, Result};

use super::backbone_cut::Tail;
use super::net::Net;
use super::run::TrainState;
use super::{state_path, TrainJob};
use crate::sequence::layers::{NonLocalMode, SeqLayer};

/// The saved state of `job`'s run, trained on the model of `sha` (over `tail`, when the
/// job fine-tunes the backbone).
pub fn load(job: &TrainJob, sha: &str, tail: Option<&Tail>) -> Result<TrainState> {
    let path = state_path(&job.out);
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("--resume: reading {}", path.display()))?;
    let (model_sha, state): (String, TrainState) = serde_json::from_str(&text)
        .with_context(|| format!("--resume: {} is not a training state", path.display()))?;
    ensure!(
        model_sha == sha,
        "--resume: {} was trained on another model (sha256 {model_sha})",
        path.display()
    );
    let want = job.seq.as_ref().map(|s| (s.aggregator, s.window.len));
    ensure!(
        state.seq == want,
        "--resume: {} was trained {}, not {}",
        path.display(),
        seq_label(state.seq),
        seq_label(want)
    );
    let nonlocal = |m: Option<NonLocalMode>| m.map_or("no".to_string(), |m| m.to_string());
    let (want, got) = (
        job.seq.as_ref().and_then(|s| s.nonlocal).map(|n| n.0),
        match &state.layer {
            Some(SeqLayer::NonLocal(nl)) => Some(nl.mode),
            _ => None,
        },
    );
    ensure!(
        want == got,
        "--resume: {} has {} non-local blocks, not {}",
        path.display(),
        nonlocal(got),
        nonlocal(want)
    );
    let fine_tuned = |yes: bool| match yes {
        true => "with a fine-tuned backbone tail",
        false => "on a frozen backbone",
    };
    ensure!(
        state.tail.is_some() == tail.is_some(),
        "--resume: {} was trained {}, not {}",
        path.display(),
        fine_tuned(state.tail.is_some()),
        fine_tuned(tail.is_some())
    );
    let net = Net::of(&state, tail, false);
    let layout = net.layout();
    layout
        .check_len(&net.values(), "the saved weights")
        .and_then(|()| state.optimizer.check(&layout))
        .with_context(|| format!("--resume: {}", path.display()))?;
    Ok(state)
}

/// `trained on single images` or `trained on F-frame AGG sequences`.
fn seq_label(seq: Option<(crate::sequence::SeqAggregator, usize)>) -> String {
    match seq {
        None => "on single images".into(),
        Some((k, f)) => format!("on {f}-frame {k} sequences"),
    }
}
