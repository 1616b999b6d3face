//! What the binaries share on the command line (docs/cli.md): old flag spellings that keep
//! working for one release, rewritten to the current ones before parsing, with a deprecation line
//! on stderr.
use std::ffi::OsString;

/// One old spelling and what it is now.
#[derive(Debug, Clone, Copy)]
pub struct Legacy {
    /// Only after this subcommand (`None`: anywhere).
    pub subcommand: Option<&'static str>,
    /// The old flag, e.g. `--summary`.
    pub old: &'static str,
    /// What it became.
    pub new: Now,
}

impl Legacy {
    /// A flag that took `true`/`false` and is now a plain flag with a `--no-` form.
    pub const fn switch(old: &'static str) -> Self {
        Legacy {
            subcommand: None,
            old,
            new: Now::Switch,
        }
    }

    /// A flag renamed to `new` (after `subcommand`, if given).
    pub const fn renamed(
        subcommand: Option<&'static str>,
        old: &'static str,
        new: &'static str,
    ) -> Self {
        Legacy {
            subcommand,
            old,
            new: Now::Renamed(new),
        }
    }
}

/// What an old flag became.
#[derive(Debug, Clone, Copy)]
pub enum Now {
    /// Another name, same value: `--summary F` -> `--json F`.
    Renamed(&'static str),
    /// A plain flag pair, from a flag that took `true`/`false`: `--previews false` ->
    /// `--no-previews`, `--previews true` -> `--previews` (the name is the flag's own).
    Switch,
}

/// `args` (the program name first) with the old spellings of `legacy` rewritten; `warn` gets one
/// deprecation line per old spelling met.
pub fn rewrite(
    args: impl IntoIterator<Item = OsString>,
    legacy: &[Legacy],
    warn: &mut dyn FnMut(String),
) -> Vec<OsString> {
    let args: Vec<OsString> = args.into_iter().collect();
    let sub = args.get(1).and_then(|a| a.to_str()).map(str::to_string);
    let mut out = Vec::with_capacity(args.len());
    let mut i = 0;
    while i < args.len() {
        let a = args[i].to_str().map(str::to_string);
        i += 1;
        let Some(a) = a else {
            out.push(args[i - 1].clone());
            continue;
        };
        let (flag, inline) = match a.split_once('=') {
            Some((f, v)) if f.starts_with("--") => (f.to_string(), Some(v.to_string())),
            _ => (a.clone(), None),
        };
        let hit = legacy
            .iter()
            .find(|l| l.old == flag && l.subcommand.is_none_or(|s| sub.as_deref() == Some(s)));
        let Some(l) = hit else {
            out.push(OsString::from(a));
            continue;
        };
        match l.new {
            Now::Renamed(new) => {
                warn(format!(
                    "warning: {} is deprecated and goes in the next release: use {new}",
                    l.old
                ));
                out.push(OsString::from(match inline {
                    Some(v) => format!("{new}={v}"),
                    None => new.to_string(),
                }));
            }
            Now::Switch => {
                let value = match inline {
                    Some(v) => Some(v),
                    None => match args.get(i).and_then(|v| v.to_str()) {
                        Some(v @ ("true" | "false")) => {
                            i += 1;
                            Some(v.to_string())
                        }
                        _ => None,
                    },
                };
                let no = format!("--no-{}", &l.old[2..]);
                match value.as_deref() {
                    None => out.push(OsString::from(l.old)),
                    Some(v) => {
                        let now = if v == "false" { no.as_str() } else { l.old };
                        warn(format!(
                            "warning: {} {v} is deprecated and goes in the next release: use {now}",
                            l.old
                        ));
                        // Anything but true/false is left for clap to refuse.
                        match v {
                            "true" | "false" => out.push(OsString::from(now)),
                            _ => out.push(OsString::from(format!("{}={v}", l.old))),
                        }
                    }
                }
            }
        }
    }
    out
}

/// Replaces the fields of a config section by the flags that were given (flag > file >
/// default): `override_fields!(job, args; depth, pair)` for flags `Option<T>` over fields `T`.
#[macro_export]
macro_rules! override_fields {
    ($target:expr, $flags:expr; $($f:ident),* $(,)?) => {
        $( if let Some(v) = $flags.$f { $target.$f = v; } )*
    };
}

/// [`override_fields!`] for optional fields: flags `Option<T>` over fields `Option<T>`.
#[macro_export]
macro_rules! override_options {
    ($target:expr, $flags:expr; $($f:ident),* $(,)?) => {
        $( if $flags.$f.is_some() { $target.$f = $flags.$f; } )*
    };
}

/// Ends the process with the exit status of docs/cli.md: 0 when `outcome` is `Ok(true)`, 1 when
/// it is `Ok(false)` (some items failed; the binary reported them), 2 with the error on stderr
/// when the run failed as a whole.
pub fn finish(outcome: anyhow::Result<bool>) -> ! {
    match outcome {
        Ok(true) => std::process::exit(0),
        Ok(false) => std::process::exit(1),
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::exit(2);
        }
    }
}

/// The process's arguments with the old spellings of `legacy` rewritten, each deprecation line
/// printed on stderr.
pub fn args(legacy: &[Legacy]) -> Vec<OsString> {
    rewrite(std::env::args_os(), legacy, &mut |w| eprintln!("{w}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn old_spellings_become_the_new_ones_with_a_line_each() {
        let legacy = [
            Legacy {
                subcommand: None,
                old: "--summary",
                new: Now::Renamed("--json"),
            },
            Legacy {
                subcommand: Some("depth"),
                old: "--pred",
                new: Now::Renamed("--depth"),
            },
            Legacy {
                subcommand: None,
                old: "--previews",
                new: Now::Switch,
            },
        ];
        let run = |a: &[&str]| {
            let mut lines = Vec::new();
            let out = rewrite(a.iter().map(OsString::from), &legacy, &mut |w| {
                lines.push(w)
            });
            let out: Vec<String> = out.into_iter().map(|s| s.into_string().unwrap()).collect();
            (out, lines.len())
        };
        assert_eq!(
            run(&["x", "--summary", "s.json", "--previews", "false", "--pad"]),
            (
                ["x", "--json", "s.json", "--no-previews", "--pad"]
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                2
            )
        );
        assert_eq!(
            run(&[
                "x",
                "--summary=s.json",
                "--previews=true",
                "--previews",
                "--colmap"
            ]),
            (
                ["x", "--json=s.json", "--previews", "--previews", "--colmap"]
                    .iter()
                    .map(|s| s.to_string())
                    .collect(),
                2
            )
        );
        // Only after its subcommand.
        assert_eq!(run(&["x", "points", "--pred", "a.ply"]).1, 0);
        assert_eq!(run(&["x", "depth", "--pred", "d"]).0[2], "--depth");
    }
}
