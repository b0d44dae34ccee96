"""A report written twice from one description: Markdown beside its images, and one
self-contained HTML file (images inlined as data URIs)."""

from __future__ import annotations

import base64
import html
import os
from pathlib import Path

from .._io import atomic_output


class Report:
    """Headings, paragraphs, tables and images, in order."""

    def __init__(self, title: str) -> None:
        self.title = title
        self.blocks: list[tuple[str, object]] = []

    def heading(self, text: str) -> None:
        self.blocks.append(("heading", text))

    def paragraph(self, text: str) -> None:
        self.blocks.append(("paragraph", text))

    def table(self, header: list[str], rows: list[list[str]]) -> None:
        self.blocks.append(("table", (header, rows)))

    def image(self, path: str | os.PathLike, caption: str) -> None:
        self.blocks.append(("image", (Path(path), caption)))

    def markdown(self, folder: Path) -> str:
        lines = [f"# {self.title}", ""]
        for kind, value in self.blocks:
            if kind == "heading":
                lines += [f"## {value}", ""]
            elif kind == "paragraph":
                lines += [str(value), ""]
            elif kind == "table":
                header, rows = value
                lines += ["| " + " | ".join(header) + " |", "|---|" + "---:|" * (len(header) - 1)]
                lines += ["| " + " | ".join(row) + " |" for row in rows] + [""]
            else:
                path, caption = value
                lines += [f"![{caption}]({os.path.relpath(path, folder)})", "", f"*{caption}*", ""]
        return "\n".join(lines)

    def html(self) -> str:
        parts = [
            f"<!doctype html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}</title>",
            "<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
            "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:3px 8px;"
            "text-align:right}td:first-child,th:first-child{text-align:left}img{max-width:100%}"
            "figcaption{font-style:italic;color:#444}</style></head><body>",
            f"<h1>{html.escape(self.title)}</h1>",
        ]
        for kind, value in self.blocks:
            if kind == "heading":
                parts.append(f"<h2>{html.escape(str(value))}</h2>")
            elif kind == "paragraph":
                parts.append(f"<p>{html.escape(str(value))}</p>")
            elif kind == "table":
                header, rows = value
                parts.append("<table><tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in header) + "</tr>")
                parts += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in row) + "</tr>" for row in rows]
                parts.append("</table>")
            else:
                path, caption = value
                data = base64.b64encode(path.read_bytes()).decode()
                parts.append(
                    f"<figure><img alt='{html.escape(caption)}' src='data:image/png;base64,{data}'>"
                    f"<figcaption>{html.escape(caption)}</figcaption></figure>"
                )
        parts.append("</body></html>")
        return "\n".join(parts)

    def write(self, folder: str | os.PathLike) -> tuple[Path, Path]:
        """``folder/report.md`` and ``folder/report.html``; every image must exist."""
        folder = Path(folder)
        missing = [str(v[0]) for k, v in self.blocks if k == "image" and not v[0].is_file()]
        if missing:
            raise FileNotFoundError(f"the report names images that do not exist: {', '.join(missing)}")
        with atomic_output(folder / "report.md") as tmp:
            tmp.write_text(self.markdown(folder))
        with atomic_output(folder / "report.html") as tmp:
            tmp.write_text(self.html())
        return folder / "report.md", folder / "report.html"
