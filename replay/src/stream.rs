//! Several recordings as one stream: the files of a shift (split parts, a restarted recorder).

use urs_embed::Embedder;

use crate::scan::Source;
use crate::verify::{verify_sources, Verdict, VerifyError, VerifyOptions};

/// Verifies recordings that follow each other (the files of one shift: a recorder's split parts,
/// or the files of a recorder restarted) as one stream, so that a session spanning two files is
/// whole: the messages of every file, in the order given, streamed (see
/// [`crate::verify()`]: memory holds the sessions under way, whatever the files' sizes). The
/// verdict's path names them all. See [`joinable`] for when files can be joined.
pub fn verify_joined<S: Source>(
    recs: &[S],
    embedder: &mut Embedder,
    opts: &VerifyOptions,
) -> Result<Verdict, VerifyError> {
    if recs.is_empty() {
        return Ok(Verdict::default());
    }
    let sources: Vec<&dyn Source> = recs.iter().map(|r| r as &dyn Source).collect();
    let mut verdict = verify_sources(&sources, embedder, opts)?;
    if recs.len() > 1 {
        verdict.path = recs
            .iter()
            .map(|r| r.path().display().to_string())
            .collect::<Vec<_>>()
            .join(" + ");
    }
    Ok(verdict)
}

/// Why `next` cannot continue the stream that `prev` ends (`None`: it can): both must record the
/// same keys of one cell and `next` must begin after `prev` ends, in log time (a file recorded
/// at the same time as another, by a second recorder, is not its continuation).
pub fn joinable<S: Source + ?Sized>(prev: &S, next: &S) -> Option<String> {
    let (prev, next) = (prev.scan(), next.scan());
    let keys = |r: &crate::Scanned| {
        r.metadata
            .get("urs")
            .and_then(|m| m.get("recorded_keys"))
            .cloned()
    };
    if keys(&prev) != keys(&next) {
        return Some(format!(
            "{} records {:?}, {} records {:?}",
            prev.path.display(),
            keys(&prev).unwrap_or_default(),
            next.path.display(),
            keys(&next).unwrap_or_default()
        ));
    }
    match (prev.max_log_ns, next.min_log_ns) {
        (Some(l), Some(f)) if f < l => Some(format!(
            "{} begins before {} ends: recorded at the same time",
            next.path.display(),
            prev.path.display()
        )),
        _ => None,
    }
}
