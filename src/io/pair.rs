//! View-selection files `pair.txt` (`load_pair` in the official `utils/io_utils.py`):
//!
//! ```text
//! N
//! ref_id
//! M src_id score src_id score ...
//! ...                               (N records)
//! ```
//!
//! Records are kept in file order. Read as tokens, so line breaks inside a record do not matter;
//! errors give the line of the offending token.
use std::io::Write;
use std::path::Path;

use crate::io::cam::tokens_with_lines;
use crate::io::{atomic_write, read_bytes};
use crate::{Error, Result};

/// The sources of one reference view, best first as in the file.
#[derive(Debug, Clone, PartialEq)]
pub struct PairEntry {
    /// The reference view id.
    pub ref_id: usize,
    /// `(source view id, score)`.
    pub sources: Vec<(usize, f64)>,
}

/// A whole pair file, records in file order.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct PairList {
    /// One record per view.
    pub entries: Vec<PairEntry>,
}

impl PairList {
    /// The sources of `ref_id`, or `None` if the file has no record for it.
    pub fn sources_of(&self, ref_id: usize) -> Option<&[(usize, f64)]> {
        self.entries
            .iter()
            .find(|e| e.ref_id == ref_id)
            .map(|e| e.sources.as_slice())
    }
}

/// Reads a pair file.
pub fn read_pair(path: &Path) -> Result<PairList> {
    parse_pair_bytes(&read_bytes(path)?, path)
}

/// [`read_pair`] on bytes already in memory; `origin` names them in errors.
pub fn parse_pair_bytes(bytes: &[u8], origin: &Path) -> Result<PairList> {
    let text = std::str::from_utf8(bytes).map_err(|e| {
        let line = 1 + bytes[..e.valid_up_to()]
            .iter()
            .filter(|&&b| b == b'\n')
            .count();
        Error::parse(origin, line, "not UTF-8 text")
    })?;
    let tokens = tokens_with_lines(text);
    let last_line = tokens.last().map_or(1, |t| t.0);
    let mut it = tokens.iter().copied().peekable();
    let mut next = |what: &str| -> Result<(usize, &str)> {
        it.next().ok_or_else(|| {
            Error::parse(
                origin,
                last_line,
                format!("unexpected end of file: missing {what}"),
            )
        })
    };
    let int = |(line, tok): (usize, &str), what: &str| -> Result<usize> {
        tok.parse().map_err(|_| {
            Error::parse(
                origin,
                line,
                format!("{what} {tok:?} is not a non-negative integer"),
            )
        })
    };
    let n = int(next("the view count")?, "the view count")?;
    let mut entries: Vec<PairEntry> = Vec::new();
    let mut seen = std::collections::HashSet::new();
    for k in 0..n {
        let what = format!("record {} of {n} (the file says N = {n})", k + 1);
        let tok = next(&what)?;
        let ref_id = int(tok, "the reference view id")?;
        if ref_id >= n {
            return Err(Error::parse(
                origin,
                tok.0,
                format!("reference view id {ref_id} is out of range: the file has N = {n} views"),
            ));
        }
        if !seen.insert(ref_id) {
            return Err(Error::parse(
                origin,
                tok.0,
                format!("reference view {ref_id} has a second record"),
            ));
        }
        let m = int(next("the source count")?, "the source count")?;
        let mut sources = Vec::with_capacity(m.min(1024));
        for _ in 0..m {
            let tok = next(&format!("a source of view {ref_id}"))?;
            let id = int(tok, "the source view id")?;
            if id >= n {
                return Err(Error::parse(
                    origin,
                    tok.0,
                    format!("source view id {id} (of view {ref_id}) is out of range: the file has N = {n} views"),
                ));
            }
            let (line, s) = next(&format!("the score of source {id} of view {ref_id}"))?;
            let score: f64 = s
                .parse()
                .ok()
                .filter(|v: &f64| v.is_finite())
                .ok_or_else(|| {
                    Error::parse(
                        origin,
                        line,
                        format!("the score {s:?} is not a finite number"),
                    )
                })?;
            sources.push((id, score));
        }
        entries.push(PairEntry { ref_id, sources });
    }
    if let Some((line, tok)) = it.next() {
        return Err(Error::parse(
            origin,
            line,
            format!(
                "the file says N = {n} views but has more records (found {tok:?} after the last)"
            ),
        ));
    }
    Ok(PairList { entries })
}

/// The text of a pair file.
pub fn pair_to_string(pairs: &PairList) -> String {
    let mut s = format!("{}\n", pairs.entries.len());
    for e in &pairs.entries {
        s += &format!("{}\n{}", e.ref_id, e.sources.len());
        for (id, score) in &e.sources {
            s += &format!(" {id} {score}");
        }
        s.push('\n');
    }
    s
}

/// Writes a pair file. Ids must be below the number of records, as the reader requires.
pub fn write_pair(path: &Path, pairs: &PairList) -> Result<()> {
    let n = pairs.entries.len();
    for e in &pairs.entries {
        if let Some(bad) = std::iter::once(e.ref_id)
            .chain(e.sources.iter().map(|s| s.0))
            .find(|&id| id >= n)
        {
            return Err(Error::invalid(
                path,
                format!(
                    "view id {bad} (record of view {}) is out of range for {n} records",
                    e.ref_id
                ),
            ));
        }
    }
    let text = pair_to_string(pairs);
    atomic_write(path, |w| w.write_all(text.as_bytes()))
}
