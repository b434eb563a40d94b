//! Several recordings as one stream: the files of a shift (split parts, a restarted recorder).

use urs_embed::Embedder;
use urs_recording::Recording;

use crate::verify::{verify, Verdict, VerifyError, VerifyOptions};

/// Verifies recordings that follow each other (the files of one shift: a recorder's split parts,
/// or the files of a recorder restarted) as one stream, so that a session spanning two files is
/// whole: the messages of every file, in the order given. The verdict's path names them all.
/// See [`joinable`] for when files can be joined.
pub fn verify_joined(
    recs: &[Recording],
    embedder: &mut Embedder,
    opts: &VerifyOptions,
) -> Result<Verdict, VerifyError> {
    let Some(first) = recs.first() else {
        return Ok(Verdict::default());
    };
    if recs.len() == 1 {
        return verify(first, embedder, opts);
    }
    let joined = Recording {
        path: first.path.clone(),
        size_bytes: recs.iter().map(|r| r.size_bytes).sum(),
        messages: recs
            .iter()
            .flat_map(|r| r.messages.iter().cloned())
            .collect(),
        metadata: first.metadata.clone(),
    };
    let mut verdict = verify(&joined, embedder, opts)?;
    verdict.path = recs
        .iter()
        .map(|r| r.path.display().to_string())
        .collect::<Vec<_>>()
        .join(" + ");
    Ok(verdict)
}

/// Why `next` cannot continue the stream that `prev` ends (`None`: it can): both must record the
/// same keys of one cell and `next` must begin after `prev` ends, in log time (a file recorded
/// at the same time as another, by a second recorder, is not its continuation).
pub fn joinable(prev: &Recording, next: &Recording) -> Option<String> {
    let keys = |r: &Recording| {
        r.metadata
            .get("urs")
            .and_then(|m| m.get("recorded_keys"))
            .cloned()
    };
    if keys(prev) != keys(next) {
        return Some(format!(
            "{} records {:?}, {} records {:?}",
            prev.path.display(),
            keys(prev).unwrap_or_default(),
            next.path.display(),
            keys(next).unwrap_or_default()
        ));
    }
    let last = prev.messages.iter().map(|m| m.log_time_ns).max();
    let first = next.messages.iter().map(|m| m.log_time_ns).min();
    match (last, first) {
        (Some(l), Some(f)) if f < l => Some(format!(
            "{} begins before {} ends: recorded at the same time",
            next.path.display(),
            prev.path.display()
        )),
        _ => None,
    }
}
