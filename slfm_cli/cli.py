"""The `slfm` command. Heavy imports (torch, mujoco) happen inside the commands."""

from __future__ import annotations

import errno
import operator
import os
import posixpath
import sys
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperCommand


def _fail(message: str) -> None:
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=1)


MAX_NAME_BYTES = 255  # a longer path component is ENAMETOOLONG on every Linux file system
MAX_PATH_BYTES = 4095  # PATH_MAX less the terminating NUL
# What torch's and safetensors' writers say when a write finds the device full (their errors carry no
# errno): torch's stream writer reports the short write as "unexpected pos" or "file write failed"
DISK_FULL_TEXTS = ("No space left on device", "StorageFull", "file write failed", "unexpected pos")


def _shown(path) -> str:
    """A path as an error line can print it: undecodable bytes as \\x escapes, long components shortened."""
    parts = os.fsencode(path).decode("utf-8", "backslashreplace").split("/")
    return "/".join(part if len(part) <= 64 else f"{part[:30]}...({len(part)} characters)" for part in parts)


def _path_problem(path) -> str | None:
    """Why `path` cannot be used as a file name here (tables and reports record paths as UTF-8 text), or None."""
    raw = os.fsencode(path)
    try:
        os.fspath(path).encode("utf-8")
    except UnicodeEncodeError:
        return "is not valid UTF-8"
    if b"\0" in raw:
        return "contains a NUL byte"
    longest = max(len(part) for part in raw.split(b"/"))
    if longest > MAX_NAME_BYTES:
        return f"has a component of {longest} bytes (at most {MAX_NAME_BYTES})"
    if len(raw) > MAX_PATH_BYTES:
        return f"is {len(raw)} bytes long (at most {MAX_PATH_BYTES})"
    return None


def _size(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024


def _is_disk_full(exc: BaseException) -> bool:
    while exc is not None:
        if isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT):
            return True
        if any(text in str(exc) for text in DISK_FULL_TEXTS):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def _disk_full_message(exc: BaseException, params: dict) -> str:
    """One line naming the folder a write filled (the error's file, else the command's output folder),
    its free space and, where a checkpoint is there already, the space the next one needs."""
    import shutil

    from slfm_cli.core import checkpoint

    file = next((e.filename for e in (exc, exc.__cause__, exc.__context__)
                 if isinstance(e, OSError) and e.filename), None)
    given = next((params[name] for name in ("out", "results", "runs") if params.get(name)), None)
    if given is None and params.get("table"):  # render: the videos go beside the table
        given = Path(params["table"]).parent / "videos"
    folder = Path(os.fsdecode(file)).parent if file else Path(given) if given else (params.get("dirs") or [Path()])[0]
    try:
        free = f"{_size(shutil.disk_usage(folder).free)} free"
    except OSError:
        free = "free space unknown"
    held = sum((folder / name).stat().st_size for name in (checkpoint.MODEL_FILE, checkpoint.TRAIN_STATE_FILE,
                                                            checkpoint.LOG_FILE) if (folder / name).is_file())
    need = f"; a checkpoint takes about {_size(held)}" if held else ""
    return f"no space left on the device of {_shown(folder)} ({free}{need}): free space there or write elsewhere"


def _option_name(param) -> str:
    return next((opt for opt in param.opts if opt.startswith("--")), param.name.upper())


class _Command(TyperCommand):
    """What every command shares: its path options checked before it runs, and a full disk met while it
    writes turned into one error line (the writers leave no half-written file: temporary siblings)."""

    def invoke(self, ctx):
        for param in self.params:
            value = ctx.params.get(param.name)
            for path in value if isinstance(value, list | tuple) else [value]:
                problem = _path_problem(path) if isinstance(path, Path) else None
                if problem:
                    _fail(f"{_option_name(param)} {_shown(path)} {problem}")
        try:
            return super().invoke(ctx)
        except typer.Exit:
            raise  # reported already, in its one line
        except Exception as exc:
            if not _is_disk_full(exc):
                raise
            _fail(_disk_full_message(exc, ctx.params))


class _App(typer.Typer):
    def command(self, *args, **kwargs):
        kwargs.setdefault("cls", _Command)
        return super().command(*args, **kwargs)


app = _App(add_completion=False, no_args_is_help=True,
           help="Evaluation harness for source-intervenable flow-matching policies (SL-FM).")


MAX_EPISODES = 100_000  # deploy --episodes: all rollouts run as one batch
MAX_SAMPLES = 100_000  # deploy --samples (crossing), per handle and state


def _path_text(value):
    """Typer parser of output-folder options: the text as given, so `--out ""` is told apart from `.`."""
    return value


def _is_dir(entry: os.DirEntry) -> bool:
    try:
        return entry.is_dir()
    except OSError:  # a symlink loop: not a folder in the way (the command that reads it names it)
        return False


def _output_dir(value, option: str, written: tuple[str, ...] = ("*.parquet",)) -> Path:
    """The output folder named by `option`, checked before any work: a usable name (UTF-8, components
    of at most 255 bytes), created when missing, tested for writability (a temporary file is made and
    removed in it), and holding no folder where a file the command writes (the `written` patterns) goes.
    Each refusal is one error line naming the folder."""
    import fnmatch
    import tempfile

    if value is None or str(value) == "":
        _fail(f"{option} needs a folder, got an empty path")
    problem = _path_problem(value)
    if problem:
        _fail(f"{option} {_shown(value)} {problem}")
    path = Path(value)
    if path.exists() and not path.is_dir():
        _fail(f"{option} {_shown(path)} is not a folder (a file is in the way)")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        _fail(f"{option} {_shown(path)}: cannot create the folder ({exc.strerror or type(exc).__name__})")
    try:
        fd, probe = tempfile.mkstemp(prefix=".slfm-write-check-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        _fail(f"{option} {_shown(path)} is not writable ({exc.strerror or type(exc).__name__})")
    with os.scandir(path) as entries:
        blocked = sorted(e.name for e in entries if any(fnmatch.fnmatch(e.name, p) for p in written) and _is_dir(e))
    if blocked:
        _fail(f"{option} {_shown(path)} holds a folder named {_shown(blocked[0])} where a result file of that "
              "name is written; move it away")
    return path


OutOpt = {"parser": _path_text}


def _known_errors() -> tuple[type[Exception], ...]:
    from slfm_cli.core.checkpoint import CheckpointError
    from slfm_cli.core.config import ConfigError
    from slfm_cli.core.data import DataError
    from slfm_cli.core.tables import TableError
    from slfm_cli.core.train import TrainingError

    errors = [ConfigError, CheckpointError, DataError, TableError, TrainingError]
    try:
        from slfm_cli.core.safe_pickle import UnsafePickleError

        errors.append(UnsafePickleError)
    except ImportError:
        pass
    return tuple(errors)


BackendOpt = Annotated[str | None, typer.Option(
    help="avoiding: simulator backend d3il | pointmass (default: the checkpoint's).")]
L3RadiusOpt = Annotated[float | None, typer.Option(
    help="avoiding: level-3 obstacle radius 0.025 (released D3IL) | 0.03 (default: the checkpoint's).")]
AllowChangeOpt = Annotated[bool, typer.Option(
    help="avoiding: allow evaluating on another backend than the checkpoint was trained on.")]
DataOpt = Annotated[Path | None, typer.Option(help="Data root (holds d3il/); default $SLFM_DATA.")]
VideoOpt = Annotated[int, typer.Option(
    help="Also render the first N episodes (deploy; crossing: its paths) or matched states (intervene) as videos "
         "in OUT/videos/.")]
MAX_VIDEOS = 64


def _check_video(video: int) -> None:
    if not 0 <= video <= MAX_VIDEOS:
        _fail(f"--video must lie in [0, {MAX_VIDEOS}], got {video}")


def _video_after_run(table: Path, checkpoint: Path | None, n: int, data, progress: bool,
                     targets: str = "all") -> None:
    """`slfm render` of the first n episodes / states of a table just written (default video options)."""
    from protocols.render import ReproductionError, VideoOptions
    from slfm_cli.core.tables import read_table, table_kind
    from tasks.scenes import RenderError

    ids = f"0-{n - 1}"
    if (table_kind(table) or "").endswith("_interventions"):  # the first n states of the first rule
        df, _ = read_table(table)
        if df.empty:
            typer.echo("no matched states: no video rendered", err=True)
            return
        first_rule = df.decision_rule.iloc[0]
        ids = ",".join(str(i) for i in sorted(set(df.state_id[df.decision_rule == first_rule]))[:n])
    try:
        written = _render_table(table, checkpoint, ids, ids, None, None, VideoOptions(), data, progress, targets,
                                option="the tables are written, the video is not: its folder")
    except (RenderError, ReproductionError, *_known_errors()) as exc:
        _fail(f"the tables are written; rendering their videos failed: {exc}")
    for files in written:
        typer.echo(f"wrote {files['mp4']}")


@app.command()
def train(
    task: Annotated[str | None, typer.Option(help="Task name: crossing | avoiding (default crossing).")] = None,
    method: Annotated[str | None, typer.Option(
        help="A registered method (default slfm): the built-ins slfm | slfm-nolift | fm | cpd | mm-fm | "
             "modal-coupling | z-field | dp | dp-ddpm | dp-unet | dp-unet-ddpm and every installed plugin's; "
             "`slfm methods` lists them."
    )] = None,
    seed: Annotated[int | None, typer.Option(
        help="Training seed (weights, batches, noise), 0 to 2**63-1 (default 0).")] = None,
    out: Annotated[Path, typer.Option(help="Run folder for checkpoints and logs.", **OutOpt)] = Path("runs/run"),
    config: Annotated[Path | None, typer.Option(
        help="TOML file with config overrides; --task/--method/--seed, when given, beat its task/method/seed.")
                      ] = None,
    preset: Annotated[str | None, typer.Option(help="paper | cpu.")] = None,
    device: Annotated[str | None, typer.Option(help="cpu | cuda.")] = None,
    epochs: Annotated[int | None, typer.Option(help="Override train.epochs.")] = None,
    data: Annotated[Path | None, typer.Option(help="Data root (holds d3il/); default $SLFM_DATA.")] = None,
    set_: Annotated[list[str], typer.Option("--set", help="Extra override, e.g. model.width=128.")] = [],
    resume: Annotated[bool, typer.Option(help="Continue an interrupted run in --out.")] = False,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
) -> None:
    """Train a policy on a task and write its checkpoint to --out."""
    try:
        from slfm_cli.core import config as config_mod
        from slfm_cli.core.methods import checked_method
        from slfm_cli.core.train import train as run_train
        from tasks.registry import get_task

        toml = config_mod.load_toml(config) if config else None
        # explicit options are the top layer (above the TOML); the task object that supplies the
        # defaults and the data is the one the final config names
        given = {k: v for k, v in (("task", task), ("method", method), ("seed", seed)) if v is not None}
        task_name = given.get("task", (toml or {}).get("task", "crossing"))
        if not isinstance(task_name, str):
            raise config_mod.ConfigError(f"config key 'task' must be of type str, got {task_name!r}")
        t = get_task(task_name)
        overrides = config_mod.parse_sets(set_)
        if device is not None:
            overrides.setdefault("train", {})["device"] = device
        if epochs is not None:
            overrides.setdefault("train", {})["epochs"] = epochs
        overrides.update(given)
        cfg = t.resolve(config_mod.build(task_name, "slfm", 0, t.defaults(), preset, toml, overrides), data)
        if cfg.task != t.name:
            raise config_mod.ConfigError(f"the config names task '{cfg.task}' but trains '{t.name}'")
        method_cls = checked_method(cfg.method)
        method_cls.check_config(cfg)
        config_mod.check_training_memory(cfg, method_cls.weight_lower_bound(cfg))
        out = _output_dir(out, "--out")
        model_file = out / "model.safetensors"
        if model_file.exists() and not resume:
            _fail(f"{out} already holds a checkpoint; pass --resume to continue it or choose another --out")
        dataset = t.dataset(cfg, data)
        result = run_train(cfg, dataset, out, resume=resume, progress=progress)
    except _known_errors() as exc:
        _fail(str(exc))
    if result.trained == 0:
        typer.echo(f"nothing trained: {out / 'model.safetensors'} already holds all {result.epochs} epochs of "
                   f"{cfg.method} on {cfg.task} (seed {cfg.seed})")
        return
    typer.echo(f"trained {cfg.method} on {cfg.task} (seed {cfg.seed}) for {result.trained} epochs (now at "
               f"{result.epochs}) in {result.seconds:.1f} s -> {out / 'model.safetensors'}")


@app.command()
def deploy(
    checkpoint: Annotated[Path, typer.Option(help="Checkpoint file or run folder.")],
    out: Annotated[Path, typer.Option(help="Folder for the result tables.", **OutOpt)],
    samples: Annotated[int, typer.Option(help=f"crossing: samples per handle and state (1 to {MAX_SAMPLES}).")
                       ] = 2000,
    paths: Annotated[int, typer.Option(help="crossing: integration paths kept per handle (>= 0).")] = 48,
    episodes: Annotated[int | None, typer.Option(
        help=f"avoiding / pusht: rollouts (1 to {MAX_EPISODES}; default 480 / 50).")] = None,
    first_seed: Annotated[int | None, typer.Option(
        help="pusht: reset seed of test episode 0 (default 100000: Diffusion Policy's test seeds).")] = None,
    seed: Annotated[int | None, typer.Option(help="Evaluation seed; default the training seed.")] = None,
    task: Annotated[str | None, typer.Option(help="Refuse a checkpoint of another task.")] = None,
    trajectories: Annotated[bool, typer.Option(help="avoiding: also write per-step positions.")] = True,
    backend: BackendOpt = None,
    l3_radius: L3RadiusOpt = None,
    allow_backend_change: AllowChangeOpt = False,
    data: DataOpt = None,
    video: VideoOpt = 0,
    steps: Annotated[int | None, typer.Option(
        help="Sampler steps (Euler / denoising) to deploy with instead of the trained model.n_steps; tags the "
             "tables -stepsN.")] = None,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
) -> None:
    """Free deployment of a trained policy; writes per-sample / per-episode Parquet tables."""
    _check_video(video)
    if video and not trajectories:
        _fail("--video renders the per-step table: it needs --trajectories")
    try:
        from slfm_cli.core import checkpoint as ck_mod
        from slfm_cli.core.config import ConfigError, check_seed
        from slfm_cli.core.tables import commit_tables

        if not 1 <= samples <= MAX_SAMPLES:
            raise ConfigError(f"--samples must lie in [1, {MAX_SAMPLES}], got {samples}")
        if paths < 0:
            raise ConfigError(f"--paths must be >= 0, got {paths}")
        if episodes is not None and not 1 <= episodes <= MAX_EPISODES:
            raise ConfigError(f"--episodes must lie in [1, {MAX_EPISODES}], got {episodes}")
        if seed is not None:
            check_seed(seed, "--seed")
        if first_seed is not None:
            check_seed(first_seed, "--first-seed")
        from tasks.registry import load_checkpoint

        ck = load_checkpoint(checkpoint, expect_task=task)
        trained_steps = ck.cfg.model.n_steps
        if steps is not None:
            ck = ck_mod.with_sampler_steps(ck, steps)
        cfg = ck.cfg
        eval_seed = cfg.seed if seed is None else seed
        tag = f"{cfg.method}-s{cfg.seed}" + ("" if eval_seed == cfg.seed else f"-e{eval_seed}")
        tag += "" if cfg.model.n_steps == trained_steps else f"-steps{cfg.model.n_steps}"
        # the tables of one deployment share its id (the run's config and this instant, hashed: no random
        # draw) and are committed as one unit (see commit_tables)
        extra = {"checkpoint": str(checkpoint), "eval_seed": eval_seed, "deployment": ck_mod.new_run_id(cfg),
                 **ck_mod.training_provenance(ck)}
        from tasks.registry import get_task

        t = get_task(cfg.task)
        if not t.simulated:
            given = _evaluation_options(backend, l3_radius, allow_backend_change, first_seed)
            if given:
                raise ConfigError(f"{', '.join(given)}: task '{t.name}' has no simulator to evaluate on")
            out = _output_dir(out, "--out")
            tables = t.sample(ck, eval_seed, samples, min(paths, samples))
            commit_tables(out, f"deploy-{t.name}-{tag}", [
                (df, f"{t.name}_{part}-{tag}.parquet", f"{t.name}_{part}", cfg.to_dict(), extra)
                for part, df in tables.items()])
            first_part = next(iter(tables))
            typer.echo(f"wrote {len(tables[first_part])} {first_part} to {out}")
            if video:  # a sampling task has one clip: its integration paths
                _video_after_run(out / f"{t.name}_{first_part}-{tag}.parquet", None, 1, data, progress)
            return
        from protocols.deploy import deploy as run_deploy

        n = t.default_episodes if episodes is None else episodes
        options = {"backend": backend, "l3_radius": l3_radius, "allow_backend_change": allow_backend_change,
                   "first_seed": first_seed}
        with t.evaluation(cfg, options, data) as evaluation:
            tag += evaluation.tag
            out = _output_dir(out, "--out")
            episodes_df, steps_df, timing = run_deploy(ck, t, evaluation, eval_seed, n, progress=progress,
                                                       keep_trajectories=trajectories)
        extra.update(timing=timing, **evaluation.meta)
        _commit_deployment(out, f"deploy-{t.name}-{tag}", cfg.to_dict(), extra,
                           (episodes_df, f"{t.name}_episodes-{tag}.parquet", f"{t.name}_episodes"),
                           (steps_df, f"{t.name}_steps-{tag}.parquet", f"{t.name}_steps"))
        metrics = "".join(f", mean {m.replace('_', ' ')} {episodes_df[m].mean():.3f}" for m in t.metrics
                          if m in episodes_df and episodes_df[m].dtype.kind == "f")
        typer.echo(f"{n} episodes: success {episodes_df.success.mean():.3f}{metrics}; {timing['total_s']:.1f} s "
                   f"-> {out}")
        if video:
            _video_after_run(out / f"{t.name}_episodes-{tag}.parquet", None, min(video, n), data, progress)
    except _known_errors() as exc:
        _fail(str(exc))


def _evaluation_options(backend, l3_radius, allow_backend_change, first_seed) -> list[str]:
    """The evaluation options given (their CLI names)."""
    return [name for name, value in (("--backend", backend), ("--l3-radius", l3_radius),
                                     ("--allow-backend-change", allow_backend_change), ("--first-seed", first_seed))
            if value not in (None, False)]


def _commit_deployment(out: Path, unit: str, config: dict, extra: dict, episodes, steps) -> None:
    """Commit a deployment's episodes table and its per-step table (None: --no-trajectories, which
    removes an older deployment's per-step table of this tag in the same unit) together."""
    from slfm_cli.core.tables import commit_tables

    (episodes_df, episodes_name, episodes_kind), (steps_df, steps_name, steps_kind) = episodes, steps
    tables = [(episodes_df, episodes_name, episodes_kind, config, extra)]
    if steps_df is not None:
        tables.append((steps_df, steps_name, steps_kind, config, extra))
    try:
        dropped = commit_tables(out, unit, tables, drop=() if steps_df is not None else (steps_name,))
    except OSError as exc:
        _fail(f"cannot write the tables of this deployment to {out} ({exc.strerror or type(exc).__name__}); "
              f"an older deployment's tables of this tag are kept as they were")
    for name in dropped:
        typer.echo(f"removed {name}: it held an older deployment's rollouts")


@app.command()
def intervene(
    checkpoint: Annotated[Path, typer.Option(help="Checkpoint file or run folder of a simulated task.")],
    out: Annotated[Path, typer.Option(help="Folder for the per-pair table.", **OutOpt)],
    pairs: Annotated[str, typer.Option(help="'all' (every unordered pair) or a list like 0-1,2-3.")] = "all",
    window: Annotated[int, typer.Option(help="Policy calls the intervention lasts.")] = 5,
    states: Annotated[int | None, typer.Option(
        help="Matched decision states per rule (default: the task's, avoiding 64, pusht 50).")] = None,
    entropy_threshold: Annotated[float | None, typer.Option(
        help="Decision call: entropy of pi(.|s) at least this fraction of ln K (default: the task's rule family's; "
             "avoiding band 0.5, depth 0).")] = None,
    candidates: Annotated[int, typer.Option(
        help="Free episodes searched for states (0 = the task's multiple of --states: avoiding 4, pusht 2).")] = 0,
    chunk: Annotated[int | None, typer.Option(
        help="Matched states per resumable part (default: the task's, avoiding 40, pusht 10).")] = None,
    seed: Annotated[int | None, typer.Option(help="Evaluation seed; default the training seed.")] = None,
    decision: Annotated[str | None, typer.Option(
        help="avoiding: band (first call in the pre-obstacle band; default) | depth (first call past each --depths "
             "y).")] = None,
    depths: Annotated[str | None, typer.Option(help="avoiding, --decision depth: increasing y values, e.g. "
                                                    "-0.25,-0.05,0.2.")] = None,
    min_prefix_calls: Annotated[int, typer.Option(help="Decision call index at least this (any rule).")] = 0,
    task: Annotated[str | None, typer.Option(help="Refuse a checkpoint of another task.")] = None,
    near: Annotated[float | None, typer.Option(
        help="pusht: decision call = first call with the agent this close (px) to the T, before any contact "
             "(default 60).")] = None,
    first_seed: Annotated[int | None, typer.Option(help="pusht: reset seed of candidate episode 0 (default 100000).")
                          ] = None,
    backend: BackendOpt = None,
    l3_radius: L3RadiusOpt = None,
    allow_backend_change: AllowChangeOpt = False,
    data: DataOpt = None,
    video: VideoOpt = 0,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
) -> None:
    """Same-prefix counterfactual protocol: branch matched states by handle (or noise) for --window calls."""
    _check_video(video)
    try:
        from protocols.intervene import InterveneConfig, parse_pairs
        from protocols.intervene import intervene as run_intervene
        from slfm_cli.core import checkpoint as ck_mod
        from slfm_cli.core.config import ConfigError, check_seed
        from tasks.registry import get_task, load_checkpoint

        ck = load_checkpoint(checkpoint, expect_task=task)
        t = get_task(ck.cfg.task)
        if not t.simulated:
            raise ck_mod.CheckpointError(f"checkpoint {ck_mod.model_path(checkpoint)} was trained on task "
                                         f"'{t.name}', which has no simulator to branch in")
        protocol = t.protocol({"decision": decision, "depths": depths, "near": near})
        states = protocol.n_states if states is None else states
        chunk = protocol.chunk if chunk is None else chunk
        if not (1 <= states <= 100_000 and 1 <= chunk and candidates >= 0):
            raise ConfigError("--states (<= 100000) and --chunk must be >= 1, --candidates >= 0")
        searched = candidates or protocol.candidates_per_state * states
        if searched > MAX_CANDIDATES:
            raise ConfigError(f"--candidates: {searched} free episodes searched for matched states"
                              f"{'' if candidates else f' ({protocol.candidates_per_state} per --states)'} is over "
                              f"the limit of {MAX_CANDIDATES} (they run as one batch, as deploy --episodes); search "
                              "fewer and run the rest as another intervention with another --seed")
        if entropy_threshold is not None and not 0.0 <= entropy_threshold <= 1.0:
            raise ConfigError("--entropy-threshold must lie in [0, 1]")
        if seed is not None:
            check_seed(seed, "--seed")
        if first_seed is not None:
            check_seed(first_seed, "--first-seed")
        eval_seed = ck.cfg.seed if seed is None else seed
        options = {"backend": backend, "l3_radius": l3_radius, "allow_backend_change": allow_backend_change,
                   "first_seed": first_seed}
        with t.evaluation(ck.cfg, options, data) as evaluation:
            if not 1 <= window <= evaluation.horizon:
                raise ConfigError(f"--window must lie in [1, {evaluation.horizon}] (policy calls)")
            if not 0 <= min_prefix_calls < evaluation.horizon:
                raise ConfigError(f"--min-prefix-calls must lie in [0, {evaluation.horizon})")
            cfg = InterveneConfig(pairs=parse_pairs(pairs, ck.cfg.model.n_handles), window=window, n_states=states,
                                  entropy_threshold=protocol.entropy_threshold if entropy_threshold is None
                                  else entropy_threshold, candidates=candidates, chunk=chunk, seed=eval_seed,
                                  min_prefix_calls=min_prefix_calls,
                                  task_options={**protocol.options, **({"first_seed": evaluation.meta["first_seed"]}
                                                                       if "first_seed" in evaluation.meta else {})})
            tag = f"{ck.cfg.method}-s{ck.cfg.seed}" + ("" if eval_seed == ck.cfg.seed else f"-e{eval_seed}")
            tag += protocol.tag + evaluation.tag  # one table per decision rule family and evaluation setting
            out = _output_dir(out, "--out")
            target, timing = run_intervene(ck, t, cfg, protocol, evaluation, out, tag, progress=progress)
    except _known_errors() as exc:
        _fail(str(exc))
    for label in timing.get("rules_without_states", []):
        typer.echo(f"warning: no free episode has a decision call under rule '{label}': it has 0 rows", err=True)
    typer.echo(f"wrote {target} ({timing['total_s']:.1f} s)")
    if video:
        _video_after_run(Path(target), checkpoint, min(video, states), data, progress)


@app.command()
def sources(
    checkpoint: Annotated[Path, typer.Option(help="Checkpoint file or run folder (a method with handles).")],
    out: Annotated[Path, typer.Option(help="Folder for the per-state table.", **OutOpt)],
    states: Annotated[int, typer.Option(help="Training states, spread evenly over the dataset (1 to 100000).")
                      ] = 512,
    task: Annotated[str | None, typer.Option(help="Refuse a checkpoint of another task.")] = None,
    data: DataOpt = None,
) -> None:
    """Source separation: how far forcing another handle moves the source point, against a noise redraw."""
    try:
        from protocols.sources import require_handles, source_pairs, state_rows
        from slfm_cli.core.config import ConfigError
        from slfm_cli.core.tables import write_table
        from tasks.registry import get_task

        if not 1 <= states <= 100_000:
            raise ConfigError(f"--states must lie in [1, 100000], got {states}")
        from tasks.registry import load_checkpoint

        ck = load_checkpoint(checkpoint, expect_task=task)
        require_handles(ck)  # before the dataset is read
        dataset = get_task(ck.cfg.task).dataset(ck.cfg, data)
        table = source_pairs(ck, dataset.obs, state_rows(len(dataset), states))
        for name, value in get_task(ck.cfg.task).trained_setting(ck.cfg).items():  # labels its report rows
            table[name] = value
        target = _output_dir(out, "--out") / f"{ck.cfg.task}_sources-{ck.cfg.method}-s{ck.cfg.seed}.parquet"
        from slfm_cli.core.checkpoint import training_provenance

        write_table(table, target, f"{ck.cfg.task}_sources", ck.cfg.to_dict(),
                    {"checkpoint": str(checkpoint), **training_provenance(ck)})
    except _known_errors() as exc:
        _fail(str(exc))
    ratio = (table.handle_shift_rms / table.noise_shift_rms).mean()
    typer.echo(f"{table.state.nunique()} states x {len(table) // table.state.nunique()} pairs: handle shift / noise "
               f"shift {ratio:.3f} -> {target}")


@app.command()
def replay(
    out: Annotated[Path, typer.Option(help="Folder for the replay tables.", **OutOpt)],
    task: Annotated[str, typer.Option(help="Task whose simulator replays (avoiding).")] = "avoiding",
    setpoints: Annotated[Path | None, typer.Option(
        help="avoiding: Parquet of absolute commanded positions: columns episode, step, des_x, des_y.")] = None,
    demos: Annotated[bool, typer.Option(help="Replay the recorded commands of the data root's demonstrations.")
                     ] = False,
    backend: Annotated[str | None, typer.Option(
        help="avoiding: d3il | pointmass | auto (default; d3il when its model files are found).")] = None,
    l3_radius: Annotated[float | None, typer.Option(
        help="avoiding: level-3 obstacle radius 0.025 (released, default) | 0.03.")] = None,
    data: DataOpt = None,
) -> None:
    """Run recorded command sequences open-loop from reset through a task's simulator (one batch)."""
    try:
        from slfm_cli.core.config import ConfigError
        from slfm_cli.core.tables import write_table
        from tasks.registry import get_task

        if (setpoints is None) == (not demos):
            raise ConfigError("give exactly one of --setpoints FILE.parquet and --demos")
        run = get_task(task).replay(setpoints, {"backend": backend, "l3_radius": l3_radius}, data)
        out = _output_dir(out, "--out")
        result = run()
        write_table(result.steps, out / f"replay_steps-{result.tag}.parquet", "replay_steps", None, result.meta)
        write_table(result.episodes, out / f"replay_episodes-{result.tag}.parquet", "replay_episodes", None,
                    result.meta)
    except _known_errors() as exc:
        _fail(str(exc))
    typer.echo(f"{result.summary} -> {out}")


@app.command()
def control(
    checkpoint: Annotated[Path, typer.Option(help="Run folder or model.safetensors of a simulated task (frozen "
                                                  "policy).")],
    out: Annotated[Path, typer.Option(help="Folder for TASK_control-METHOD-sSEED.parquet.", **OutOpt)],
    targets: Annotated[str, typer.Option(
        help="'all' (the task's outcome labels: Avoiding's 24 routes) or a list like 012,101.")] = "all",
    every: Annotated[int, typer.Option(help="Policy calls per handle slot.")] = 5,
    slots: Annotated[int, typer.Option(help="Handle slots from the start (free sampling after them).")] = 4,
    search: Annotated[str | None, typer.Option(
        help="exhaustive | cem | ppo (default exhaustive; methods without handles take none: free baseline "
             "only; ppo: a closed-loop selector warm-started from --warm-start's elites, needs slfm[rl]).")
                      ] = None,
    warm_start: Annotated[str, typer.Option(help="ppo: the open-loop search whose elites start it.")
                          ] = "exhaustive",
    ppo_steps: Annotated[int, typer.Option(help="ppo: selector decisions to train on.")] = 20_000,
    ppo_envs: Annotated[int, typer.Option(help="ppo: selector episodes advancing together.")] = 32,
    ppo_lr: Annotated[float, typer.Option(
        help="ppo: learning rate of the PPO updates (the warm start's behaviour cloning keeps its own).")] = 3e-4,
    ppo_bc: Annotated[float, typer.Option(
        help="ppo: weight of a behaviour-cloning term on the warm start's elite decisions in every PPO update "
             "(0: plain PPO).")] = 0.0,
    fit_episodes: Annotated[str, typer.Option(help="Stream episodes the schedules are chosen on, A-B.")] = "0-15",
    test_episodes: Annotated[str, typer.Option(help="Held-out stream episodes, C-D (at least 32).")] = "1000-1031",
    population: Annotated[int, typer.Option(help="cem: schedules per target and iteration.")] = 32,
    elites: Annotated[int, typer.Option(help="cem: elites per iteration.")] = 6,
    iterations: Annotated[int, typer.Option(help="cem: iterations.")] = 4,
    seed: Annotated[int | None, typer.Option(help="Evaluation seed; default the training seed.")] = None,
    source_noise: Annotated[str, typer.Option(
        help="stream (the draws a schedule does not set at its calls come from the streams, as free sampling) | "
             "zero (they take fixed values: a forced handle's mean, or with --interface noise the handle drawn at "
             "the uniform 0.5; in the searches and the PPO selector alike: a fully scheduled rollout is the same on "
             "every stream).")] = "stream",
    interface: Annotated[str | None, typer.Option(
        help="What the selector sets: handle (default for methods with handles) | noise (the initial source "
             "noise: every method; DDPM's per-step noise stays on the streams) | both (handle and noise). Omitted "
             "for a method without handles: its free-sampling baseline only.")] = None,
    noise_space: Annotated[str | None, typer.Option(
        help="--interface noise / both: codebook (one of --atoms noise atoms per slot, drawn once from a named "
             "stream; default) | continuous (a noise vector per slot, within +-3 per coordinate).")] = None,
    atoms: Annotated[int | None, typer.Option(
        help="--noise-space codebook: atoms M (default 4, the paper's K: as many bits per slot as the handle).")
                     ] = None,
    first_seed: Annotated[int | None, typer.Option(help="pusht: reset seed of stream episode 0 (default 100000).")
                          ] = None,
    backend: BackendOpt = None,
    l3_radius: L3RadiusOpt = None,
    allow_backend_change: AllowChangeOpt = False,
    data: DataOpt = None,
    video: Annotated[int, typer.Option(
        help="Also render the held-out rollouts of the first N reached targets as videos in OUT/videos/.")] = 0,
) -> None:
    """Route control: choose a handle schedule per target route on fit streams, evaluate on held-out ones."""
    _check_video(video)
    if video and search == "ppo":
        _fail("--video renders the open-loop searches' schedules; a PPO selector's rollouts need its network")
    try:
        from protocols.control import (
            DEFAULT_ATOMS,
            INTERFACES,
            MIN_TEST_EPISODES,
            SEARCHES,
            SOURCE_NOISE,
            ControlConfig,
            TaskEvaluation,
            free_baseline,
            parse_range,
            parse_targets,
        )
        from protocols.control import control as run_control
        from slfm_cli.core.config import ConfigError, check_seed
        from slfm_cli.core.tables import write_table

        if not 1 <= every <= 250 or not 1 <= slots <= 50:
            raise ConfigError("--every must lie in [1, 250] and --slots in [1, 50]")
        if search is not None and search not in (*SEARCHES, "ppo"):
            raise ConfigError(f"--search must be one of {', '.join(SEARCHES)}, ppo, got '{search}'")
        if source_noise not in SOURCE_NOISE:
            raise ConfigError(f"--source-noise must be one of {', '.join(SOURCE_NOISE)}, got '{source_noise}'")
        if warm_start not in SEARCHES:
            raise ConfigError(f"--warm-start must be one of {', '.join(SEARCHES)}, got '{warm_start}'")
        if not (1 <= ppo_envs <= 4096 and ppo_envs <= ppo_steps <= 10_000_000):
            raise ConfigError("need 1 <= --ppo-envs <= 4096 and --ppo-envs <= --ppo-steps <= 10000000")
        if not 0 < ppo_lr <= 1:  # NaN fails this too
            raise ConfigError(f"--ppo-lr must lie in (0, 1], got {ppo_lr}")
        if not 0 <= ppo_bc <= 1000:
            raise ConfigError(f"--ppo-bc must lie in [0, 1000], got {ppo_bc}")
        if not (1 <= elites <= population <= 4096 and 1 <= iterations <= 100):
            raise ConfigError("need 1 <= --elites <= --population <= 4096 and 1 <= --iterations <= 100")
        fit = parse_range(fit_episodes, "--fit-episodes")
        test = parse_range(test_episodes, "--test-episodes", at_least=MIN_TEST_EPISODES)
        if fit[0] < test[1] and test[0] < fit[1]:
            raise ConfigError(f"--fit-episodes {fit_episodes} and --test-episodes {test_episodes} overlap: the "
                              "test streams must be held out")
        if interface is not None and interface not in INTERFACES:
            raise ConfigError(f"--interface must be one of {', '.join(INTERFACES)}, got '{interface}'")
        if interface in (None, "handle") and (noise_space is not None or atoms is not None):
            raise ConfigError("--noise-space and --atoms describe the noise a selector sets: they need --interface "
                              "noise or both")
        from tasks.registry import get_task, load_checkpoint

        ck = load_checkpoint(checkpoint)
        t = get_task(ck.cfg.task)
        if not t.simulated:
            raise ConfigError(f"task '{t.name}' has no simulator: there are no outcomes to control")
        route_list = parse_targets(targets, t)
        steered = interface is not None or ck.policy.has_handles
        if not steered:
            given = [name for name, value in (("--search", search), ("--source-noise", source_noise != "stream"))
                     if value]
            if given:
                raise ConfigError(f"method '{ck.cfg.method}' has no handles: {' and '.join(given)} apply to a "
                                  "search; without --interface noise it runs the free-sampling baseline only")
        interface = interface or "handle"
        space = "" if interface == "handle" else noise_space or "codebook"
        n_atoms = 0 if space != "codebook" else DEFAULT_ATOMS if atoms is None else atoms
        default_search = "exhaustive" if interface == "handle" or space == "codebook" else "cem"
        eval_seed = ck.cfg.seed if seed is None else check_seed(seed, "--seed")
        cfg = ControlConfig(targets=route_list, every=every, slots=slots,
                            search=warm_start if search == "ppo" else search or default_search,
                            fit_episodes=fit, test_episodes=test, population=population, elites=elites,
                            iterations=iterations, seed=eval_seed, source_noise=source_noise, interface=interface,
                            noise_space=space, atoms=n_atoms)
        options = {"backend": backend, "l3_radius": l3_radius, "allow_backend_change": allow_backend_change,
                   "first_seed": first_seed}
        with t.evaluation(ck.cfg, options, data) as evaluation:
            bench = TaskEvaluation(t, evaluation)
            out = _output_dir(out, "--out")
            from slfm_cli.core.checkpoint import training_provenance

            extra = {"control": cfg.to_dict(), "checkpoint": str(checkpoint), **training_provenance(ck),
                     **evaluation.meta}
            if search == "ppo":
                from protocols.selector_ppo import PPOConfig, train_selector

                ppo = PPOConfig(timesteps=ppo_steps, n_envs=ppo_envs, learning_rate=ppo_lr, bc_coef=ppo_bc)
                table, _, timing = train_selector(ck, cfg, ppo, bench, warm_start)
                extra.update(ppo=ppo.to_dict(), timing=timing)
            else:
                table = run_control(ck, cfg, bench) if steered else free_baseline(ck, cfg, bench)
        for name, value in reversed(list(evaluation.protocol_columns.items())):
            table.insert(0, name, value)
        table.insert(0, "seed", ck.cfg.seed)
        table.insert(0, "method", ck.cfg.method)
        tag = (f"{ck.cfg.method}-s{ck.cfg.seed}" + ("" if eval_seed == ck.cfg.seed else f"-e{eval_seed}")
               + evaluation.tag)
        # one table per search and schedule shape, so runs of another kind never overwrite the default's
        tag += "" if search in (None, "exhaustive") or search == default_search else f"-{search}"
        tag += ppo.tag if search == "ppo" else ""
        tag += ("" if every == 5 else f"-every{every}") + ("" if slots == 4 else f"-slots{slots}")
        tag += "" if source_noise == "stream" else f"-noise-{source_noise}"
        # what the selector sets: the handle's tables keep the names they had before the other interfaces
        tag += "" if interface == "handle" else f"-via-{interface}-{space}"
        tag += "" if n_atoms in (0, DEFAULT_ATOMS) else f"-m{n_atoms}"
        # the fit streams decide the in-sample form (one stream, 16, ...): each its own table
        tag += "" if fit == (0, 16) or not steered else f"-fit{fit[0]}-{fit[1] - 1}"
        target = write_table(table, out / f"{t.name}_control-{tag}.parquet", f"{t.name}_control", ck.cfg.to_dict(),
                             extra)
    except _known_errors() as exc:
        _fail(str(exc))
    reached = (table.test_success >= 0.5).sum() if "test_success" in table else 0
    typer.echo(f"{len(table)} targets: {reached} reached on held-out streams (test success >= 0.5) -> {target}")
    shown = [t for t, e in zip(table.target, table.path_episode, strict=True) if e >= 0][:video]
    if shown:
        _video_after_run(Path(target), checkpoint, len(shown), data, True, targets=",".join(shown))


def _check_sweep_configs(task: str, methods: list[str], seed: int, preset: str | None, items: list[str]) -> None:
    """Build every method's training config as its job's `slfm train` will, so that a bad --preset or
    --set value, a model too large to train here or a method that breaks the contract is refused before
    the first job."""
    from slfm_cli.core.config import build, check_training_memory, parse_sets
    from slfm_cli.core.methods import checked_method
    from tasks.registry import get_task

    defaults, overrides = get_task(task).defaults(), parse_sets(items)
    for method in methods:
        cfg = build(task, method, seed, defaults, preset, None, overrides)
        method_cls = checked_method(method)
        method_cls.check_config(cfg)
        check_training_memory(cfg, method_cls.weight_lower_bound(cfg))


def _check_sweep_protocol(task: str, states: int, window: int, depths: str | None,
                          entropy_threshold: float | None) -> None:
    """The options a sweep forwards to `slfm intervene`, checked as it checks them, before any training."""
    from slfm_cli.core.config import ConfigError
    from tasks.registry import get_task

    t = get_task(task)
    if states and not t.simulated:
        raise ConfigError(f"--intervene-states: task '{t.name}' has no simulator to branch in")
    if t.simulated:
        try:
            t.protocol({"decision": None if depths is None else "depth", "depths": depths})
        except ConfigError as exc:
            raise ConfigError(f"--intervene-depths: {exc}") from None
    if not 0 <= states <= 100_000:
        raise ConfigError(f"--intervene-states must lie in [0, 100000] (0 = no protocol), got {states}")
    if not 1 <= window <= t.horizon:
        raise ConfigError(f"--intervene-window must lie in [1, {t.horizon}] (policy calls)")
    if entropy_threshold is not None and not 0.0 <= entropy_threshold <= 1.0:
        raise ConfigError(f"--intervene-entropy-threshold must lie in [0, 1], got {entropy_threshold:g}")


@app.command()
def sweep(
    runs: Annotated[Path, typer.Option(help="Folder for the run folders (METHOD-sSEED).", **OutOpt)],
    results: Annotated[Path, typer.Option(help="Folder for the result tables (and report.md).", **OutOpt)],
    task: Annotated[str, typer.Option(help="crossing | avoiding | pusht.")] = "avoiding",
    methods: Annotated[str, typer.Option(help="Comma-separated methods, or 'all' (every registered one).")
                       ] = "slfm,fm",
    seeds: Annotated[str, typer.Option(help="Comma-separated training seeds.")] = "0,1,2",
    preset: Annotated[str | None, typer.Option(help="paper | cpu.")] = None,
    set_: Annotated[list[str], typer.Option("--set", help="Training override for every job, repeatable.")] = [],
    vary: Annotated[list[str], typer.Option(
        "--vary", help="KEY=V1,V2,...: one job set per value, each changing only KEY from the base preset (runs and "
                       "tables in RUNS/KEY=V and RESULTS/KEY=V); repeatable, one key at a time. model.n_steps is "
                       "a deployment setting: its values deploy the base runs with --steps V, no retraining.")] = [],
    episodes: Annotated[int | None, typer.Option(
        help="avoiding / pusht: rollouts per deployment (default 480 / 50).")] = None,
    trajectory_seeds: Annotated[str, typer.Option(
        help="avoiding: seeds whose deployment also writes the per-step table.")] = "0",
    intervene_states: Annotated[int, typer.Option(help="avoiding / pusht: also run the protocol (0 = no).")] = 0,
    intervene_methods: Annotated[str, typer.Option(
        help="avoiding: methods the protocol runs for ('all' = every swept method).")] = "all",
    intervene_window: Annotated[int, typer.Option(help="The protocol's --window (policy calls).")] = 5,
    intervene_depths: Annotated[str | None, typer.Option(
        help="avoiding: run the protocol's depth rule at these depths (default: the band rule).")] = None,
    intervene_entropy_threshold: Annotated[float | None, typer.Option(
        help="The protocol's --entropy-threshold (default: slfm intervene's).")] = None,
    workers: Annotated[int, typer.Option(help="Local jobs at a time (process pool).")] = 2,
    threads: Annotated[int, typer.Option(help="Torch threads per training job (0: one for a small network, "
                                              "else the cores divided among --workers).")] = 1,
    address: Annotated[str | None, typer.Option(help="Ray cluster address; default: the local pool.")] = None,
    cpus_per_job: Annotated[float, typer.Option(help="CPUs Ray reserves per job.")] = 1.0,
    data: DataOpt = None,
    report_: Annotated[bool, typer.Option("--report/--no-report", help="Run slfm report on --results.")] = True,
) -> None:
    """Train + deploy (+ intervene) every method x seed; reruns resume (finished steps are skipped)."""
    try:
        from slfm_cli.core.config import ConfigError, check_seed
        from slfm_cli.core.methods import method_names
        from slfm_cli.storage import is_url
        from slfm_cli.sweep import DEPLOY_ONLY_KEY, SweepJob, parse_vary
        from slfm_cli.sweep import sweep as run_sweep

        registered = method_names()

        def names_of(text: str) -> list[str]:
            return list(registered) if text.strip() == "all" else [m.strip() for m in text.split(",") if m.strip()]

        def ints(text: str, option: str) -> list[int]:
            try:
                return [int(x) for x in text.split(",") if x.strip()]
            except ValueError:
                raise ConfigError(f"{option} must be comma-separated integers, got '{text}'") from None

        from tasks.registry import get_task

        episodes = episodes if episodes is not None else get_task(task).default_episodes
        names, protocol = names_of(methods), names_of(intervene_methods)
        unknown = [m for m in names + protocol if m not in registered]
        if unknown or not names:
            raise ConfigError(f"--methods: unknown method(s) {', '.join(unknown) or '(none given)'}")
        if workers < 1 or threads < 0 or episodes < 1 or intervene_states < 0:
            raise ConfigError("--workers and --episodes must be >= 1, --threads and --intervene-states >= 0")
        seed_list, with_steps = ints(seeds, "--seeds"), set(ints(trajectory_seeds, "--trajectory-seeds"))
        if not seed_list:
            raise ConfigError(f"--seeds is empty ('{seeds}'): give comma-separated training seeds, e.g. 0,1,2")
        for s in seed_list:
            check_seed(s, "--seeds")
        if episodes > MAX_EPISODES:
            raise ConfigError(f"--episodes must lie in [1, {MAX_EPISODES}], got {episodes}")
        if workers > 1024 or threads > 1024:  # a process pool starts its workers up front
            raise ConfigError("--workers must lie in [1, 1024], --threads in [0, 1024]")
        changes = parse_vary(vary)
        fixed = {item.partition("=")[0].strip() for item in set_}
        both = sorted({c.partition("=")[0] for c in changes} & fixed)
        if both:
            raise ConfigError(f"--vary and --set both name {', '.join(both)}")
        for change in changes or [None]:  # every job's config, before any job starts
            _check_sweep_configs(task, names, seed_list[0], preset,
                                 [*set_, f"train.threads={threads}", *([change] if change else [])])
        _check_sweep_protocol(task, intervene_states, intervene_window, intervene_depths,
                              intervene_entropy_threshold)
        # sampler steps are a deployment setting: one job per run deploys the base run at every value
        deploy_steps = tuple(int(c.partition("=")[2]) for c in changes if c.startswith(f"{DEPLOY_ONLY_KEY}="))
        if deploy_steps:
            from slfm_cli.core.config import build, parse_sets
            from tasks.registry import get_task

            own = build(task, names[0], seed_list[0], get_task(task).defaults(), preset, None,
                        parse_sets(list(set_))).model.n_steps
            if own in deploy_steps:
                raise ConfigError(f"--vary {DEPLOY_ONLY_KEY}={own} is the base runs' own step count: their base "
                                  "deployment (the same sweep without --vary) is that point")
            for n in deploy_steps:  # what `deploy --steps N` checks, for every method, before any job
                _check_sweep_configs(task, names, seed_list[0], preset, [*set_, f"{DEPLOY_ONLY_KEY}={n}"])
        stored = address is not None or is_url(str(runs)) or is_url(str(results))
        if stored:  # storage every node reaches; relative paths are the driver's
            runs, results = _storage_location(runs, "--runs"), _storage_location(results, "--results")
            join = posixpath.join
            data = data.resolve() if data is not None else None
        else:
            runs, results = _output_dir(runs, "--runs"), _output_dir(results, "--results")
            join = operator.truediv
        trained = [c for c in changes if not c.startswith(f"{DEPLOY_ONLY_KEY}=")]
        folder = (lambda loc, option: loc) if stored else _output_dir
        where = [(join(runs, c), folder(join(results, c), "--results"), (c,)) for c in trained]
        if not changes:
            where = [(runs, results, ())]
        jobs = [SweepJob(task, m, s, r, t, preset, (*set_, *change), episodes, s in with_steps,
                         intervene_states if m in protocol else 0, intervene_window, intervene_depths,
                         intervene_entropy_threshold, threads, data)
                for r, t, change in where for m in names for s in seed_list]
        jobs += [SweepJob(task, m, s, runs, results, preset, tuple(set_), episodes, s in with_steps, 0,
                          intervene_window, None, None, threads, data, deploy_steps)
                 for m in names for s in seed_list if deploy_steps]
        where += [(runs, folder(join(results, f"{DEPLOY_ONLY_KEY}={n}"), "--results"), ()) for n in deploy_steps]
        codes = run_sweep(jobs, workers, address, cpus_per_job)
    except _known_errors() as exc:
        _fail(str(exc))
    failed = [name for name, c in codes.items() if any(c)]
    for name, c in codes.items():
        typer.echo(f"{name}: {'ok' if not any(c) else 'failed (exit codes ' + str(c) + ')'}")
    if failed:
        raise typer.Exit(code=1)
    if not report_:
        return
    if not stored or not is_url(results):
        report([Path(t) for _, t, _ in where], Path(results))
        return
    _report_stored([t for _, t, _ in where], results)


def _storage_location(value, option: str) -> str:
    """A sweep's folder on storage: a URL as given, or a local path made absolute against the driver's
    folder and checked as --out is (a cluster's nodes must see it too: checked before any job runs)."""
    from slfm_cli.storage import is_url

    text = str(value)
    if is_url(text):
        return text.rstrip("/")
    return str(_output_dir(Path(text).resolve() if text else text, option))


def _report_stored(folders: list[str], results: str) -> None:
    """`slfm report` over tables on storage: they are copied into a temporary folder, reported there, and
    report.md and its figures are stored beside them."""
    import tempfile

    from slfm_cli.storage import Storage

    with tempfile.TemporaryDirectory(prefix="slfm-report-") as tmp:
        local = []
        for i, location in enumerate(folders):
            store, into = Storage(location), Path(tmp) / f"tables-{i}"
            into.mkdir()
            for name in store.files():
                if "/" not in name and name.endswith(".parquet") and not name.startswith("."):
                    store.download(name, into / name)
            local.append(into)
        out = Path(tmp) / "report"
        report(local, out)
        for path in sorted(out.iterdir()):
            if path.is_file() and (path.name == "report.md" or path.suffix == ".png"):
                Storage(results).upload(path, path.name)


@app.command("methods")
def list_methods() -> None:
    """List the registered methods (`--method` names): slfm's own and every installed plugin's."""
    from slfm_cli.core.methods import discover, method_names

    entries = discover()
    for name in method_names():
        for entry in (e for e in entries if e.name == name):
            typer.echo(f"{name}\t{entry.package}\t{entry.target}")


@app.command("tasks")
def list_tasks() -> None:
    """List the registered tasks (`--task` names): slfm's own and every installed plugin's."""
    from tasks.registry import entry_of, task_names

    for name in task_names():
        entry = entry_of(name)
        typer.echo(f"{name}\t{entry.package}\t{entry.target}")


@app.command()
def report(
    dirs: Annotated[list[Path], typer.Argument(help="Folders holding result tables, or single tables.")],
    out: Annotated[Path | None, typer.Option(help="Where report.md and figures go; default the first folder.",
                                             **OutOpt)] = None,
) -> None:
    """Aggregate stored result tables into the paper's tables (Markdown) and figures."""
    try:
        from slfm_cli.report import build_report

        written = ("report.md", "*.png")  # the tables of a report folder are the report loader's to name
        if out is not None:
            target = _output_dir(out, "--out", written)
        elif dirs[0].is_dir():  # a missing folder is named by build_report
            target = _output_dir(dirs[0], "report folder", written)
        elif dirs[0].is_file():
            _fail(f"report: {dirs[0]} is a table; name the report folder with --out")
        else:
            target = dirs[0]
        text = build_report(dirs, target)
    except _known_errors() as exc:
        _fail(str(exc))
    typer.echo(text)


MAX_CANDIDATES = 100_000  # free episodes one intervention searches for matched states (one batch)
VIDEO_KINDS = ("episodes", "steps", "interventions", "control", "samples", "paths")  # of a task's tables


@app.command()
def render(
    table: Annotated[Path, typer.Argument(help="A deployment's steps or episodes table (avoiding, pusht, "
                                               "crossing), an intervention table (avoiding, pusht) or a "
                                               "route-control table.")],
    checkpoint: Annotated[Path | None, typer.Option(
        help="interventions: the run that made the table (its branches are re-simulated).")] = None,
    episodes: Annotated[str, typer.Option(help="deployments: episode ids, e.g. 0, 0,3 or 0-3.")] = "0",
    states: Annotated[str, typer.Option(help="interventions: matched state ids, e.g. 0 or 0-3.")] = "0",
    rule: Annotated[str | None, typer.Option(help="interventions: decision rule (default: the table's first).")
                    ] = None,
    targets: Annotated[str, typer.Option(help="route control: target routes, e.g. 012,100, or all reached.")
                       ] = "all",
    out: Annotated[Path | None, typer.Option(help="Folder for the videos (default: videos/ beside the table).",
                                             **OutOpt)] = None,
    width: Annotated[int, typer.Option(help="Panel width in pixels.")] = 320,
    height: Annotated[int, typer.Option(help="Panel height in pixels.")] = 240,
    fps: Annotated[int, typer.Option(help="Frames (env steps) per second.")] = 10,
    camera: Annotated[str, typer.Option(help="d3il: top | rgbd_cage | bp_cam (D3IL's cameras).")] = "top",
    links: Annotated[bool | None, typer.Option(
        help="d3il: draw the arm's translucent links (default: only with D3IL's cameras).")] = None,
    gif: Annotated[bool, typer.Option(help="Also write a small GIF.")] = True,
    data: DataOpt = None,
    progress: Annotated[bool, typer.Option(help="Show the progress bar.")] = True,
) -> None:
    """Render MP4 / GIF videos (and a poster PNG) of stored episodes, a matched state's branches or route control."""
    try:
        from protocols.render import ReproductionError, VideoOptions
        from tasks.scenes import RenderError

        try:
            opts = VideoOptions(width=width, height=height, fps=fps, camera=camera, links=links, gif=gif)
            written = _render_table(table, checkpoint, episodes, states, rule, out, opts, data, progress, targets)
        except (RenderError, ReproductionError) as exc:
            _fail(str(exc))
    except _known_errors() as exc:
        _fail(str(exc))
    for files in written:
        typer.echo(f"wrote {files['mp4']} ({files['mp4'].stat().st_size / 1e6:.2f} MB)"
                   + (f", {files['gif'].name}" if "gif" in files else "") + f", poster {files['poster'].name}")


def _render_table(table: Path, checkpoint, episodes: str, states: str, rule, out, opts, data, progress,
                  targets: str = "all", option: str = "--out"):
    from protocols.render import check_table_checkpoint, parse_ids, record_sources, render_branches, render_episodes
    from slfm_cli.core.config import ConfigError
    from slfm_cli.core.tables import read_table, table_kind
    from tasks.registry import get_task
    from tasks.scenes import choose_gl_backend

    if not table.is_file():
        raise ConfigError(f"table not found (or not a file): {table}")
    kind = table_kind(table)
    task_name, _, what = (kind or "").rpartition("_")
    if not task_name or what not in VIDEO_KINDS:
        raise ConfigError(f"{table} is not a table slfm renders ({kind or 'no slfm metadata'}; renders a task's "
                          f"{', '.join(VIDEO_KINDS)} tables)")
    t = get_task(task_name)
    if (what in ("samples", "paths")) == t.simulated:
        raise ConfigError(f"{table} is not a table slfm renders (task '{t.name}' writes no {what} table)")
    choose_gl_backend()
    out_dir = _output_dir(table.parent / "videos" if out is None else out, option,
                          written=("*.mp4", "*.png", "*.gif", "*.json"))
    stem = table.name.removesuffix(".parquet")
    if not stem.startswith(f"{kind}-") or stem == f"{kind}-":
        raise ConfigError(f"{table.name}: a {kind} table is named {kind}-TAG.parquet (as slfm wrote it), which names "
                          "the run's other tables")
    tag = stem.split("-", 1)[1]
    if not t.simulated:
        from protocols.render import render_crossing

        paths_path = table.with_name(f"{t.name}_paths-{tag}.parquet")
        if not paths_path.is_file():
            raise ConfigError(f"{paths_path} not found: the video draws the deployment's paths table")
        paths_df, _ = read_table(paths_path)
        return record_sources(render_crossing(paths_df, out_dir, f"{t.name}-{tag}", opts, progress), [paths_path])
    if what in ("interventions", "control"):
        if checkpoint is None:
            raise ConfigError(f"rendering a {what} table needs --checkpoint (the run that made it)")
        from tasks.registry import load_checkpoint

        df, meta = read_table(table)
        ck = load_checkpoint(checkpoint, expect_task=t.name)
        check_table_checkpoint(ck, meta, table)
        if df.empty:
            raise ConfigError(f"{table} has no rows to render")
        with t.evaluation(ck.cfg, t.stored_evaluation(meta, df), data) as evaluation:
            if what == "control":
                from protocols.render import render_control

                wanted = None if targets.strip() == "all" else [x.strip() for x in targets.split(",") if x.strip()]
                return record_sources(render_control(ck, t, evaluation, df, meta, wanted, out_dir, f"control-{tag}",
                                                     opts, progress), [table])
            return record_sources(render_branches(ck, t, evaluation, df, meta["intervene"],
                                                  parse_ids(states, "--states"), rule, out_dir, f"branches-{tag}",
                                                  opts, progress), [table])
    steps_path = table.with_name(f"{t.name}_steps-{tag}.parquet")
    episodes_path = table.with_name(f"{t.name}_episodes-{tag}.parquet")
    if not steps_path.is_file():
        raise ConfigError(f"{steps_path} not found: a video of free episodes needs the deployment's per-step "
                          "table (deploy with --trajectories)")
    steps_df, meta = read_table(steps_path)
    episodes_df, _ = read_table(episodes_path)
    execute = int(meta["config"]["data"]["execute_steps"])
    ids = parse_ids(episodes, "--episodes")
    from slfm_cli.core.config import from_dict

    cfg = from_dict(meta["config"])
    with t.evaluation(cfg, t.stored_evaluation(meta, episodes_df), data) as evaluation:
        return record_sources(render_episodes(t, evaluation, episodes_df, steps_df, execute, ids, out_dir,
                                              f"episode-{tag}", opts, progress), [episodes_path, steps_path])


def main() -> None:
    from tasks.scenes import RenderError, choose_gl_backend

    try:
        choose_gl_backend()  # before anything imports mujoco, which reads MUJOCO_GL once
    except RenderError:
        pass  # reported by the commands that render, the only ones that need GL
    try:
        app()
    except KeyboardInterrupt:
        sys.exit(130)
