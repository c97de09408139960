//! Generated blocks in a markdown document: the parts of docs/results.md
//! that are command output (`v2x tables`' tables.md, `v2x sweep`'s sweep.md,
//! their figures), marked so that they are refreshed from the files the
//! commands wrote and never edited by hand.
//!
//! A text block is a pair of marker lines around the copied text:
//!
//! ```text
//! <!-- generated from out/tables/dair_like/tables.md § Table 1: AP of every architecture -->
//! ...the section's body, as the command wrote it...
//! <!-- end generated -->
//! ```
//!
//! The part after `§` names a heading of the source; the block holds that
//! section's body (the lines after the heading up to the next heading of the
//! same or a higher level, headings inside code fences not counting, blank
//! lines at either end left out). Without `§` the block holds the whole file.
//! A figure is one line, `<!-- copied from SOURCE to TARGET -->`: the target
//! file is a byte-for-byte copy of the source.
//!
//! Paths are relative to a root directory the caller gives (the repository's
//! root). This module is pure text in, text out: the caller reads the files
//! (`read`) and decides whether to write or only check the result.

use std::path::{Path, PathBuf};

/// Prefix of a block's first marker line.
const GENERATED_FROM: &str = "<!-- generated from ";
/// A block's last marker line.
const END_GENERATED: &str = "<!-- end generated -->";
/// Prefix of a figure's marker line.
const COPIED_FROM: &str = "<!-- copied from ";
/// Closes every marker comment.
const COMMENT_END: &str = " -->";
/// Separates a source path from the heading of its section.
const SECTION_MARK: char = '§';

/// Where a text block's content comes from.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TextSource {
    /// The file, relative to the root.
    pub path: PathBuf,
    /// The heading whose section the block holds (the whole file if none).
    pub section: Option<String>,
}

/// A figure that must be a byte-for-byte copy of a command's output.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct FigureCopy {
    /// 1-based line of the marker in the document.
    pub line: usize,
    /// The command's output, relative to the root.
    pub source: PathBuf,
    /// The copy the document shows, relative to the root.
    pub target: PathBuf,
}

/// A document's markers, or why they cannot be read.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
pub enum BlockError {
    #[error("line {line}: a generated block starts inside the block that starts at line {open}")]
    Nested { line: usize, open: usize },
    #[error("line {line}: `{END_GENERATED}` without a block to end")]
    StrayEnd { line: usize },
    #[error("line {line}: the generated block is never ended with `{END_GENERATED}`")]
    Unclosed { line: usize },
    #[error(
        "line {line}: a marker must be `{GENERATED_FROM}PATH[ § HEADING]{COMMENT_END}` or `{COPIED_FROM}SOURCE to TARGET{COMMENT_END}`: {text}"
    )]
    Malformed { line: usize, text: String },
    #[error("line {line}: {path}: cannot read: {reason}")]
    Unreadable { line: usize, path: String, reason: String },
    #[error("line {line}: {path} has no heading `{heading}`")]
    NoSection { line: usize, path: String, heading: String },
}

/// A text block whose content differs from its source.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StaleBlock {
    /// 1-based line of the block's first marker.
    pub line: usize,
    /// Its source, as the marker names it.
    pub source: String,
    /// 1-based line, counted inside the block, of the first line that differs.
    pub first_difference: usize,
}

/// A document with every selected text block refreshed from its source.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Refreshed {
    /// The document's new text (equal to the old one where nothing was stale).
    pub text: String,
    /// How many text blocks were refreshed (the selected ones).
    pub blocks: usize,
    /// Text blocks left as they were because their source was not selected.
    pub unselected: usize,
    /// The blocks whose content changed.
    pub stale: Vec<StaleBlock>,
    /// Every figure marker, for the caller to copy or compare.
    pub figures: Vec<FigureCopy>,
}

/// Refreshes every generated block of `doc` from the text `read` returns for
/// its source path. Either every block is refreshed or an error names the
/// first marker that cannot be: a document is never half rewritten.
pub fn refresh(doc: &str, read: impl FnMut(&Path) -> std::io::Result<String>) -> Result<Refreshed, BlockError> {
    refresh_selected(doc, read, |_| true)
}

/// [`refresh`] for the blocks whose source path `selected` accepts; the
/// others keep their content and their sources are never read (e.g. one
/// family's blocks regenerated while another's outputs are not on disk).
/// Every marker is still checked.
pub fn refresh_selected(
    doc: &str,
    mut read: impl FnMut(&Path) -> std::io::Result<String>,
    selected: impl Fn(&Path) -> bool,
) -> Result<Refreshed, BlockError> {
    let mut text = String::with_capacity(doc.len());
    let mut stale = Vec::new();
    let mut figures = Vec::new();
    let mut blocks = 0;
    let mut unselected = 0;
    // The open block: its marker's line, source and the old content so far.
    let mut open: Option<(usize, String, TextSource, String)> = None;
    // Markers inside a code fence are examples, not blocks.
    let mut in_fence = false;
    // A block is written in the document's own line endings.
    let crlf = doc.contains("\r\n");
    for (index, raw) in doc.split_inclusive('\n').enumerate() {
        let line = index + 1;
        let trimmed = raw.trim_end_matches(['\n', '\r']).trim();
        if open.is_none() && trimmed.starts_with("```") {
            in_fence = !in_fence;
        }
        if in_fence && open.is_none() {
            text.push_str(raw);
        } else if let Some(rest) = trimmed.strip_prefix(GENERATED_FROM) {
            if let Some((open_line, ..)) = open {
                return Err(BlockError::Nested { line, open: open_line });
            }
            let named = marker_body(rest, line, trimmed)?;
            let source = parse_text_source(named, line, trimmed)?;
            text.push_str(raw);
            open = Some((line, named.to_string(), source, String::new()));
        } else if trimmed == END_GENERATED {
            let Some((open_line, named, source, old)) = open.take() else {
                return Err(BlockError::StrayEnd { line });
            };
            if !selected(&source.path) {
                unselected += 1;
                text.push_str(&old);
                text.push_str(raw);
                continue;
            }
            let new = with_line_endings(block_content(&source, open_line, &mut read)?, crlf);
            blocks += 1;
            if let Some(first_difference) = first_difference(&old, &new) {
                stale.push(StaleBlock {
                    line: open_line,
                    source: named,
                    first_difference,
                });
            }
            text.push_str(&new);
            text.push_str(raw);
        } else if let Some((_, _, _, old)) = open.as_mut() {
            old.push_str(raw);
        } else {
            if let Some(rest) = trimmed.strip_prefix(COPIED_FROM) {
                figures.push(parse_figure(marker_body(rest, line, trimmed)?, line, trimmed)?);
            }
            text.push_str(raw);
        }
    }
    if let Some((line, ..)) = open {
        return Err(BlockError::Unclosed { line });
    }
    Ok(Refreshed {
        text,
        blocks,
        unselected,
        stale,
        figures,
    })
}

/// What a marker names: the text between its prefix and ` -->`.
fn marker_body<'a>(rest: &'a str, line: usize, text: &str) -> Result<&'a str, BlockError> {
    rest.strip_suffix(COMMENT_END)
        .map(str::trim)
        .filter(|body| !body.is_empty())
        .ok_or_else(|| BlockError::Malformed {
            line,
            text: text.to_string(),
        })
}

fn parse_text_source(named: &str, line: usize, text: &str) -> Result<TextSource, BlockError> {
    let (path, section) = match named.split_once(SECTION_MARK) {
        Some((path, heading)) => (path.trim(), Some(heading.trim().to_string())),
        None => (named, None),
    };
    if path.is_empty() || section.as_deref() == Some("") {
        return Err(BlockError::Malformed {
            line,
            text: text.to_string(),
        });
    }
    Ok(TextSource {
        path: PathBuf::from(path),
        section,
    })
}

fn parse_figure(named: &str, line: usize, text: &str) -> Result<FigureCopy, BlockError> {
    match named.split_once(" to ") {
        Some((source, target)) if !source.trim().is_empty() && !target.trim().is_empty() => Ok(FigureCopy {
            line,
            source: PathBuf::from(source.trim()),
            target: PathBuf::from(target.trim()),
        }),
        _ => Err(BlockError::Malformed {
            line,
            text: text.to_string(),
        }),
    }
}

/// The text a block must hold: its source (or the named section of it),
/// framed by one blank line either side so that markdown tables and lists
/// start and end as blocks of their own.
fn block_content(
    source: &TextSource,
    line: usize,
    read: &mut impl FnMut(&Path) -> std::io::Result<String>,
) -> Result<String, BlockError> {
    let shown = source.path.display().to_string();
    let file = read(&source.path).map_err(|e| BlockError::Unreadable {
        line,
        path: shown.clone(),
        reason: e.to_string(),
    })?;
    let body = match &source.section {
        None => file.as_str(),
        Some(heading) => section(&file, heading).ok_or_else(|| BlockError::NoSection {
            line,
            path: shown,
            heading: heading.clone(),
        })?,
    };
    let body = trim_blank_lines(body);
    Ok(if body.is_empty() {
        "\n".to_string()
    } else {
        format!("\n{body}\n\n")
    })
}

/// `text` with the line endings of a document that uses CRLF (`crlf`), so
/// that a block of a CRLF document compares equal to the same text.
fn with_line_endings(text: String, crlf: bool) -> String {
    match crlf {
        true => text.replace("\r\n", "\n").replace('\n', "\r\n"),
        false => text,
    }
}

/// The body of the first section of `markdown` headed `heading`: the text
/// after the heading's line up to the next heading of the same or a higher
/// level (or the end). Lines inside code fences are never headings.
pub fn section<'a>(markdown: &'a str, heading: &str) -> Option<&'a str> {
    let mut start: Option<(usize, usize)> = None; // (byte offset of the body, level)
    let mut in_fence = false;
    let mut offset = 0;
    for raw in markdown.split_inclusive('\n') {
        let line = raw.trim_end_matches(['\n', '\r']);
        if line.trim_start().starts_with("```") {
            in_fence = !in_fence;
        } else if !in_fence && let Some((level, title)) = heading_of(line) {
            match start {
                Some((body, open_level)) if level <= open_level => return Some(&markdown[body..offset]),
                None if title == heading.trim() => start = Some((offset + raw.len(), level)),
                _ => {}
            }
        }
        offset += raw.len();
    }
    start.map(|(body, _)| &markdown[body..])
}

/// A markdown ATX heading's level and title (`## Table 1` is (2, "Table 1")).
fn heading_of(line: &str) -> Option<(usize, &str)> {
    let level = line.bytes().take_while(|&b| b == b'#').count();
    if level == 0 || level > 6 {
        return None;
    }
    let rest = &line[level..];
    if rest.is_empty() {
        return Some((level, ""));
    }
    rest.strip_prefix(' ').map(|title| (level, title.trim()))
}

/// `text` without blank lines at its start and end (and without the final
/// line break).
fn trim_blank_lines(text: &str) -> &str {
    let start = text
        .split_inclusive('\n')
        .take_while(|l| l.trim().is_empty())
        .map(str::len)
        .sum::<usize>();
    text[start..].trim_end()
}

/// 1-based number of the first line where `old` and `new` differ.
fn first_difference(old: &str, new: &str) -> Option<usize> {
    if old == new {
        return None;
    }
    let mut old_lines = old.lines();
    let mut new_lines = new.lines();
    let mut line: usize = 1;
    loop {
        match (old_lines.next(), new_lines.next()) {
            (Some(a), Some(b)) if a == b => line += 1,
            // Same lines, different line endings at the end.
            (None, None) => return Some(line.saturating_sub(1).max(1)),
            _ => return Some(line),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    const TABLES: &str =
        "# Results\n\nintro\n\n## Table 1: AP\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n## Table 2\n\nsecond\n";

    fn files(pairs: &[(&str, &str)]) -> impl FnMut(&Path) -> std::io::Result<String> {
        let map: HashMap<PathBuf, String> = pairs.iter().map(|(p, t)| (PathBuf::from(p), t.to_string())).collect();
        move |path: &Path| {
            map.get(path)
                .cloned()
                .ok_or_else(|| std::io::Error::new(std::io::ErrorKind::NotFound, "No such file"))
        }
    }

    #[test]
    fn an_unselected_block_keeps_its_content_and_its_source_is_not_read() {
        let doc = "<!-- generated from out/a/tables.md § Table 2 -->\nold a\n<!-- end generated -->\n<!-- generated from out/b/tables.md § Table 2 -->\nold b\n<!-- end generated -->\n";
        let mut asked = Vec::new();
        let r = refresh_selected(
            doc,
            |path: &Path| {
                asked.push(path.to_path_buf());
                Ok(TABLES.to_string())
            },
            |path| path.starts_with("out/a"),
        )
        .unwrap();
        assert_eq!(asked, vec![PathBuf::from("out/a/tables.md")]);
        assert_eq!((r.blocks, r.unselected, r.stale.len()), (1, 1, 1));
        assert_eq!(
            r.text,
            "<!-- generated from out/a/tables.md § Table 2 -->\n\nsecond\n\n<!-- end generated -->\n<!-- generated from out/b/tables.md § Table 2 -->\nold b\n<!-- end generated -->\n"
        );
    }

    #[test]
    fn a_section_block_is_filled_with_the_section_body() {
        let doc = "# Doc\n\n### Table 1\n<!-- generated from out/tables.md § Table 1: AP -->\nold row\n<!-- end generated -->\nafter\n";
        let r = refresh(doc, files(&[("out/tables.md", TABLES)])).unwrap();
        assert_eq!(
            r.text,
            "# Doc\n\n### Table 1\n<!-- generated from out/tables.md § Table 1: AP -->\n\n| a | b |\n|---|---|\n| 1 | 2 |\n\n<!-- end generated -->\nafter\n"
        );
        assert_eq!(
            r.stale,
            vec![StaleBlock {
                line: 4,
                source: "out/tables.md § Table 1: AP".into(),
                first_difference: 1
            }]
        );
        // Refreshing the refreshed document changes nothing and reports nothing.
        let again = refresh(&r.text, files(&[("out/tables.md", TABLES)])).unwrap();
        assert_eq!(again.text, r.text);
        assert!(again.stale.is_empty());
    }

    #[test]
    fn a_stale_block_names_its_first_differing_line() {
        let doc =
            "<!-- generated from t.md § Table 1: AP -->\n\n| a | b |\n|---|---|\n| 1 | 3 |\n\n<!-- end generated -->\n";
        let r = refresh(doc, files(&[("t.md", TABLES)])).unwrap();
        assert_eq!(r.stale.len(), 1);
        assert_eq!(r.stale[0].first_difference, 4, "the hand-edited row");
        assert!(r.text.contains("| 1 | 2 |"));
    }

    #[test]
    fn a_block_without_a_section_holds_the_whole_file() {
        let doc = "<!-- generated from a.md -->\n<!-- end generated -->\n";
        let r = refresh(doc, files(&[("a.md", "\n\nline 1\nline 2\n\n")])).unwrap();
        assert_eq!(
            r.text,
            "<!-- generated from a.md -->\n\nline 1\nline 2\n\n<!-- end generated -->\n"
        );
    }

    #[test]
    fn the_last_section_runs_to_the_end_and_deeper_headings_stay_inside() {
        let md = "## A\na\n### A.1\ninner\n## B\nb\n```sh\n# not a heading\n```\ntail\n";
        assert_eq!(section(md, "A"), Some("a\n### A.1\ninner\n"));
        assert_eq!(section(md, "B"), Some("b\n```sh\n# not a heading\n```\ntail\n"));
        assert_eq!(section(md, "A.1"), Some("inner\n"));
        assert_eq!(
            section(md, "not a heading"),
            None,
            "a comment in a code fence is no heading"
        );
        assert_eq!(section(md, "C"), None);
    }

    #[test]
    fn a_crlf_document_keeps_its_line_endings_and_an_unchanged_block_is_not_stale() {
        let doc = "# Doc\r\n<!-- generated from a.md -->\r\nold\r\n<!-- end generated -->\r\n";
        let r = refresh(doc, files(&[("a.md", "row 1\nrow 2\n")])).unwrap();
        let want = "# Doc\r\n<!-- generated from a.md -->\r\n\r\nrow 1\r\nrow 2\r\n\r\n<!-- end generated -->\r\n";
        assert_eq!((r.text.as_str(), r.stale.len()), (want, 1));
        let again = refresh(&r.text, files(&[("a.md", "row 1\nrow 2\n")])).unwrap();
        assert_eq!((again.text.as_str(), again.stale.len()), (want, 0));
    }

    #[test]
    fn markers_in_a_code_fence_are_examples() {
        let doc = "```\n<!-- generated from gone.md -->\n<!-- end generated -->\n```\n<!-- generated from a.md -->\nold\n<!-- end generated -->\n";
        let r = refresh(doc, files(&[("a.md", "new\n")])).unwrap();
        assert_eq!(r.blocks, 1);
        assert_eq!(
            r.text,
            "```\n<!-- generated from gone.md -->\n<!-- end generated -->\n```\n<!-- generated from a.md -->\n\nnew\n\n<!-- end generated -->\n"
        );
    }

    #[test]
    fn figure_markers_are_listed_and_left_as_they_are() {
        let doc = "x\n<!-- copied from out/t/fig5.png to docs/figures/f5.png -->\n![f](figures/f5.png)\n";
        let r = refresh(doc, files(&[])).unwrap();
        assert_eq!(r.text, doc);
        assert_eq!(
            r.figures,
            vec![FigureCopy {
                line: 2,
                source: "out/t/fig5.png".into(),
                target: "docs/figures/f5.png".into()
            }]
        );
    }

    #[test]
    fn bad_markers_name_their_line() {
        let read = || files(&[("t.md", TABLES)]);
        assert_eq!(
            refresh("<!-- generated from t.md -->\n<!-- generated from t.md -->\n", read()),
            Err(BlockError::Nested { line: 2, open: 1 })
        );
        assert_eq!(
            refresh("a\n<!-- end generated -->\n", read()),
            Err(BlockError::StrayEnd { line: 2 })
        );
        assert_eq!(
            refresh("a\n\n<!-- generated from t.md -->\nx\n", read()),
            Err(BlockError::Unclosed { line: 3 })
        );
        assert!(matches!(
            refresh("<!-- generated from  -->\n<!-- end generated -->\n", read()),
            Err(BlockError::Malformed { line: 1, .. })
        ));
        assert!(matches!(
            refresh("<!-- generated from t.md § -->\n<!-- end generated -->\n", read()),
            Err(BlockError::Malformed { line: 1, .. })
        ));
        assert!(matches!(
            refresh("<!-- copied from a.png -->\n", read()),
            Err(BlockError::Malformed { line: 1, .. })
        ));
        assert_eq!(
            refresh(
                "\n<!-- generated from t.md § Table 9 -->\n<!-- end generated -->\n",
                read()
            ),
            Err(BlockError::NoSection {
                line: 2,
                path: "t.md".into(),
                heading: "Table 9".into()
            })
        );
        let missing = refresh("<!-- generated from gone.md -->\n<!-- end generated -->\n", read()).unwrap_err();
        assert!(
            matches!(&missing, BlockError::Unreadable { line: 1, path, .. } if path == "gone.md"),
            "{missing}"
        );
        assert!(
            missing.to_string().starts_with("line 1: gone.md: cannot read: "),
            "{missing}"
        );
    }
}
