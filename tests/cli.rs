//! The shared command-line vocabulary (docs/cli.md): every binary's `--help` uses the shared
//! flag names, shows its own description, and spells booleans and lists one way; old spellings
//! still work with a deprecation line.
use std::process::Command;

/// The `--help` text of a binary (after `sub`, a subcommand, when given).
fn help(bin: &str, sub: &[&str]) -> String {
    let out = Command::new(bin).args(sub).arg("--help").output().unwrap();
    assert!(out.status.success(), "{bin} {sub:?} --help");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Whether `text` offers the flag `name` (as `--name` followed by a space, `=` or line end).
fn has_flag(text: &str, name: &str) -> bool {
    text.lines().any(|l| {
        l.split(|c: char| c == ',' || c.is_whitespace())
            .any(|w| w == name || w.starts_with(&format!("{name}=")))
    })
}

#[test]
fn every_binary_uses_the_shared_flag_names() {
    let bins = [
        (env!("CARGO_BIN_EXE_vismvs-infer"), vec![]),
        (env!("CARGO_BIN_EXE_vismvs-fuse"), vec![]),
        (env!("CARGO_BIN_EXE_vismvs-eval"), vec!["depth"]),
        (env!("CARGO_BIN_EXE_vismvs-eval"), vec!["overview"]),
        (env!("CARGO_BIN_EXE_vismvs-eval"), vec!["points"]),
        (env!("CARGO_BIN_EXE_vismvs-eval"), vec![]),
        (env!("CARGO_BIN_EXE_vismvs-eval"), vec!["dtu"]),
        (env!("CARGO_BIN_EXE_vismvs-eval"), vec!["tnt"]),
        (env!("CARGO_BIN_EXE_vismvs-eval"), vec!["tnt-log"]),
        (env!("CARGO_BIN_EXE_vismvs-export"), vec![]),
        (env!("CARGO_BIN_EXE_vismvs-synth"), vec![]),
        (env!("CARGO_BIN_EXE_vismvs-train"), vec![]),
        (env!("CARGO_BIN_EXE_vismvs-colmap"), vec!["export"]),
        (env!("CARGO_BIN_EXE_vismvs-colmap"), vec![]),
    ];
    // (binary, subcommand) -> flags of the shared concepts it must use, and old names it must not.
    type Want<'a> = (&'a str, &'a [&'a str], &'a [&'a str], &'a [&'a str]);
    let want: &[Want] = &[
        (
            "vismvs-infer",
            &[],
            &["--data", "--checkpoint", "--out", "--config", "--overwrite"],
            &[],
        ),
        (
            "vismvs-fuse",
            &[],
            &["--depth", "--json", "--out", "--config"],
            &["--data", "--summary"],
        ),
        (
            "vismvs-eval",
            &["depth"],
            &["--depth", "--data", "--layout", "--json", "--config"],
            &["--pred", "--gt"],
        ),
        (
            "vismvs-eval",
            &["overview"],
            &["--depth", "--data", "--out"],
            &["--pred", "--gt"],
        ),
        (
            "vismvs-eval",
            &["points"],
            &["--pred", "--gt", "--json", "--config"],
            &[],
        ),
        (
            "vismvs-eval",
            &["dtu"],
            &["--pred", "--dataset-dir", "--scan", "--json", "--config"],
            &[],
        ),
        (
            "vismvs-eval",
            &["tnt"],
            &[
                "--pred",
                "--dataset-dir",
                "--scene",
                "--tau",
                "--log",
                "--json",
                "--config",
                "--no-refine",
            ],
            &[],
        ),
        ("vismvs-eval", &["tnt-log"], &["--data", "--out"], &[]),
        (
            "vismvs-export",
            &[],
            &["--checkpoint", "--out", "--device"],
            &["--config"],
        ),
        (
            "vismvs-synth",
            &[],
            &["--out", "--overwrite", "--config"],
            &[],
        ),
        ("vismvs-train", &[], &["--config", "--json", "--set"], &[]),
        ("vismvs-colmap", &["export"], &["--depth", "--out"], &[]),
        ("vismvs-colmap", &[], &["--config", "--out"], &[]),
    ];
    let crate_description = env!("CARGO_PKG_DESCRIPTION");
    for (bin, sub) in &bins {
        let name = std::path::Path::new(bin)
            .file_name()
            .unwrap()
            .to_str()
            .unwrap();
        let text = help(bin, sub);
        let what = format!("{name} {}", sub.join(" "));
        // Its own description, not the crate's.
        assert!(
            !text.contains(crate_description),
            "{what}: the crate's description"
        );
        assert!(
            !text.lines().next().unwrap_or("").trim().is_empty(),
            "{what}: no description"
        );
        // Booleans are plain flags; lists and their defaults are comma-separated.
        assert!(
            !text.contains("possible values: true, false"),
            "{what}:\n{text}"
        );
        for l in text.lines().filter(|l| l.contains("[default: ")) {
            let d = &l[l.find("[default: ").unwrap() + 10..];
            let d = &d[..d.find(']').unwrap_or(d.len())];
            let numbers: Vec<&str> = d.split(' ').collect();
            assert!(
                numbers.len() < 2 || numbers.iter().any(|w| w.parse::<f64>().is_err()),
                "{what}: a list default spelled with spaces: {l}"
            );
        }
        for (b, s, needs, old) in want {
            if *b == name && s == &sub.as_slice() {
                for f in *needs {
                    assert!(has_flag(&text, f), "{what} has no {f}:\n{text}");
                }
                for f in *old {
                    assert!(!has_flag(&text, f), "{what} still shows {f}:\n{text}");
                }
            }
        }
    }
    let fuse = help(env!("CARGO_BIN_EXE_vismvs-fuse"), &[]);
    for d in ["[default: 0.8,0.7,0.8]", "[default: 3]", "[default: ours]"] {
        assert!(fuse.contains(d), "vismvs-fuse --help lacks {d}:\n{fuse}");
    }
    let dtu = help(env!("CARGO_BIN_EXE_vismvs-eval"), &["dtu"]);
    for d in ["[default: 0.2]", "[default: 60]", "[default: 20]"] {
        assert!(dtu.contains(d), "vismvs-eval dtu --help lacks {d}:\n{dtu}");
    }
    let infer = help(env!("CARGO_BIN_EXE_vismvs-infer"), &[]);
    for d in [
        "[default: general]",
        "[default: the layout's",
        "[default: 0]",
        "--no-previews",
    ] {
        assert!(infer.contains(d), "vismvs-infer --help lacks {d}:\n{infer}");
    }
}

#[test]
fn old_spellings_still_work_and_say_what_to_write() {
    let tmp = crate::common::tmpdir();
    // vismvs-fuse --data/--summary: parsed as --depth/--json (the folder does not exist, so the
    // run fails after parsing, naming it).
    let missing = tmp.path().join("no_such_folder");
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-fuse"))
        .arg("--data")
        .arg(&missing)
        .args(["--pair", "p.txt", "--out", "c.ply", "--summary", "s.json"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("warning: --data is deprecated and goes in the next release: use --depth")
            && err.contains("use --json"),
        "{err}"
    );
    assert!(!err.contains("unexpected argument"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_vismvs-eval"))
        .arg("depth")
        .arg("--pred")
        .arg(&missing)
        .arg("--gt")
        .arg(&missing)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--pred is deprecated") && err.contains("use --depth"),
        "{err}"
    );
    assert!(err.contains("no_such_folder"), "{err}");
}
