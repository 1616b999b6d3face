#!/usr/bin/env python3
"""Doc-comment lint: `///` and `//!` paragraphs must read as complete sentences.

    .venv/bin/python scripts/lint_doc_comments.py [PATH ...]    (default: src tests)

Exits 1 and prints `file:line: reason` for every finding. Three rules, applied to the prose of a
doc comment (code fences, headings, table rows and link definitions are not prose):

1. unterminated: the last line of a paragraph (text up to a blank doc line, a fence, a heading,
   a table or the end of the comment) ends in `.`, `:`, `!`, `?` or `)`, optionally followed by
   closing quotes, emphasis or a backtick. A list item that is followed by another item may also
   end in `;` or `,`.
2. broken line: a line of a paragraph that does not end in `.`, `!`, `?` or `:` (so the next line
   continues its sentence) stops short: the next line's first word, or the code span it opens,
   would have fitted with room to spare (`SLACK` columns under `WIDTH`). This is what an edit that cut a sentence leaves behind:
   "warp its\\n//! features onto the\\n//! reference's ...".
3. repeated: the same sentence (30 characters or more) twice in one doc comment.
"""
import os
import re
import sys

WIDTH = 100  # rustfmt.toml's max_width: the width the comments are wrapped to.
SLACK = 12  # a line is "short" when the next line's first word fits with this many columns left.

DOC = re.compile(r"^(\s*)(///|//!)(?!/)(.*)$")
END = re.compile(r"[.:!?)][\"'*_`\]]*$")
ITEM_END = re.compile(r"[.:!?);,][\"'*_`\]]*$")
LIST_ITEM = re.compile(r"^(?:[-*+]|\d+[.)])\s")
LINK_DEF = re.compile(r"^\[[^\]]+\]:\s*\S+\s*$")
HTML = re.compile(r"^<(?!https?:)[A-Za-z/!]")
SENTENCE = re.compile(r"(?<=[.!?])\s+(?=[A-Z`(])")


def doc_blocks(lines):
    """Runs of consecutive doc lines of one kind and indentation, each a list of (line number,
    full line, text after the marker)."""
    blocks, cur, key = [], [], None
    for no, line in enumerate(lines, 1):
        m = DOC.match(line)
        k = (m.group(1), m.group(2)) if m else None
        if k is None or k != key:
            if cur:
                blocks.append(cur)
            cur = []
        key = k
        if m:
            text = m.group(3)
            cur.append((no, line.rstrip("\n"), text[1:] if text.startswith(" ") else text))
    if cur:
        blocks.append(cur)
    return blocks


def paragraphs(block):
    """Prose paragraphs of one doc comment: lists of (line number, full line, text, is_item)."""
    paras, cur, fence = [], [], None
    for no, full, text in block:
        t = text.strip()
        if fence is not None:
            if t.startswith(fence):
                fence = None
            continue
        if t.startswith("```") or t.startswith("~~~"):
            fence = t[:3]
            paras.append(cur)
            cur = []
            continue
        if not t or t.startswith("#") or t.startswith("|") or LINK_DEF.match(t) or HTML.match(t):
            paras.append(cur)
            cur = []
            continue
        cur.append((no, full.rstrip(), t, bool(LIST_ITEM.match(t))))
    paras.append(cur)
    return [p for p in paras if p]


def first_word(text):
    """The text a line could have taken from the start of the next: its first word, or the whole
    code span it opens (a span is not broken across lines)."""
    m = re.match(r"`[^`]*`\S*", text) if text.startswith("`") else None
    return m.group(0) if m else text.split()[0]


def check_paragraph(para):
    """(line number, reason) for rules 1 and 2 in one paragraph."""
    found = []
    for i, (no, full, text, _) in enumerate(para):
        nxt = para[i + 1] if i + 1 < len(para) else None
        if nxt is None:
            if not END.search(text):
                found.append((no, f"paragraph ends mid-sentence: ...{text[-40:]!r}"))
            continue
        if nxt[3]:
            # The next line starts a list item: this line ends an item or the lead-in.
            if not ITEM_END.search(text):
                found.append((no, f"list item or lead-in ends mid-sentence: ...{text[-40:]!r}"))
            continue
        word = first_word(nxt[2])
        if (
            not re.search(r"[.!?:]$", text)
            and len(full) + 1 + len(word) <= WIDTH - SLACK
        ):
            found.append((no, f"line broken short mid-sentence (next: {word!r}): ...{text[-40:]!r}"))
    return found


def check_repeats(block):
    """(line number, reason) for rule 3 in one doc comment."""
    prose, fence = [], False
    for no, _, text in block:
        t = text.strip()
        if t.startswith("```") or t.startswith("~~~"):
            fence = not fence
            continue
        if not fence and t and not t.startswith("|"):
            prose.append((no, t))
    # The prose as one string, and the line each character offset comes from.
    joined, line_at = "", []
    for no, t in prose:
        joined += t + " "
        line_at += [no] * (len(t) + 1)
    found, first, pos = [], {}, 0
    for s in SENTENCE.split(joined):
        start = joined.index(s, pos)
        pos = start + len(s)
        s = s.strip()
        if len(s) < 30:
            continue
        if s in first:
            found.append((line_at[start], f"sentence repeated from line {first[s]}: {s[:50]!r}"))
        else:
            first[s] = line_at[start]
    return found


def lint_text(source):
    """All findings of one file's text: sorted (line number, reason)."""
    found = []
    for block in doc_blocks(source.splitlines()):
        for para in paragraphs(block):
            found += check_paragraph(para)
        found += check_repeats(block)
    return sorted(found)


def rust_files(paths):
    for p in paths:
        if os.path.isfile(p):
            yield p
            continue
        for d, dirs, files in os.walk(p):
            dirs.sort()
            for f in sorted(files):
                if f.endswith(".rs"):
                    yield os.path.join(d, f)


def main(argv):
    paths = argv or ["src", "tests"]
    n = 0
    for f in rust_files(paths):
        with open(f, encoding="utf-8") as fh:
            text = fh.read()
        for no, why in lint_text(text):
            print(f"{f}:{no}: {why}")
            n += 1
    if n:
        print(f"lint_doc_comments: {n} finding(s)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    if not sys.argv[1:]:
        os.chdir(root)
    sys.exit(main(sys.argv[1:]))
