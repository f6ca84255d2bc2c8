"""mkdocs hook: the README is the home page, its repository-relative links pointed into the site."""

import re
from pathlib import Path

_LINKS = [
    (re.compile(r"\]\(docs/"), "]("),
    (re.compile(r"\]\(benchmarks/results\.md"), "](benchmarks.md"),
]


def on_page_markdown(markdown, page, config, files):
    if page.file.src_uri != "index.md":
        return markdown
    markdown = (Path(config.config_file_path).parent / "README.md").read_text(encoding="utf-8")
    for pattern, replacement in _LINKS:
        markdown = pattern.sub(replacement, markdown)
    return markdown
