//! `v2x docs`: refreshes the generated blocks of a markdown document (the
//! tables and figures of docs/results.md) from the files `v2x tables` and
//! `v2x sweep` wrote, or with `--check` only says which of them differ.
//! The markers are described in [`crate::generated_blocks`].

use crate::generated_blocks::{self, FigureCopy};
use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

#[derive(clap::Args, Debug)]
pub struct DocsArgs {
    /// Markdown documents with generated blocks (e.g. docs/results.md).
    #[arg(required = true)]
    pub docs: Vec<PathBuf>,
    /// Write nothing: list every block and figure that differs from its
    /// source (the command then exits with status 1).
    #[arg(long)]
    pub check: bool,
    /// Directory the markers' paths are relative to (the repository's root).
    #[arg(long, default_value = ".")]
    pub root: PathBuf,
    /// Only the blocks and figures whose source lies under this path (as
    /// the marker names it, e.g. `out/tables/opv2v_like`; repeatable); the
    /// others are left as they are and their sources need not exist (an
    /// unselected figure's copy must still be there). A path no marker lies
    /// under is a warning.
    #[arg(long = "only", value_name = "PATH")]
    pub only: Vec<PathBuf>,
}

/// What `v2x docs` found or did, one line each.
#[derive(Debug, Default)]
pub struct DocsOutcome {
    /// Blocks and figures that differed from their source (refreshed unless
    /// `--check`), as "doc:line: what".
    pub differences: Vec<String>,
    /// Blocks and figures that already matched.
    pub unchanged: usize,
}

/// What one document's refresh will write once every document has been read.
struct PendingWrite<'a> {
    doc: &'a Path,
    /// The refreshed text, where it differs from the document's.
    text: Option<String>,
    /// Figures to copy: the marker and its source's bytes.
    copies: Vec<(FigureCopy, Vec<u8>)>,
}

/// `path` without `.` components, so `./out/a` and `out/a/` name `out/a`.
fn normalised(path: &Path) -> PathBuf {
    path.components()
        .filter(|c| !matches!(c, std::path::Component::CurDir))
        .collect()
}

/// Refreshes (or checks) every document. Nothing is written unless every
/// document's markers and selected sources can be read.
pub fn docs(args: &DocsArgs) -> Result<DocsOutcome> {
    let mut outcome = DocsOutcome::default();
    let only: Vec<PathBuf> = args.only.iter().map(|p| normalised(p)).collect();
    let selected = |path: &Path| only.is_empty() || only.iter().any(|p| normalised(path).starts_with(p));
    // Every document is refreshed in memory first; then written.
    let mut writes: Vec<PendingWrite> = Vec::new();
    let mut sources_seen: Vec<PathBuf> = Vec::new();
    for doc in &args.docs {
        let text = std::fs::read_to_string(doc).with_context(|| format!("{}: cannot read", doc.display()))?;
        let refreshed = generated_blocks::refresh_selected(
            &text,
            |path| {
                sources_seen.push(normalised(path));
                std::fs::read_to_string(args.root.join(path))
            },
            selected,
        )
        .with_context(|| format!("{}", doc.display()))?;
        let (figures, unselected): (Vec<&FigureCopy>, Vec<&FigureCopy>) =
            refreshed.figures.iter().partition(|f| selected(&f.source));
        if refreshed.blocks == 0 && figures.is_empty() {
            if refreshed.unselected > 0 || !unselected.is_empty() {
                bail!(
                    "{}: no generated block or copied figure has its source under {}",
                    doc.display(),
                    args.only
                        .iter()
                        .map(|p| p.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                );
            }
            bail!(
                "{}: no generated blocks or copied figures (markers: `<!-- generated from PATH § HEADING -->` ... `<!-- end generated -->`, `<!-- copied from SRC to DST -->`)",
                doc.display()
            );
        }
        outcome.unchanged += refreshed.blocks - refreshed.stale.len();
        for block in &refreshed.stale {
            outcome.differences.push(format!(
                "{}:{}: block from {} differs from its source at its line {}",
                doc.display(),
                block.line,
                block.source,
                block.first_difference
            ));
        }
        let mut copies = Vec::new();
        for figure in figures {
            sources_seen.push(normalised(&figure.source));
            match figure_difference(&args.root, figure).with_context(|| format!("{}:{}", doc.display(), figure.line))? {
                Some((what, bytes)) => {
                    outcome
                        .differences
                        .push(format!("{}:{}: {what}", doc.display(), figure.line));
                    copies.push((figure.clone(), bytes));
                }
                None => outcome.unchanged += 1,
            }
        }
        // An unselected figure's source is not read, but its copy must exist.
        for figure in unselected {
            if !args.root.join(&figure.target).exists() {
                outcome.differences.push(format!(
                    "{}:{}: {} is missing (a copy of {}, not selected)",
                    doc.display(),
                    figure.line,
                    figure.target.display(),
                    figure.source.display()
                ));
            }
        }
        let new_text = (refreshed.text != text).then_some(refreshed.text);
        writes.push(PendingWrite {
            doc,
            text: new_text,
            copies,
        });
    }
    for (p, original) in only.iter().zip(&args.only) {
        if !sources_seen.iter().any(|s| s.starts_with(p)) {
            eprintln!(
                "warning: --only {}: no block or figure has its source there",
                original.display()
            );
        }
    }
    if args.check {
        return Ok(outcome);
    }
    for write in writes {
        for (figure, bytes) in write.copies {
            write_replacing(&args.root.join(&figure.target), &bytes)?;
        }
        if let Some(text) = write.text {
            write_replacing(write.doc, text.as_bytes())?;
        }
    }
    Ok(outcome)
}

/// Why a figure's copy differs from its source (and the source's bytes), or
/// `None` when it is an exact copy.
fn figure_difference(root: &Path, figure: &FigureCopy) -> Result<Option<(String, Vec<u8>)>> {
    let source = root.join(&figure.source);
    let bytes = std::fs::read(&source).with_context(|| format!("{}: cannot read", figure.source.display()))?;
    let what = match std::fs::read(root.join(&figure.target)) {
        Ok(copy) if copy == bytes => return Ok(None),
        Ok(_) => format!(
            "{} is not a copy of {}",
            figure.target.display(),
            figure.source.display()
        ),
        Err(_) => format!(
            "{} is missing (a copy of {})",
            figure.target.display(),
            figure.source.display()
        ),
    };
    Ok(Some((what, bytes)))
}

/// Writes `bytes` to `path` through a temporary file beside it, so that a
/// reader never sees half a document.
fn write_replacing(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let mut tmp = tempfile::NamedTempFile::new_in(dir).with_context(|| format!("{}: cannot write", path.display()))?;
    tmp.write_all(bytes)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    tmp.persist(path)
        .with_context(|| format!("{}: cannot replace", path.display()))?;
    Ok(())
}
