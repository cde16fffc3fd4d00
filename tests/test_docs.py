"""The documentation: the README as a front page, the generated CLI reference, the site's figures, the
results index, and wording that names machines and runs for a reader rather than relative to when
they were written."""

from __future__ import annotations

import importlib.util
import io
import json
import re
import subprocess
import tokenize
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import typer
from typer.testing import CliRunner

from slfm_cli.cli import app

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
TEST_COMMAND = "bash scripts/setup.sh && .venv/bin/python -m pytest -q"
MAX_README_WORDS = 1500
POSTER = "docs/assets/slfm-branches.png"  # the README's and the home page's branch-video poster


def hooks():
    spec = importlib.util.spec_from_file_location("mkdocs_hooks", ROOT / "scripts" / "mkdocs_hooks.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def tracked(*patterns: str) -> list[Path]:
    listed = subprocess.run(["git", "ls-files", "-z", *patterns], cwd=ROOT, capture_output=True, check=True)
    return [ROOT / p for p in listed.stdout.decode().split("\0") if p]


def markdown_links(text: str) -> list[str]:
    """Targets of the inline links and images of a Markdown text, outside fenced code."""
    prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.findall(r"!?\[[^\]]*\]\(([^)\s]+)\)", prose)


# --- the README ------------------------------------------------------------------------------------

def test_readme_is_a_short_front_page():
    words = len(README.read_text().split())
    assert words <= MAX_README_WORDS, f"README.md has {words} words (at most {MAX_README_WORDS})"


def test_readme_gives_the_two_commands_and_ci_runs_its_test_command_first():
    first_block = README.read_text().split("```bash\n", 1)[1].split("```", 1)[0]
    commands = [line for line in first_block.splitlines() if line and not line.startswith("#")]
    assert commands == ["bash scripts/setup.sh && bash scripts/demo.sh", TEST_COMMAND]
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.strip() and not line.lstrip().startswith("#")]
    first_command = next(line for line in ci if not line.startswith(("set ", "cd ")))
    assert first_command == TEST_COMMAND


# a figure as the scorecards print it: '0.898 ± 0.040', '-0.150 [-0.237, -0.057]'
SCORECARD_FIGURE = re.compile(r"[+-]?\d+\.\d+ (?:± \d+\.\d+|\[[+-]?\d+\.\d+, [+-]?\d+\.\d+\])")


def findings_rows() -> list[tuple[str, str, str, Path]]:
    """(claim, ours, verdict, scorecard) of each row of the README's Findings table, minus signs as the
    scorecards print them."""
    section = README.read_text().split("## Findings", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        if len(cells) != 5 or cells[0] in ("claim", "---"):
            continue
        claim, _, ours, verdict, card = (c.replace("−", "-") for c in cells)
        rows.append((claim, ours, verdict, ROOT / markdown_links(card)[0]))
    return rows


def test_the_readme_findings_quote_their_scorecards():
    """Every figure of a Findings row is in the scorecard it links, and the row's first figure stands on a
    scorecard row with the row's first verdict: a regenerated scorecard leaves no stale number or verdict."""
    rows = findings_rows()
    assert len(rows) >= 10
    for claim, ours, verdict, card in rows:
        text = card.read_text()
        figures = SCORECARD_FIGURE.findall(ours)
        for figure in figures:
            assert figure in text, f"README Findings '{claim}': {figure} is not in {card.relative_to(ROOT)}"
        if figures:
            first_verdict = re.split(r" / |; | \(", verdict)[0]
            assert any(figures[0] in line and f"| {first_verdict}" in line for line in text.splitlines()), (
                f"README Findings '{claim}': no row of {card.relative_to(ROOT)} has {figures[0]} with verdict "
                f"'{first_verdict}'")


def test_readme_links_resolve():
    for target in markdown_links(README.read_text()):
        if re.match(r"[a-z]+:", target):
            continue
        assert (ROOT / target.split("#")[0]).exists(), f"README.md links to missing {target}"
    assert POSTER in markdown_links(README.read_text())


# --- the CLI reference ------------------------------------------------------------------------------

def command_sections(reference: str) -> dict[str, str]:
    """{command name: its part of the reference}, split at the generator's `## slfm NAME` headings."""
    parts = re.split(r"^## `slfm (\S+)`$", reference, flags=re.M)
    return dict(zip(parts[1::2], parts[2::2], strict=True))


def help_options(*args: str) -> set[str]:
    result = CliRunner().invoke(app, [*args, "--help"], env={"COLUMNS": "300", "TERMINAL_WIDTH": "300"})
    assert result.exit_code == 0, result.output
    return set(re.findall(r"(?<![\w-])--[a-z0-9][a-z0-9-]*", result.output))


def test_cli_reference_names_every_command_and_option_of_the_help():
    reference = hooks().cli_reference_markdown()
    sections = command_sections(reference)
    group = typer.main.get_command(app)
    names = sorted(group.commands)
    assert sorted(sections) == names
    top = CliRunner().invoke(app, ["--help"], env={"COLUMNS": "300", "TERMINAL_WIDTH": "300"}).output
    for name in names:
        assert re.search(rf"\b{re.escape(name)}\b", top), f"`slfm --help` does not list {name}"
        command = group.commands[name]
        declared = {opt for param in command.params if not getattr(param, "hidden", False)
                    for opt in (*param.opts, *param.secondary_opts) if opt.startswith("-")}
        shown = help_options(name)
        assert declared <= shown, f"`slfm {name} --help` misses {sorted(declared - shown)}"
        missing = sorted(opt for opt in shown | declared
                         if not re.search(rf"(?<![\w-]){re.escape(opt)}(?![\w-])", sections[name]))
        assert not missing, f"the CLI reference of `slfm {name}` misses {missing}"
        arguments = [p.name for p in command.params if p.param_type_name == "argument"]
        for argument in arguments:
            assert re.search(rf"^\* `{re.escape(argument)}(\.\.\.)?[ `]", sections[name], flags=re.M | re.I), \
                f"the CLI reference of `slfm {name}` misses its argument {argument}"


# --- the site's figures --------------------------------------------------------------------------

def test_every_figure_of_the_site_is_a_committed_report_output():
    """A page shows only figures `slfm report` (or `slfm render`, for a video poster) wrote, served from
    results/ where they are committed; the one copy in docs/ is the front page's poster."""
    served = set(hooks().mounted_files())
    report_outputs = {p.relative_to(ROOT).as_posix() for p in tracked("results")} & served
    assert any(p.endswith(".png") for p in report_outputs), "the site serves no committed figure"
    pages = sorted((ROOT / "docs").rglob("*.md"))
    assert pages
    for page in pages:
        site_dir = page.parent.relative_to(ROOT / "docs")
        for target in markdown_links(page.read_text()):
            if not target.endswith((".png", ".gif", ".jpg", ".svg")):
                continue
            resolved = (Path("/") / site_dir / target).resolve().relative_to("/").as_posix()
            if (ROOT / "docs" / resolved).as_posix() == (ROOT / POSTER).as_posix():
                continue
            assert resolved in report_outputs, f"{page.relative_to(ROOT)} shows {target}, not a committed report figure"


def nav_pages(entry) -> list[str]:
    """Every page a mkdocs.yml `nav` entry (a page, a titled page or a titled section) names."""
    if isinstance(entry, str):
        return [entry]
    if isinstance(entry, list):
        return [page for item in entry for page in nav_pages(item)]
    return [page for value in entry.values() for page in nav_pages(value)]


def test_every_page_of_the_site_is_in_the_navigation_and_every_nav_page_exists():
    """`mkdocs build --strict` (CI) fails on a page outside the navigation; a results folder committed
    with its report but without a nav entry is caught here, before CI."""
    import yaml

    config = yaml.load((ROOT / "mkdocs.yml").read_text(), Loader=yaml.BaseLoader)
    in_nav = set(nav_pages(config["nav"]))
    served = {p.relative_to(ROOT / "docs").as_posix() for p in (ROOT / "docs").rglob("*.md")}
    site_hooks = hooks()
    served |= {site for site in site_hooks.mounted_files() if site.endswith(".md")}
    served.add(site_hooks.CLI_REFERENCE)
    assert served - in_nav == set(), "pages outside mkdocs.yml's nav"
    assert in_nav - served == set(), "nav pages that do not exist"


# --- the results index ---------------------------------------------------------------------------

def machines_of(folder: Path) -> set[str]:
    kinds = set()
    for table in folder.rglob("*.parquet"):
        meta = json.loads((pq.read_schema(table).metadata or {}).get(b"slfm", b"{}"))
        machine = meta.get("machine")
        kinds.add(f"{machine['cpu']} ({machine['torch_cpu_capability']})" if machine else "unrecorded")
    return kinds


def test_results_index_names_every_folder_and_the_cpu_kinds_its_tables_record():
    text = (ROOT / "results" / "README.md").read_text()
    index = text.split("<!-- --8<-- [start:index] -->", 1)[1].split("<!-- --8<-- [end:index] -->", 1)[0]
    rows = {m.group(1): m.group(2) for m in re.finditer(r"^\| `([^`]+)/` \| [^|]* \| ([^|]*) \| [^|]* \|$",
                                                         index, flags=re.M)}
    folders = sorted(p.name for p in (ROOT / "results").iterdir() if p.is_dir() and any(p.rglob("*.parquet")))
    assert sorted(rows) == folders
    every_kind = set().union(*(machines_of(ROOT / "results" / f) for f in folders)) - {"unrecorded"}
    for folder in folders:
        kinds, cell = machines_of(ROOT / "results" / folder), rows[folder]
        for kind in every_kind:
            assert (kind in cell) == (kind in kinds), f"results/README.md: {folder}'s CPU kinds are {sorted(kinds)}"
        assert ("not recorded" in cell) == ("unrecorded" in kinds), f"results/README.md: {folder}: {sorted(kinds)}"


# --- wording -------------------------------------------------------------------------------------

# A machine or a run named relative to when the text was written means nothing to its reader: name a
# machine by CPU model and instruction set, a result by the command that made it.
RELATIVE_WORDING = re.compile("|".join([
    r"\bsessions?\b",
    r"\bthis (machine|computer|host|vm)\b",
    r"\bthe project's (machine|intel|amd|xeon|epyc)\b",
    r"\bthis project's (machine|intel|amd|xeon|epyc)\b",
    r"\b(the|an?) (amd|intel) machine\b",
    r"\b(the|an?) (previous|earlier|later|next|last) (machine|run|measurement|build)\b",
    r"\b(the default now|now the default)\b",
    r"\b(today|yesterday|at the moment)\b",
    r"\b(cores?|machine) here\b",
]), re.I)
GENERATED = re.compile(r"results/.+/(report|reproduction)\.md$")  # written by `slfm report`


def comment_blocks(source: str) -> list[tuple[int, str]]:
    """(first line, text) of every run of consecutive comment lines of a Python source."""
    blocks: list[tuple[int, str]] = []
    last = -2
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            if tok.start[0] == last + 1 and blocks:
                blocks[-1] = (blocks[-1][0], blocks[-1][1] + " " + tok.string.lstrip("# "))
            else:
                blocks.append((tok.start[0], tok.string.lstrip("# ")))
            last = tok.start[0]
    return blocks


def report_strings(source: str) -> list[tuple[int, str]]:
    return [(tok.start[0], tok.string) for tok in tokenize.generate_tokens(io.StringIO(source).readline)
            if tok.type == tokenize.STRING]


def texts_for_readers():
    for path in tracked():
        name = path.relative_to(ROOT).as_posix()
        if not path.is_file():
            continue
        if name.endswith((".md", ".yml")) and not GENERATED.match(name):
            text = path.read_text()
            yield name, [(i + 1, line) for i, line in enumerate(text.splitlines())], " ".join(text.split())
        elif name.endswith(".py"):
            source = path.read_text()
            parts = comment_blocks(source) + (report_strings(source) if name.startswith("slfm_cli/report/") else [])
            yield name, parts, " ".join(text for _, text in parts)
        elif name.endswith(".sh") or name == ".ci/run":
            lines = [(i + 1, line) for i, line in enumerate(path.read_text().splitlines())
                     if line.lstrip().startswith("#")]
            yield name, lines, " ".join(" ".join(line.split()) for _, line in lines)


def test_no_text_names_a_machine_or_run_relative_to_when_it_was_written():
    found = []
    for name, parts, joined in texts_for_readers():
        for match in RELATIVE_WORDING.finditer(joined):
            line = next((n for n, text in parts if match.group(0).split()[0] in text), "?")
            found.append(f"{name}:{line}: {match.group(0)!r}")
    assert not found, "relative wording:\n" + "\n".join(found)


@pytest.mark.parametrize("phrase", ["this session's Intel Xeon", "on the AMD machine", "the previous run",
                                    "in a later session", "on one core here", "the default now"])
def test_the_wording_check_catches_relative_phrases(phrase):
    assert RELATIVE_WORDING.search(f"trained {phrase} with mujoco 4.1.0")


# --- the same run in two folders ------------------------------------------------------------------

def test_results_readme_names_every_pair_of_folders_holding_the_same_run():
    """Two committed episode tables with identical rows are one trained policy made twice: the results index
    must say so, or a reader takes them for two replications."""
    import hashlib

    import pyarrow.parquet as pq

    columns = ["method", "seed", "episode", "success", "steps", "route"]
    by_rows: dict[str, list[str]] = {}
    for path in tracked("results/*_episodes-*.parquet"):
        table = pq.read_table(path, columns=[c for c in columns if c in pq.read_schema(path).names])
        digest = hashlib.sha256(repr(table.to_pydict()).encode()).hexdigest()
        by_rows.setdefault(digest, []).append(str(path.relative_to(ROOT / "results")))
    section = (ROOT / "results" / "README.md").read_text().split("## Same runs in two folders", 1)
    assert len(section) == 2, "results/README.md has no 'Same runs in two folders' section"
    named = section[1].split("\n## ", 1)[0]
    for paths in by_rows.values():
        if len(paths) > 1:
            for path in paths:
                assert f"`{path}`" in named, f"{path} holds the same rows as {paths}: name the pair"
