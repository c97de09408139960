//! `v2x docs` on a small document: a bad marker or a missing source is one
//! error line naming the document and its line, a non-zero exit, and the
//! document left as it was; `--check` writes nothing.

mod common;
use common::{stderr, v2x};

#[test]
fn docs_refuses_bad_markers_and_check_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().to_str().unwrap();
    let doc = tmp.path().join("doc.md");
    let run = |text: &str, check: bool| {
        std::fs::write(&doc, text).unwrap();
        let mut args = vec!["docs", doc.to_str().unwrap(), "--root", root];
        if check {
            args.push("--check");
        }
        v2x(&args)
    };
    std::fs::write(
        tmp.path().join("sweep.md"),
        "# Sweep\n\n## Pairs\n\n| a |\n|---|\n| 1 |\n",
    )
    .unwrap();

    let unclosed = "intro\n<!-- generated from sweep.md § Pairs -->\nold\n";
    let o = run(unclosed, false);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert_eq!(e.lines().count(), 1, "{e}");
    assert!(
        e.contains("doc.md") && e.contains("line 2: the generated block is never ended"),
        "{e}"
    );
    assert_eq!(std::fs::read_to_string(&doc).unwrap(), unclosed, "left as it was");

    let plain = "# nothing generated here\n";
    let o = run(plain, true);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("doc.md: no generated blocks"), "{e}");

    let missing = "<!-- generated from gone.md -->\n<!-- end generated -->\n";
    let o = run(missing, false);
    let e = stderr(&o);
    assert!(!o.status.success() && e.contains("line 1: gone.md: cannot read"), "{e}");

    let stale = "<!-- generated from sweep.md § Pairs -->\n| 2 |\n<!-- end generated -->\n";
    let o = run(stale, true);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert_eq!(std::fs::read_to_string(&doc).unwrap(), stale, "--check writes nothing");
    let o = run(stale, false);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(
        std::fs::read_to_string(&doc).unwrap(),
        "<!-- generated from sweep.md § Pairs -->\n\n| a |\n|---|\n| 1 |\n\n<!-- end generated -->\n"
    );
}

#[test]
fn docs_only_refreshes_the_blocks_under_a_path_and_needs_no_other_source() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().to_str().unwrap();
    std::fs::create_dir_all(tmp.path().join("out/a")).unwrap();
    std::fs::write(tmp.path().join("out/a/t.md"), "## T\n\nnew a\n").unwrap();
    std::fs::write(tmp.path().join("out/a/f.png"), b"png a").unwrap();
    // out/b's sources do not exist (another family's outputs, not on disk);
    // the document's copy of its figure does.
    std::fs::write(tmp.path().join("b.png"), b"png b").unwrap();
    let doc = tmp.path().join("doc.md");
    let text = "<!-- generated from out/a/t.md § T -->\nold a\n<!-- end generated -->\n\
                <!-- generated from out/b/t.md § T -->\nold b\n<!-- end generated -->\n\
                <!-- copied from out/a/f.png to a.png -->\n<!-- copied from out/b/f.png to b.png -->\n";
    std::fs::write(&doc, text).unwrap();
    let d = doc.to_str().unwrap();
    let stdout = |o: &std::process::Output| String::from_utf8_lossy(&o.stdout).into_owned();
    let o = v2x(&["docs", d, "--root", root, "--only", "./out/a/", "--check"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    let listed = stdout(&o);
    assert!(
        listed.contains("block from out/a/t.md § T differs") && listed.contains("a.png is missing"),
        "{listed}"
    );
    assert!(!listed.contains("out/b"), "out/b is not selected: {listed}");
    let o = v2x(&["docs", d, "--root", root, "--only", "out/a"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let refreshed = text.replace("old a", "\nnew a\n");
    assert_eq!(
        std::fs::read_to_string(&doc).unwrap(),
        refreshed,
        "out/b's block is left as it was"
    );
    assert_eq!(std::fs::read(tmp.path().join("a.png")).unwrap(), b"png a");
    assert_eq!(std::fs::read(tmp.path().join("b.png")).unwrap(), b"png b");
    let o = v2x(&["docs", d, "--root", root, "--only", "out/a", "--check"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // An unselected figure is not compared with its source, but its copy must be there.
    std::fs::remove_file(tmp.path().join("b.png")).unwrap();
    let o = v2x(&["docs", d, "--root", root, "--only", "out/a", "--check"]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(
        stdout(&o).contains("b.png is missing (a copy of out/b/f.png, not selected)"),
        "{}",
        stdout(&o)
    );
    // Without --only the missing source is an error, and nothing is written.
    let o = v2x(&["docs", d, "--root", root]);
    assert!(
        !o.status.success() && stderr(&o).contains("out/b/t.md: cannot read"),
        "{}",
        stderr(&o)
    );
    assert_eq!(std::fs::read_to_string(&doc).unwrap(), refreshed);
    // A path no marker lies under: an error for a document with nothing
    // selected, a warning beside a path that selects something.
    let o = v2x(&["docs", d, "--root", root, "--only", "out/c"]);
    assert!(
        !o.status.success() && stderr(&o).contains("no generated block or copied figure has its source under out/c"),
        "{}",
        stderr(&o)
    );
    let o = v2x(&["docs", d, "--root", root, "--only", "out/a", "--only", "out/c"]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("warning: --only out/c: no block or figure has its source there"),
        "{}",
        stderr(&o)
    );
}
