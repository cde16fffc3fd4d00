"""`slfm report`: every aggregate is computed here, from stored per-sample/per-episode tables.

One module per section (crossing, avoiding, mi, protocol, sources, pusht, control, videos), the shared
helpers in `common`, the reading of the tables in `loading`; `build_report` is the one entry.
"""

from __future__ import annotations

from pathlib import Path

from .avoiding import avoiding_section
from .avoiding import training_length_section as avoiding_training_length_section
from .common import GROUP, write_text
from .control import control_section
from .crossing import crossing_section
from .loading import collect
from .mi import mi_section, mi_table
from .protocol import intervention_section
from .provenance import provenance_section
from .pusht import pusht_intervention_section, pusht_section, training_length_section
from .scorecard import scorecard_section
from .sensitivity import sensitivity_section
from .sources import sources_section
from .videos import videos_section

__all__ = ["build_report", "collect"]


def build_report(dirs: list[Path], out: Path) -> str:
    tables = collect(dirs)
    sections = ["# slfm report"]
    derived: dict = {}  # tables computed here that later sections read too
    if "crossing_samples" in tables:
        sections.append(crossing_section(tables["crossing_samples"], tables.get("crossing_paths"), out))
    if "avoiding_episodes" in tables:
        sections.append(avoiding_section(tables["avoiding_episodes"], tables.get("avoiding_steps"), out))
        sections.append(avoiding_training_length_section(tables["avoiding_episodes"], out))
        derived["mi"] = mi_table(tables["avoiding_episodes"])
        sections.append(mi_section(derived["mi"], out))
    if "avoiding_interventions" in tables:
        sections.append(intervention_section(tables["avoiding_interventions"], out))
    if "avoiding_episodes" in tables:
        sections.append(sensitivity_section(tables["avoiding_episodes"], tables.get("avoiding_interventions"), out))
    if "avoiding_sources" in tables:
        sections.append(sources_section(tables["avoiding_sources"], tables.get("avoiding_interventions"), GROUP,
                                        "D3IL Avoiding", out))
    if "pusht_episodes" in tables:
        sections.append(pusht_section(tables["pusht_episodes"]))
        sections.append(training_length_section(tables["pusht_episodes"], out))
    if "pusht_interventions" in tables:
        sections.append(pusht_intervention_section(tables["pusht_interventions"], out))
    if "pusht_sources" in tables:
        sections.append(sources_section(tables["pusht_sources"], None, ["recipe"], "PushT"))
    if "avoiding_control" in tables:
        sections.append(control_section(tables["avoiding_control"], out))
    sections.append(scorecard_section({**tables, **derived}, out))
    sections.append(videos_section(dirs, out))
    sections.append(provenance_section(tables))
    text = "\n\n".join(s for s in sections if s).strip() + "\n"
    write_text(out / "report.md", text)
    return text
