"""The method registry: every `--method` name and the class behind it, read from the Python entry
points of the group `slfm.methods` (the contract a class keeps: `slfm_cli.core.method_contract`).

slfm's own methods are entry points of its pyproject.toml like any plugin's. A source tree run
without installing it (PYTHONPATH), or an installed copy of slfm from before the registry, has no
such metadata: then the same table is read from BUILTIN_METHODS (a test holds the two equal).

Discovery reads names from metadata only, so listing methods imports no method. A method's module is
imported when the method is used. A plugin that cannot be imported, is not a `Method`, misses
required methods, has a name that cannot name a file, reuses a registered name or label, takes a
reserved intervention name (`RESERVED_CHANGE_KINDS`) or a label that cannot stand in a report table
is refused with one `MethodError` line naming its package and entry point.

Randomness is checked twice. The first time a process builds a policy of a method (`checked_method`),
the contract's own checks run on a small policy at the sizes and call counts the commands use: a
source fitted on 256 rows, four training losses and eight free and forced samples (in eval mode, as
deployments sample) of 64 rows (two `ROW_TILE`s), run twice under two different settings of torch's,
numpy's and Python's global generators. The method must leave every global generator as it was and
give the same bits both times: so a draw from a global generator, a private or freshly seeded one,
or a global one whose state it saves and restores, is refused, as are non-finite or misshapen
outputs. Then every policy of a plugin is guarded for as long as it lives (`_guarded`): a call of
its `fit_source`, `loss` or `sample` that moves a global generator, returns misshapen outputs or
raises is refused with one line naming the package, whatever the batch size or call count (this
is what catches a plugin that draws only past the probe's sizes). So a table is never written
from a method that drew numbers of its own on a global generator; a private generator used only
past the probe's sizes is the one kind the guard cannot see (tests/test_method_contract.py runs
the full contract on every registered method).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.metadata
import random
import re
import sys
from pathlib import Path

import numpy as np
import torch

from . import rng
from .config import ConfigError, ModelConfig, RunConfig
from .entry_points import PROJECT, Entry, by_name, only_entry
from .entry_points import discover as discover_entries
from .method_contract import RESERVED_CHANGE_KINDS, Method, TrainDraws

GROUP = "slfm.methods"
# slfm's own entry points of GROUP, in the order reports list the methods (pyproject.toml holds the same)
BUILTIN_METHODS = {
    "slfm": "slfm_cli.core.policy:SLFMPolicy",
    "slfm-nolift": "slfm_cli.core.policy:SLFMNoLiftPolicy",
    "fm": "slfm_cli.core.policy:FMPolicy",
    "cpd": "slfm_cli.core.policy:CPDPolicy",
    "mm-fm": "slfm_cli.core.policy:MMFMPolicy",
    "modal-coupling": "slfm_cli.core.policy:ModalCouplingPolicy",
    "z-field": "slfm_cli.core.policy:ZFieldPolicy",
    "dp": "slfm_cli.core.diffusion:DiffusionPolicy",
    "dp-ddpm": "slfm_cli.core.diffusion:DiffusionPolicyDDPM",
    "dp-unet": "slfm_cli.core.diffusion:DiffusionPolicyUNet",
    "dp-unet-ddpm": "slfm_cli.core.diffusion:DiffusionPolicyUNetDDPM",
}
# The first-use probe: a policy this small builds and runs in about 0.1 s (mostly torch's first calls), at the
# batch sizes and call counts of the commands (deployments call a policy on multiples of ROW_TILE = 32 rows)
PROBE_MODEL = ModelConfig(n_handles=2, width=8, depth=1, head_depth=0, n_steps=2)
PROBE_ROWS, PROBE_FIT_ROWS, PROBE_OBS_DIM, PROBE_ACT_DIM = 64, 256, 3, 2
PROBE_LOSS_CALLS, PROBE_SAMPLE_CALLS = 4, 8
PROBE_GLOBAL_SEEDS = (1, 2)  # the two settings of the global generators the probe's two runs start from
# A method name names files and folders (run folders, table tags): one plain path component
NAME_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]{0,63}")
MAX_LABEL = 80
# Normals `sample` may take per row and call: dp-ddpm's largest (512 action numbers x 101 steps) fits; a call
# of a deployment's 480 rows then draws at most 126 MB of noise
MAX_NOISE_DIM = 65_536


class MethodError(ConfigError):
    """A method that is not registered, or a registered one that breaks the contract."""


MethodEntry = Entry  # one entry point of GROUP


def discover() -> list[MethodEntry]:
    """Every entry point of GROUP on this interpreter's path; slfm's own from BUILTIN_METHODS where
    its metadata declares none."""
    return discover_entries(GROUP, BUILTIN_METHODS)


def _entries() -> dict[str, list[MethodEntry]]:
    return by_name(discover())


def method_names() -> tuple[str, ...]:
    """The registered names: slfm's own in the order of its table, then the plugins' by name."""
    entries = _entries()
    own = [n for n in BUILTIN_METHODS if n in entries] + sorted(
        n for n, e in entries.items() if n not in BUILTIN_METHODS and any(x.package == PROJECT for x in e))
    return (*own, *sorted(n for n in entries if n not in own))


def entry_of(name: str) -> MethodEntry:
    """The one entry point registered under name; a MethodError when there is none or more than one."""
    entry = only_entry("method", name, _entries().get(name, []), GROUP, method_names(), MethodError)
    if not NAME_PATTERN.fullmatch(name) or ".." in name:
        raise MethodError(f"method '{name}' ({entry.where}): a method name names run folders and tables, so it "
                          "is letters, digits and . _ + - (at most 64, no '..', no '/'): rename that entry point")
    return entry


def method_class(name: str) -> type[Method]:
    """The class registered under name, imported and checked against the contract's interface."""
    return _load(entry_of(name))


def checked_method(name: str) -> type[Method]:
    """`method_class`, also run once per process through the random-state probe (`_probe`); a plugin's
    class comes guarded (`_guarded`)."""
    return _probed(entry_of(name))


def method_source(name: str) -> dict[str, str]:
    """What a table records of the method that made it: its name, the package and version that declare it,
    its entry point, and a digest of the source of every module defining a class of its lineage (the
    plugin's own classes and the slfm classes they build on), so an upgraded plugin is told apart."""
    return _source(entry_of(name))


def label(name: str) -> str:
    """The report's name of a method: its class's `label`; a name not registered here stays as it is."""
    if name not in _entries():
        return name
    entry = entry_of(name)
    return _shown_label(_load(entry), entry)


def build_policy(cfg: RunConfig, obs_dim: int, act_dim: int) -> Method:
    """cfg's method with freshly initialised weights: torch's global generator is forked and seeded
    with the run seed for the construction, so the weights are a function of the seed alone and the
    caller's random state is left as it was."""
    cls = checked_method(cfg.method)
    cls.check_config(cfg)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(cfg.seed)
        policy = cls(cfg, obs_dim, act_dim)
    _check_noise_dim(entry_of(cfg.method), policy)
    return policy


def _check_noise_dim(entry: MethodEntry, policy: Method) -> None:
    n = policy.noise_dim
    if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= MAX_NOISE_DIM:
        raise MethodError(f"method '{entry.name}' ({entry.where}): noise_dim must be an integer in [1, "
                          f"{MAX_NOISE_DIM}] (normals `sample` takes per row and call), got {n!r}")


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


@functools.cache
def _imported(entry: MethodEntry) -> type[Method]:
    """The entry point's class, imported and checked to be a complete Method."""
    module_name, _, attr = entry.target.partition(":")
    try:
        obj = importlib.import_module(module_name.strip())
        for part in attr.strip().split(".") if attr.strip() else []:
            obj = getattr(obj, part)
    except Exception as exc:  # a plugin's import may raise anything; it becomes one line
        raise MethodError(f"method '{entry.name}' ({entry.where}) cannot be loaded: {_first_line(exc)}") from None
    if not (isinstance(obj, type) and issubclass(obj, Method)):
        raise MethodError(f"method '{entry.name}' ({entry.where}) is {obj!r}, not a subclass of "
                          f"slfm_cli.core.method_contract.Method")
    missing = sorted(getattr(obj, "__abstractmethods__", ()))
    if missing:
        raise MethodError(f"method '{entry.name}' ({entry.where}) does not implement {', '.join(missing)} "
                          f"(see slfm_cli.core.method_contract)")
    return obj


def _shown_label(cls: type[Method], entry: MethodEntry) -> str:
    """The report's name of a method: its class's `label`, or its registered name where it has none or where
    a plugin's class only inherits the label of the slfm class it builds on (its rows are not that method's)."""
    for k in cls.__mro__:
        if "label" in vars(k):
            own = entry.package == PROJECT or k.__module__ == cls.__module__
            return k.label if own and isinstance(k.label, str) and k.label else entry.name
    return entry.name


@functools.cache
def _load(entry: MethodEntry) -> type[Method]:
    """`_imported`, with the class attributes the reports and protocols rely on checked."""
    obj = _imported(entry)
    if not isinstance(obj.has_handles, bool):
        raise MethodError(f"method '{entry.name}' ({entry.where}): has_handles must be True or False, "
                          f"got {obj.has_handles!r}")
    kind = obj.change_kind
    if not isinstance(kind, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,39}", kind) or kind in RESERVED_CHANGE_KINDS:
        why = (f"reserved: the protocol names its controls and handle-free interventions so "
               f"({', '.join(RESERVED_CHANGE_KINDS)}); choose another name" if kind in RESERVED_CHANGE_KINDS
               else "not a name (lower-case letters, digits and _, at most 40)")
        raise MethodError(f"method '{entry.name}' ({entry.where}): change_kind {kind!r} is {why}")
    label_ = next((vars(k)["label"] for k in obj.__mro__ if "label" in vars(k)), None)
    if label_ is not None and (not isinstance(label_, str) or not label_.strip() or len(label_) > MAX_LABEL
                               or any(not ch.isprintable() or ch in "|`<>" for ch in label_)):
        raise MethodError(f"method '{entry.name}' ({entry.where}): label {label_!r} cannot stand in a report "
                          f"table: give printable text of at most {MAX_LABEL} characters without | ` < > or line "
                          "breaks")
    if entry.package != PROJECT:  # slfm's own labels are distinct (tested); a plugin's must differ from them all
        shown = _shown_label(obj, entry).casefold()
        for other in discover():
            if other == entry:
                continue
            try:
                theirs = _shown_label(_imported(other), other)
            except MethodError:
                continue  # a broken plugin is refused when it is used
            if shown in (theirs.casefold(), other.name.casefold()):
                raise MethodError(f"method '{entry.name}' ({entry.where}): its report label "
                                  f"'{_shown_label(obj, entry)}' is that of method '{other.name}' "
                                  f"({other.where}): the report could not tell their rows apart; choose another label")
    return obj


@functools.cache
def _source(entry: MethodEntry) -> dict[str, str]:
    cls = _load(entry)
    digest = hashlib.sha256()
    modules = sorted({k.__module__ for k in cls.__mro__ if isinstance(k, type) and issubclass(k, Method)})
    for module in modules:
        file = getattr(sys.modules.get(module), "__file__", None)
        try:  # the file as it is now (not linecache's copy): an upgrade in place changes the digest
            data = Path(file).read_bytes() if file else b""
        except OSError:
            data = b""
        digest.update(module.encode() + b"\0" + hashlib.sha256(data).digest())
    try:
        version = importlib.metadata.version(entry.package)
    except importlib.metadata.PackageNotFoundError:
        version = "unknown"
    return {"method": entry.name, "package": entry.package, "version": version, "entry_point": entry.target,
            "source_sha256": digest.hexdigest()}


@functools.cache
def _probed(entry: MethodEntry) -> type[Method]:
    cls = _load(entry)
    _probe(entry, cls)
    return cls if entry.package == PROJECT else _guarded(entry, cls)


def _global_states() -> tuple:
    return torch.get_rng_state(), np.random.get_state(), random.getstate()


def _set_global_states(states: tuple) -> None:
    torch.set_rng_state(states[0])
    np.random.set_state(states[1])
    random.setstate(states[2])


def _same_states(a: tuple, b: tuple) -> bool:
    (ta, na, pa), (tb, nb, pb) = a, b
    return (torch.equal(ta, tb) and na[0] == nb[0] and np.array_equal(na[1], nb[1]) and na[2:] == nb[2:]
            and pa == pb)


class _Refused(Exception):
    """What the probe found wrong, as the rest of the refusal's sentence."""


def _as_tensor(x) -> torch.Tensor:
    return torch.from_numpy(np.ascontiguousarray(x)).float()


def _check_sample(out, rows: int, act_dim: int, n_handles: int, what: str) -> list[torch.Tensor]:
    action, handle = getattr(out, "action", None), getattr(out, "handle", None)
    if not isinstance(action, torch.Tensor) or tuple(action.shape) != (rows, act_dim):
        raise _Refused(f"returns actions of shape {tuple(getattr(action, 'shape', ()))} from {what} of {rows} rows "
                       f"(expected ({rows}, {act_dim}))")
    if not isinstance(handle, torch.Tensor) or tuple(handle.shape) != (rows,):
        raise _Refused(f"returns handles of shape {tuple(getattr(handle, 'shape', ()))} from {what} of {rows} rows "
                       f"(expected ({rows},))")
    if not bool(torch.isfinite(action).all()):
        raise _Refused(f"returns non-finite actions (NaN or inf) from {what} of {rows} rows")
    if rows and (int(handle.min()) < 0 or int(handle.max()) >= n_handles):
        raise _Refused(f"returns handles outside [0, {n_handles}) (K = {n_handles}; got {int(handle.min())} to "
                       f"{int(handle.max())}) from {what} of {rows} rows")
    return [action, handle]


def _probe_run(entry: MethodEntry, cls: type[Method], global_seed: int) -> list[torch.Tensor]:
    """One run of the probe from the global generators seeded with `global_seed`: its outputs, in order."""
    torch.manual_seed(global_seed)
    np.random.seed(global_seed)
    random.seed(global_seed)
    before = _global_states()
    cfg = RunConfig(method=entry.name, model=PROBE_MODEL)
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        policy = cls(cfg, PROBE_OBS_DIM, PROBE_ACT_DIM)
    _check_noise_dim(entry, policy)
    rows, d_a, k = np.arange(PROBE_ROWS), PROBE_ACT_DIM, policy.n_handles
    policy.fit_source(_as_tensor(rng.normal(0, np.arange(PROBE_FIT_ROWS), 0, "methods/probe/fit", d_a)), 0)
    outputs = []
    policy.train()
    for call in range(PROBE_LOSS_CALLS):
        obs = _as_tensor(rng.normal(0, rows, call, "methods/probe/obs", PROBE_OBS_DIM))
        act = _as_tensor(rng.normal(0, rows, call, "methods/probe/action", d_a))
        draws = TrainDraws(eps=_as_tensor(rng.normal(0, rows, call, "methods/probe/eps", k * d_a).reshape(-1, k, d_a)),
                           t=_as_tensor(rng.uniform(0, rows, call, "methods/probe/t", k)),
                           handle_u=_as_tensor(rng.uniform(0, rows, call, "methods/probe/u", 1)[:, 0]))
        total = policy.loss(obs, act, draws).total
        if not isinstance(total, torch.Tensor) or total.dim() != 0:
            raise _Refused(f"returns a loss that is not a scalar tensor on a batch of {PROBE_ROWS} rows")
        if not bool(torch.isfinite(total)):
            raise _Refused(f"returns a non-finite loss (NaN or inf) on a batch of {PROBE_ROWS} rows")
        outputs.append(total.detach().clone())
    policy.eval()  # as deployments sample
    for call in range(PROBE_SAMPLE_CALLS):
        obs = _as_tensor(rng.normal(0, rows, call, "methods/probe/sample_obs", PROBE_OBS_DIM))
        u = _as_tensor(rng.uniform(0, rows, call, "methods/probe/sample_u", 1)[:, 0])
        eps = _as_tensor(rng.normal(0, rows, call, "methods/probe/sample_eps", policy.noise_dim))
        forced = torch.as_tensor(rows % max(k, 1), dtype=torch.long) if call % 2 else None
        what = "a forced sample" if forced is not None else "a free sample"
        outputs += [x.detach().clone() for x in _check_sample(policy.sample(obs, u, eps, handle=forced), PROBE_ROWS,
                                                              d_a, k, what)]
    if not _same_states(before, _global_states()):
        raise _Refused("draws random numbers of its own (its fit_source, loss or sample changed the global random "
                       "state): every draw must come from the caller's arguments (see slfm_cli.core.method_contract)")
    return outputs


def _probe(entry: MethodEntry, cls: type[Method]) -> None:
    """Refuse a method that draws random numbers of its own or gives unusable outputs (see the module
    docstring); the global generators are put back whatever the method did."""
    before = _global_states()
    try:
        with torch.device("cpu"):  # whatever device a caller's context sets, the probe runs here
            runs = [_probe_run(entry, cls, seed) for seed in PROBE_GLOBAL_SEEDS]
    except _Refused as exc:
        raise MethodError(f"method '{entry.name}' ({entry.where}) {exc}") from None
    except MethodError:
        raise
    except Exception as exc:  # whatever a plugin raises, it is refused with one line
        raise MethodError(f"method '{entry.name}' ({entry.where}) fails on a probe batch of {PROBE_ROWS} rows: "
                          f"{_first_line(exc)}") from None
    finally:
        _set_global_states(before)
    if not all(a.shape == b.shape and torch.equal(a, b) for a, b in zip(*runs, strict=True)):
        raise MethodError(f"method '{entry.name}' ({entry.where}) gives different results for the same draws when "
                          "the global generators differ (or from one run to the next): its loss, sample or "
                          "fit_source uses randomness the caller does not supply")


def _guarded(entry: MethodEntry, cls: type[Method]) -> type[Method]:
    """`cls` with every call of a policy's __init__, fit_source, loss and sample checked: an exception is one
    MethodError line naming the package, as are misshapen outputs and a global generator moved by the call
    (which is then put back)."""

    def refuse(what: str, problem: str, cause: BaseException | None = None):
        raise MethodError(f"method '{entry.name}' ({entry.where}) {problem} in {what}") from cause

    def checked(what: str, call):
        before = _global_states()
        try:
            out = call()
        except ConfigError:
            raise
        except Exception as exc:  # a plugin's failure, whatever it is, is one line naming it
            refuse(what, f"fails ({_first_line(exc)})", exc)
        if not _same_states(before, _global_states()):
            _set_global_states(before)
            refuse(what, "draws random numbers of its own (the global random state changed): every draw must come "
                         "from the caller's arguments (see slfm_cli.core.method_contract)")
        return out

    class Guarded(cls):
        def __init__(self, cfg, obs_dim, act_dim):
            try:
                super().__init__(cfg, obs_dim, act_dim)
            except ConfigError:
                raise
            except Exception as exc:
                refuse(f"__init__ (model.width={cfg.model.width}, depth {cfg.model.depth}, {cfg.model.n_handles} "
                       f"handles)", f"fails ({_first_line(exc)})", exc)

        def fit_source(self, actions, seed):
            return checked(f"fit_source on {len(actions)} rows", lambda: super(Guarded, self).fit_source(actions, seed))

        def loss(self, obs, a, draws, labels=None):
            rows = obs.shape[0]
            out = checked(f"loss on a batch of {rows} rows", lambda: super(Guarded, self).loss(obs, a, draws, labels))
            total = getattr(out, "total", None)
            if not isinstance(total, torch.Tensor) or total.dim() != 0:
                refuse(f"loss on a batch of {rows} rows", "returns a loss that is not a scalar tensor")
            return out

        def sample(self, obs, handle_u, eps, handle=None, return_path=False):
            rows = obs.shape[0]
            what = f"sample on a batch of {rows} rows"
            out = checked(what, lambda: super(Guarded, self).sample(obs, handle_u, eps, handle, return_path))
            try:
                _check_sample(out, rows, self.act_dim, self.n_handles, "a sample")
            except _Refused as exc:
                refuse(what, str(exc))
            return out

    Guarded.__name__, Guarded.__qualname__, Guarded.__doc__ = cls.__name__, cls.__qualname__, cls.__doc__
    Guarded.__module__ = cls.__module__
    return Guarded
