"""MkDocs hooks of the documentation site (`hooks` in mkdocs.yml).

Two kinds of page are not in docs/ and are added to every build here:

- the CLI reference, generated from the `slfm` Typer app by Typer's own Markdown generator (what
  `typer slfm_cli.cli utils docs` prints), so it cannot drift from the code;
- the committed results (every `report.md`, `reproduction.md`, figure and video under results/),
  results/README.md and BENCHMARKS.md, served from where they are committed. Copying them into docs/
  would put every figure in git twice and let the copies go stale when `slfm report` rewrites a folder.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))  # document the CLI of this checkout, not of an installed copy elsewhere

CLI_REFERENCE = "reference/cli.md"
# committed files outside docs/ and the page each becomes; results/README.md cannot keep its name, which
# MkDocs would serve as results/index.html, the page docs/results/index.md already is
RENAMED = {"BENCHMARKS.md": "benchmarks.md", "results/README.md": "results/tables.md"}
RESULT_SUFFIXES = (".md", ".png", ".mp4")


def cli_reference_markdown() -> str:
    """The Markdown reference of every `slfm` command and option, from the Typer app itself."""
    import typer
    from typer.cli import get_docs_for_click
    from typer.core import MARKUP_MODE_KEY

    from slfm_cli.cli import app

    command = typer.main.get_command(app)
    ctx = typer.Context(command, info_name="slfm")
    ctx.ensure_object(dict)[MARKUP_MODE_KEY] = app.rich_markup_mode  # as `typer ... utils docs` sets it
    text = get_docs_for_click(obj=command, ctx=ctx, name="slfm", title="CLI reference")
    title, _, body = text.partition("\n")
    return (f"{title}\n\nGenerated from the `slfm` command's own help at every build of this site "
            "(`scripts/mkdocs_hooks.py`); `slfm COMMAND --help` prints the same.\n" + body)


def committed_results() -> list[str]:
    """The results files the site serves: the tracked ones (a reader's own untracked runs under results/
    are not part of the site), or every one where this is not a git checkout."""
    try:
        listed = subprocess.run(["git", "ls-files", "-z", "results"], cwd=ROOT, capture_output=True,
                                check=True).stdout.decode().split("\0")
    except (OSError, subprocess.CalledProcessError):
        listed = [p.relative_to(ROOT).as_posix() for p in (ROOT / "results").rglob("*") if p.is_file()]
    return sorted(p for p in listed if p.endswith(RESULT_SUFFIXES) and p not in RENAMED)


def mounted_files() -> dict[str, str]:
    """{page or file of the site: the committed file it is served from}, both relative to the root."""
    files = {site: source for source, site in RENAMED.items()}
    files.update({path: path for path in committed_results()})
    return files


def on_files(files, config):
    from mkdocs.structure.files import File

    files.append(File.generated(config, CLI_REFERENCE, content=cli_reference_markdown()))
    for site, source in mounted_files().items():
        files.append(File.generated(config, site, abs_src_path=str(ROOT / source)))
    return files
