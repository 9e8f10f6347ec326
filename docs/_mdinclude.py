"""Turn sections of the project's Markdown files into reStructuredText includes at build time.

The README stays the one source of the decisions table,
the MATLAB table, the Table 1 commands and the deployment guide; ``conf.py``
calls :func:`write_includes` so the user guide includes what they say today.
Only the Markdown those files use is handled: ``#`` headings, paragraphs,
fenced code blocks, pipe tables, inline code, bold and links.
"""

import pathlib
import re

_CODE = re.compile(r"`([^`]+)`")
_LINK = re.compile(r"(?<!!)\[([^\]]+)\]\(([^)]+)\)")


def _inline(text):
    """Markdown inline markup to reST: code, links; bold is the same in both."""
    pieces = []
    pos = 0
    for m in _CODE.finditer(text):
        pieces.append(_plain(text[pos:m.start()]))
        pieces.append("``" + m.group(1).replace("\\|", "|") + "``")
        pos = m.end()
    pieces.append(_plain(text[pos:]))
    return "".join(pieces)


def _plain(text):
    """Escape what reST would read as markup in running text; convert links."""
    text = re.sub(r"(?<!\\)\|", r"\\|", text)          # substitution references
    text = re.sub(r"(?<=\w)_(?=\W|$)", r"\\_", text)    # trailing underscores: references
    return _LINK.sub(lambda m: f"`{m.group(1)} <{m.group(2)}>`__", text)


def _split_row(line):
    cells = re.split(r"(?<!\\)\|", line.strip().strip("|"))
    return [c.strip() for c in cells]


def _table(lines):
    header = _split_row(lines[0])
    rows = [_split_row(line) for line in lines[2:]]
    out = [".. list-table::", "   :header-rows: 1", ""]
    for row in [header] + rows:
        row = row + [""] * (len(header) - len(row))
        for i, cell in enumerate(row):
            out.append(("   * - " if i == 0 else "     - ") + _inline(cell))
    return out + [""]


def md_to_rst(markdown, heading_chars="-~^\""):
    """Convert the small Markdown subset of this project's files to reST."""
    lines = markdown.splitlines()
    out = []
    i = 0
    while i < len(lines):
        line = lines[i]
        fence = re.match(r"^```(\w*)\s*$", line)
        if fence:
            lang = {"": "none", "sh": "bash"}.get(fence.group(1), fence.group(1))
            out += [f".. code-block:: {lang}", ""]
            i += 1
            while i < len(lines) and not lines[i].startswith("```"):
                out.append("   " + lines[i] if lines[i].strip() else "")
                i += 1
            out.append("")
            i += 1
            continue
        heading = re.match(r"^(#+)\s+(.*)$", line)
        if heading:
            title = _inline(heading.group(2))
            char = heading_chars[min(len(heading.group(1)) - 2, len(heading_chars) - 1)]
            out += [title, char * len(title), ""]
            i += 1
            continue
        if line.startswith("|"):
            block = []
            while i < len(lines) and lines[i].startswith("|"):
                block.append(lines[i])
                i += 1
            out += _table(block)
            continue
        if not line.strip():
            out.append("")
        elif line.startswith("- "):
            out.append("- " + _inline(line[2:]))
        else:
            out.append(_inline(line))
        i += 1
    return "\n".join(out).rstrip() + "\n"


def markdown_section(path, title):
    """The body of the ``## title...`` section of a Markdown file, up to the next heading of its level."""
    text = pathlib.Path(path).read_text(encoding="utf-8")
    m = re.search(rf"^(#+) {re.escape(title)}.*$", text, flags=re.MULTILINE)
    if m is None:
        raise ValueError(f"{path} has no section starting with {title!r}")
    level = len(m.group(1))
    rest = text[m.end():]
    end = re.search(rf"^#{{1,{level}}} ", rest, flags=re.MULTILINE)
    return rest[:end.start()] if end else rest


def write_includes(root, outdir, sections):
    """Write each ``name: (file, section title or None)`` of `sections` to ``outdir/name.rst``.

    A file is rewritten only when its text changes, so Sphinx rebuilds
    only the pages that include it.
    """
    outdir = pathlib.Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    for name, (source, title) in sections.items():
        path = pathlib.Path(root) / source
        body = path.read_text(encoding="utf-8") if title is None else markdown_section(path, title)
        if title is None:
            body = re.sub(r"\A#+ .*\n", "", body)     # the including page gives the title
        rst = md_to_rst(body)
        target = outdir / f"{name}.rst"
        if not target.exists() or target.read_text(encoding="utf-8") != rst:
            target.write_text(rst, encoding="utf-8")
