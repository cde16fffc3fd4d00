"""`slfm report`: every aggregate is computed here, from stored per-sample/per-episode tables.

One module per section (crossing, avoiding, mi, protocol, sources, pusht, control, videos, and `generic` for a
task without sections of its own), the shared helpers in `common`, the reading of the tables in `loading`;
`build_report` is the one entry, and each task chooses its sections (`Task.report`).
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pandas as pd

from protocols.rollout import FAR_STD

from ..core.tables import write_text
from .control import control_section
from .loading import collect, collect_inputs
from .provenance import provenance_section
from .scorecard import scorecard_section
from .videos import videos_section

__all__ = ["build_report", "collect"]


def _crossing(tables: dict, out: Path) -> tuple[list[str], dict]:
    from .crossing import crossing_section

    if "crossing_samples" not in tables:
        return [], {}
    return [crossing_section(tables["crossing_samples"], tables.get("crossing_paths"), out)], {}


def _avoiding(tables: dict, out: Path) -> tuple[list[str], dict]:
    """The paper's Avoiding results, the handle/route mutual information, the same-prefix protocol, the
    sensitivity sweeps and the source separation."""
    from .avoiding import avoiding_section, training_length_section
    from .common import GROUP
    from .mi import mi_section, mi_table
    from .protocol import intervention_section
    from .sensitivity import sensitivity_section
    from .sources import sources_section

    episodes, pairs = tables.get("avoiding_episodes"), tables.get("avoiding_interventions")
    sections, derived = [], {}
    if episodes is not None:
        sections += [avoiding_section(episodes, tables.get("avoiding_steps"), out),
                     training_length_section(episodes, out)]
        derived["mi"] = mi_table(episodes)
        sections.append(mi_section(derived["mi"], out))
    if pairs is not None:
        sections.append(intervention_section(pairs, out))
    if episodes is not None:
        sections.append(sensitivity_section(episodes, pairs, out))
    if "avoiding_sources" in tables:
        sections.append(sources_section(tables["avoiding_sources"], pairs, GROUP, "D3IL Avoiding", out))
    return sections, derived


def _pusht(tables: dict, out: Path) -> tuple[list[str], dict]:
    """The paper's PushT column, training length, the contact-strategy protocol and the source separation."""
    from .pusht import pusht_intervention_section, pusht_section, training_length_section
    from .sources import sources_section

    sections = []
    if "pusht_episodes" in tables:
        sections += [pusht_section(tables["pusht_episodes"]), training_length_section(tables["pusht_episodes"], out)]
    if "pusht_interventions" in tables:
        sections.append(pusht_intervention_section(tables["pusht_interventions"], out))
    if "pusht_sources" in tables:
        sections.append(sources_section(tables["pusht_sources"], None, ["recipe"], "PushT"))
    return sections, {}


def _kitchen(tables: dict, out: Path) -> tuple[list[str], dict]:
    """The generic sections, the paper's 500-step completion summary and its handle/subtask heat map (figure B)."""
    from tasks.kitchen_report import handle_subtask_correlation, handle_subtask_figure, kitchen_summary
    from tasks.registry import get_task

    from .generic import task_sections

    sections, derived = task_sections(get_task("kitchen"), tables, out)
    episodes = tables.get("kitchen_episodes")
    if episodes is None:
        return sections, derived
    lines = ["## D4RL Kitchen: completion (500-step rollouts)", "",
             "Per method, recipe and training seed: completed subtasks out of 7 (mean, and its s.d. over the "
             "paper's seed offsets of eight environments each), the 4-target score (microwave, kettle, bottom "
             "burner, light switch) and success (all four).", "",
             "| Method | Recipe | Seed | Episodes | Seed offsets | Completed (of 7) | 4-target score | Success |",
             "|---|---|---|---|---|---|---|---|"]
    for recipe, g in episodes.groupby("recipe", sort=True):
        for r in kitchen_summary(g).itertuples():
            spread = "" if pd.isna(r.completed_sd) else f" ± {r.completed_sd:.2f}"
            lines.append(f"| {r.method} | `{recipe}` | {r.seed} | {r.episodes} | {r.seed_offsets} | "
                         f"{r.completed:.2f}{spread} | {r.four_target:.2f} | {r.success:.3f} |")
    lines.append("")
    for (recipe, method), g in episodes.groupby(["recipe", "method"], sort=True):
        execute = int(g.execute_steps.iloc[0])
        n_handles = int(max((max(h) for h in g.handles if len(h)), default=0)) + 1
        if n_handles < 2:
            continue
        name = re.sub(r"[^A-Za-z0-9.]+", "_", f"kitchen_handles_{method}_{recipe}") + ".png"
        handle_subtask_figure(handle_subtask_correlation(g, execute, n_handles), out / name,
                              f"{method}, {recipe}")
        lines += [f"`{name}`: the correlation of drawing each handle with working toward each subtask (the "
                  f"paper's Kitchen figure B), {method}, `{recipe}`.", "", f"![{name}]({name})", ""]
    return [*sections, "\n".join(lines)], derived


# The paper's sections of its tasks; every other task reports through Task.report or the generic sections.
PAPER_SECTIONS = {"crossing": _crossing, "avoiding": _avoiding, "pusht": _pusht, "kitchen": _kitchen}


def task_report(task, tables: dict, out: Path) -> tuple[list[str], dict]:
    from .generic import task_sections

    own = task.report(tables, out)
    if own is not None:
        return own
    if task.name in PAPER_SECTIONS:
        return PAPER_SECTIONS[task.name](tables, out)
    return task_sections(task, tables, out)


MAX_NAMED = 20  # files a line names before it counts the rest


def _shown(path: Path, out: Path) -> str:
    shown = Path(os.path.relpath(path.absolute(), out.resolve())).as_posix()
    return f"`{shown}/`" if path.is_dir() else f"`{shown}`"


def unread_line(unread: list, out: Path) -> str:
    """The Parquet files under the report's folders that it did not read (subfolders named as folders)."""
    if not unread:
        return ""
    named = "; ".join(f"{_shown(path, out)} ({why})" for path, why in unread[:MAX_NAMED])
    more = f"; and {len(unread) - MAX_NAMED} more" if len(unread) > MAX_NAMED else ""
    return f"**Not read:** {named}{more}."


def flagged_line(flagged: list, out: Path) -> str:
    """The tables holding episodes whose numbers the report should not be trusted on unseen."""
    if not flagged:
        return ""
    named = "; ".join(f"{_shown(path, out)} ({far} with far actions, {unstable} unstable)"
                      for path, far, unstable in flagged)
    return (f"**Episodes to check:** {named}. Far actions: policy calls with an action more than "
            f"{FAR_STD:g} training standard deviations from the training mean; unstable: the simulator found a "
            "step unstable, and the episode counts as a failure (docs/guarantees.md).")


def build_report(dirs: list[Path], out: Path) -> str:
    """Every task's own sections (Task.report, in the registry's order), route control of every task, the
    scorecard, the videos and the provenance of pooled rows; written to out/report.md."""
    from tasks.registry import get_task, task_names

    inputs = collect_inputs(dirs)
    tables = inputs.tables
    present = [name for name in task_names() if any(kind.rpartition("_")[0] == name for kind in tables)]
    sections = ["# slfm report", flagged_line(inputs.flagged, out), unread_line(inputs.unread, out)]
    derived: dict = {}  # tables computed by a task's sections that the scorecard reads too
    for name in present:
        own, found = task_report(get_task(name), tables, out)
        sections += own
        derived.update(found)
    for name in present:
        if f"{name}_control" in tables:
            sections.append(control_section(tables[f"{name}_control"], out, get_task(name)))
    sections.append(scorecard_section({**tables, **derived}, out))
    sections.append(videos_section(dirs, out, inputs.paths))
    sections.append(provenance_section(tables))
    text = "\n\n".join(s for s in sections if s).strip() + "\n"
    write_text(out / "report.md", text)
    return text
