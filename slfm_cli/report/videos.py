"""Videos beside the tables: each `videos/NAME.mp4` that `slfm render` wrote in a report's input
folders, linked with its poster frame (`videos/NAME.png`) and, where written, its GIF. A video whose record
(`videos/NAME.json`) names tables that are not the ones in the report's folders (redeployed since, or absent)
is not shown but counted; one rendered before records were written is shown as before."""

from __future__ import annotations

import json
import os
from pathlib import Path

KINDS = {"branches-": "branches of a matched state", "control-": "route control", "episode-": "free episode"}


def _kind(name: str) -> str:
    return next((kind for prefix, kind in KINDS.items() if name.startswith(prefix)), "sampling paths")


def _recorded(mp4: Path) -> dict | None:
    """The tables (name -> rows digest) a video's record names; None without a record, {} for a record that
    cannot be read (it vouches for nothing)."""
    from protocols.render import record_path

    path = record_path(mp4)
    if not path.exists() and not path.is_symlink():
        return None
    try:
        sources = json.loads(path.read_text())["rendered_from"]
    except (OSError, ValueError, KeyError, TypeError):
        return {}
    ok = isinstance(sources, dict) and sources and all(isinstance(v, str) for v in sources.values())
    return sources if ok else {}


def videos_section(dirs: list[Path], out: Path, tables: list[Path] = ()) -> str:
    """The videos of `dirs` rendered from `tables` (the tables the report read) or before records existed."""
    from slfm_cli.core.tables import TableError, table_digest

    current: dict[str, set[str]] | None = None  # table name -> digests, computed once a video has a record
    rows, stale, unusable = [], [], []
    for folder in dirs:
        for mp4 in sorted((Path(folder) / "videos").glob("*.mp4")):
            if not mp4.is_file():  # a dangling link, a link loop, a folder
                unusable.append(mp4.name)
                continue
            sources = _recorded(mp4)
            if sources is not None:
                if current is None:
                    current = {}
                    for path in tables:
                        try:
                            current.setdefault(path.name, set()).add(table_digest(path))
                        except TableError:
                            continue
                if not sources or any(d not in current.get(name, ()) for name, d in sources.items()):
                    stale.append(mp4.name)
                    continue
            poster, gif = mp4.with_suffix(".png"), mp4.with_suffix(".gif")
            link = lambda p: Path(os.path.relpath(p.resolve(), out.resolve())).as_posix()  # noqa: E731
            line = f"- **{mp4.stem}** ({_kind(mp4.name)}): [MP4]({link(mp4)})"
            if gif.is_file():
                line += f", [GIF]({link(gif)})"
            if poster.is_file():
                line += f"\n\n  ![{mp4.stem}]({link(poster)})"
            rows.append(line)
    notes = []
    if stale:
        notes.append(f"Not shown: {len(stale)} video(s) rendered from tables that are no longer the ones in these "
                     f"folders (rerun `slfm render`): {', '.join(f'`{n}`' for n in stale[:10])}"
                     + (", ..." if len(stale) > 10 else "") + ".")
    if unusable:
        notes.append(f"Not shown: {', '.join(f'`{n}`' for n in unusable[:10])} (not a regular file).")
    if not rows and not notes:
        return ""
    text = "## Videos"
    if rows:
        text += ("\n\nRendered by `slfm render` from the tables in this report's folders (free episodes replayed "
                 "from their stored commands, branches re-simulated on the table's streams and checked against its "
                 "rows); each poster is the video's last frame.\n\n" + "\n".join(rows))
    return text + "".join(f"\n\n{note}" for note in notes)
