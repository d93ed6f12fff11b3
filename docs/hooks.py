"""mkdocs hooks: the performance page is generated from the benchmark results files
(``benchmarks/results_*.md``, each with its command and machine), and the changelog
page is the repository's CHANGELOG.md, so neither is ever copied by hand."""

from __future__ import annotations

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]
MARKER = re.compile(r"<!-- include (\S+) -->")


def on_page_markdown(markdown: str, page, config, files) -> str:
    def include(match: re.Match) -> str:
        path = ROOT / match.group(1)
        text = path.read_text()
        # demote the included file's headings below the page's own
        return re.sub(r"^(#+) ", lambda m: "#" * (len(m.group(1)) + 1) + " ", text, flags=re.M)

    return MARKER.sub(include, markdown)
