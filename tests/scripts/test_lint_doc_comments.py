#!/usr/bin/env python3
"""Known answers for scripts/lint_doc_comments.py: complete doc paragraphs pass, a paragraph cut
mid-sentence, a line broken short inside a sentence and a repeated sentence are each reported at
their line, and the command-line tool exits non-zero naming file and line."""
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(ROOT, "scripts"))
import lint_doc_comments as lint  # noqa: E402

GOOD = '''\
//! One cascade stage (the official `model_cas.py`): per source view, warp its features onto the
//! reference's depth hypotheses, correlate in 8 groups and regularise.
//!
//! # Shapes
//!
//! | tensor | shape |
//! |---|---|
//! | volume | `[B, 8, D, h, w]` |
//!
//! ```text
//! a code line that ends without a full stop
//! ```
//!
//! A list:
//! - the first item;
//! - the second item, which is long enough to wrap onto a second line of the comment before it
//!   ends (here).
//!
//! Vis-MVSNet ("Visibility-aware Multi-view Stereo Network", Zhang et al., BMVC 2020, the paper,
//! <https://arxiv.org/abs/2008.07928>) is cited by its autolink.
//!
//! [`Tensor`]: tch::Tensor
use tch::Tensor;

/// The camera for an image resized by `sx` horizontally and `sy` vertically (fx, cx scaled by
/// `sx`; fy, cy by `sy`), as the official preprocessing does.
pub fn scaled() {}

/// Is it?
//// An ordinary comment, not a doc comment, that stops
fn f() {
    /// Half-width of the window, in bins (the paper's ±2).
    let _x = 2;
}
'''

assert lint.lint_text(GOOD) == [], lint.lint_text(GOOD)

# The example: a sentence broken after "onto the" although "reference's" would fit.
BROKEN = '''\
//! One cascade stage (the official `model_cas.py` and `homography.py`): per source view, warp its
//! features onto the
//! reference's depth hypotheses, correlate in 8 groups.
'''
found = lint.lint_text(BROKEN)
assert [n for n, _ in found] == [2], found
assert "broken short" in found[0][1], found

# A code span that would have fitted counts as one word; one too long to fit does not.
SPAN = '''\
/// The official 2x4x4 camera layout: `[0]` = extrinsic, `[1][:3,:3]` = K,
/// `[1][3]` = (d_min, Δ, d_num, d_max).
/// A short line, then
/// `a_code_span_that_is_far_too_long_to_have_fitted_on_the_previous_line()` follows it.
fn g() {}
'''
assert [n for n, _ in lint.lint_text(SPAN)] == [1], lint.lint_text(SPAN)

# The last line of a paragraph without terminal punctuation, before a blank doc line and at the
# end of a comment; a list that ends with an unterminated item.
UNTERMINATED = '''\
//! Vis-MVSNet ("Visibility-aware Multi-view Stereo Network", Zhang et al., BMVC 2020,
//!
//! The second paragraph ends properly.

/// Bytes of the volume `[B, C, D, H, W]`
const X: i64 = 1;

/// Steps:
/// - first;
/// - then the last, unterminated
fn h() {}
'''
found = lint.lint_text(UNTERMINATED)
assert [n for n, _ in found] == [1, 5, 10], found
assert all("mid-sentence" in why for _, why in found), found

# A list item followed by another item may end in `;` or `,`, not in a bare word.
ITEMS = '''\
/// Two cases:
/// - the first,
/// - the second without a comma
/// - the third.
fn i() {}
'''
assert [n for n, _ in lint.lint_text(ITEMS)] == [3], lint.lint_text(ITEMS)

REPEATED = '''\
/// The volume is built in one pass, without the warped features. It is exact.
/// The volume is built in one pass, without the warped features.
fn j() {}
'''
found = lint.lint_text(REPEATED)
assert [n for n, _ in found] == [2] and "repeated from line 1" in found[0][1], found

# The tool: exit 1 with file:line for a bad file, 0 for a good one.
with tempfile.TemporaryDirectory() as d:
    good, bad = os.path.join(d, "good.rs"), os.path.join(d, "bad.rs")
    with open(good, "w") as fh:
        fh.write(GOOD)
    with open(bad, "w") as fh:
        fh.write(BROKEN)
    tool = os.path.join(ROOT, "scripts/lint_doc_comments.py")
    r = subprocess.run([sys.executable, tool, good], capture_output=True, text=True)
    assert r.returncode == 0 and r.stdout == "", (r.returncode, r.stdout)
    r = subprocess.run([sys.executable, tool, d], capture_output=True, text=True)
    assert r.returncode == 1 and f"{bad}:2:" in r.stdout and "good.rs" not in r.stdout, r.stdout
print("lint_doc_comments: ok")
