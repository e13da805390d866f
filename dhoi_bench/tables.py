"""Writers of the generated tables: markdown, LaTeX (booktabs) and CSV text from a header and rows of cells, and
atomic file writes. No tabulate/jinja2: the output is fixed by this code, so tables regenerate byte-identically."""
from __future__ import annotations

import csv
import io
from pathlib import Path

from dhoi_bench.core.files import atomic_write_bytes


def latex_escape(text: str) -> str:
    """`text` with LaTeX's special characters escaped."""
    for a, b in (("\\", r"\textbackslash{}"), ("&", r"\&"), ("%", r"\%"), ("$", r"\$"), ("#", r"\#"),
                 ("_", r"\_"), ("{", r"\{"), ("}", r"\}"), ("~", r"\textasciitilde{}"), ("^", r"\^{}")):
        text = text.replace(a, b)
    return text.replace(r"\textbackslash\{\}", r"\textbackslash{}")


def markdown_table(columns: list[str], rows: list[list[str]], align_first_left: bool = True) -> str:
    """A markdown table; every column right-aligned but the first (left unless `align_first_left` is False)."""
    lines = ["| " + " | ".join(columns) + " |",
             "|" + ("---|" if align_first_left else "---:|") + "---:|" * (len(columns) - 1)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def latex_table(columns: list[str], rows: list[list[str]], caption: str) -> str:
    """A booktabs table environment; "±" in a cell becomes $\\pm$."""
    spec = "l" + "r" * (len(columns) - 1)
    body = [r"\begin{table}[t]", r"\centering", rf"\caption{{{latex_escape(caption)}}}",
            rf"\begin{{tabular}}{{{spec}}}", r"\toprule",
            " & ".join(latex_escape(c) for c in columns) + r" \\", r"\midrule"]
    body += [" & ".join(latex_escape(c).replace("±", r"$\pm$") for c in r) + r" \\" for r in rows]
    body += [r"\bottomrule", r"\end{tabular}", r"\end{table}"]
    return "\n".join(body) + "\n"


def csv_text(columns: list[str], rows: list[list[str]]) -> str:
    """CSV text (\\n line ends) of a header and rows."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(columns)
    w.writerows(rows)
    return buf.getvalue()


def write_text(path: Path, text: str) -> Path:
    """Write `text` (UTF-8) to `path` atomically; returns `path`."""
    atomic_write_bytes(path, lambda f: f.write(text.encode()))
    return path


def write_bytes(path: Path, data: bytes) -> Path:
    """Write `data` to `path` atomically; returns `path`."""
    atomic_write_bytes(path, lambda f: f.write(data))
    return path
