"""The method registry against hostile plugins (slfm_cli/core/methods.py): randomness of their own at the
commands' sizes and call counts, failures and misshapen outputs only at real sizes, names that escape
folders, reserved intervention names, labels that break or duplicate report rows, unbounded noise; each
refused with one `error:` line naming the package and entry point, before any table is written."""

from __future__ import annotations

import uuid

import pytest
from cli_errors import single_error
from plugins import write_distribution
from typer.testing import CliRunner

from slfm_cli.cli import app
from slfm_cli.core import methods

runner = CliRunner()
CROSSING = ["--task", "crossing", "--seed", "0", "--epochs", "2", "--no-progress", "--set", "model.width=16",
            "--set", "data.n_samples=256", "--set", "train.batch_size=256"]
HEAD = "import random\n\nimport numpy as np\nimport torch\n\nfrom slfm_cli.core.policy import FMPolicy\n\n\n"


def plugin(tmp_path, monkeypatch, case: str, body: str, name: str = "bad") -> str:
    """A distribution `slfm-bad-CASE` declaring method `name` = the class Bad of `body`; its module name."""
    module = f"slfm_hostile_{case}_{uuid.uuid4().hex[:8]}"  # a module of its own: sys.modules keeps each
    (tmp_path / f"{module}.py").write_text(body)
    write_distribution(tmp_path, f"slfm-bad-{case}", {name: f"{module}:Bad"})
    monkeypatch.syspath_prepend(str(tmp_path))
    return module


def train(tmp_path, method: str = "bad", *extra):
    return runner.invoke(app, ["train", "--method", method, "--out", str(tmp_path / "run"), *CROSSING, *extra])


def sampling(condition: str, draw: str, setup: str = "") -> str:
    """A plugin whose sample draws `draw` (noise of eps's shape) where `condition` holds."""
    return HEAD + ("class Bad(FMPolicy):\n"
                   "    calls = 0\n\n"
                   "    def sample(self, obs, handle_u, eps, handle=None, return_path=False):\n"
                   "        type(self).calls += 1\n"
                   f"{setup}"
                   f"        if {condition}:\n"
                   f"            eps = eps + {draw}\n"
                   "        return super().sample(obs, handle_u, eps, handle, return_path)\n")


# The eight ways a plugin drew numbers of its own that the first-use probe of 4 rows, 1 call let through
OWN_RANDOMNESS = {
    "fifth_sample_call": sampling("type(self).calls >= 5", "torch.randn_like(eps)"),
    "batch_32_torch": sampling("obs.shape[0] >= 32", "torch.randn_like(eps)"),
    "batch_32_numpy": sampling("obs.shape[0] >= 32",
                               "torch.from_numpy(np.random.normal(size=tuple(eps.shape))).float()"),
    "batch_32_default_rng": sampling("obs.shape[0] >= 32",
                                     "torch.from_numpy(np.random.default_rng().normal(size=tuple(eps.shape))).float()"),
    "eval_mode_only": sampling("not self.training", "torch.randn_like(eps)"),
    "saved_and_restored_state": sampling("True", "noise", setup="        state = torch.get_rng_state()\n"
                                         "        noise = torch.randn_like(eps)\n        torch.set_rng_state(state)\n"),
    "numpy_in_fit_source": HEAD + ("class Bad(FMPolicy):\n"
                                   "    def fit_source(self, actions, seed):\n"
                                   "        if len(actions) > 4:\n            np.random.normal()\n"
                                   "        return super().fit_source(actions, seed)\n"),
    "random_after_second_loss": HEAD + ("class Bad(FMPolicy):\n    losses = 0\n\n"
                                        "    def loss(self, obs, a, draws, labels=None):\n"
                                        "        type(self).losses += 1\n"
                                        "        if type(self).losses > 2:\n            random.random()\n"
                                        "        return super().loss(obs, a, draws, labels)\n"),
}


@pytest.mark.parametrize("case", list(OWN_RANDOMNESS))
def test_a_plugin_drawing_numbers_of_its_own_at_real_sizes_is_refused(tmp_path, monkeypatch, case):
    module = plugin(tmp_path, monkeypatch, case, OWN_RANDOMNESS[case])
    line = single_error(train(tmp_path), f"package 'slfm-bad-{case}'", f"entry point 'bad = {module}:Bad'")
    assert "draws random numbers of its own" in line or "gives different results for the same draws" in line
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_a_plugin_drawing_only_past_the_probes_sizes_is_refused_by_the_guard(tmp_path, monkeypatch):
    body = HEAD + ("class Bad(FMPolicy):\n"
                   "    def loss(self, obs, a, draws, labels=None):\n"
                   "        if obs.shape[0] > 200:\n            torch.rand(1)\n"
                   "        return super().loss(obs, a, draws, labels)\n")
    plugin(tmp_path, monkeypatch, "past_probe", body)
    single_error(train(tmp_path), "package 'slfm-bad-past_probe'", "draws random numbers of its own",
                 "loss on a batch of 256 rows")
    assert not (tmp_path / "run" / "model.safetensors").exists()


def test_a_method_returning_nan_is_told_its_output_is_not_finite(tmp_path, monkeypatch):
    body = HEAD + ("class Bad(FMPolicy):\n"
                   "    def sample(self, obs, handle_u, eps, handle=None, return_path=False):\n"
                   "        out = super().sample(obs, handle_u, eps, handle, return_path)\n"
                   "        out.action = out.action * float('nan')\n        return out\n")
    plugin(tmp_path, monkeypatch, "nan", body)
    line = single_error(train(tmp_path), "package 'slfm-bad-nan'", "non-finite actions (NaN or inf)")
    assert "randomness" not in line


# --- plugin code failing only at real sizes -------------------------------------------------------------

def test_an_init_failing_only_at_real_width_is_one_line_naming_the_plugin(tmp_path, monkeypatch):
    body = HEAD + ("class Bad(FMPolicy):\n"
                   "    def __init__(self, cfg, obs_dim, act_dim):\n"
                   "        if cfg.model.width > 8:\n            raise IndexError('layer table too short')\n"
                   "        super().__init__(cfg, obs_dim, act_dim)\n")
    module = plugin(tmp_path, monkeypatch, "init_width", body)
    single_error(train(tmp_path), "package 'slfm-bad-init_width'", f"entry point 'bad = {module}:Bad'",
                 "__init__ (model.width=16", "IndexError: layer table too short")


def test_a_loss_failing_past_four_rows_is_one_line_naming_the_plugin(tmp_path, monkeypatch):
    body = HEAD + ("class Bad(FMPolicy):\n"
                   "    def loss(self, obs, a, draws, labels=None):\n"
                   "        if obs.shape[0] > 4:\n"
                   "            raise RuntimeError('mat1 and mat2 shapes cannot be multiplied')\n"
                   "        return super().loss(obs, a, draws, labels)\n")
    plugin(tmp_path, monkeypatch, "loss_rows", body)
    single_error(train(tmp_path), "package 'slfm-bad-loss_rows'", "RuntimeError: mat1 and mat2")


def test_wrong_action_shapes_at_deployment_batch_sizes_are_one_line_naming_the_plugin(tmp_path, monkeypatch):
    # the probe's 64 rows catch a plugin that breaks at 32; one that breaks only past them is caught by the guard
    for case, rows in (("shape_32", 32), ("shape_100", 100)):
        body = HEAD + ("class Bad(FMPolicy):\n"
                       "    def sample(self, obs, handle_u, eps, handle=None, return_path=False):\n"
                       "        out = super().sample(obs, handle_u, eps, handle, return_path)\n"
                       f"        if obs.shape[0] >= {rows}:\n            out.action = out.action[:, :1]\n"
                       "        return out\n")
        root = tmp_path / case
        root.mkdir()
        plugin(root, monkeypatch, case, body, name=case)
        result = train(root, case)
        if rows == 32:
            single_error(result, f"package 'slfm-bad-{case}'", "returns actions of shape (64, 1)")
            continue
        assert result.exit_code == 0, result.output  # training never samples
        single_error(runner.invoke(app, ["deploy", "--checkpoint", str(root / "run"), "--out", str(root / "res"),
                                         "--no-progress", "--samples", "200"]),
                     f"package 'slfm-bad-{case}'", "sample on a batch of", "returns actions of shape")
        assert not list((root / "res").glob("*.parquet"))


# --- names, kinds, labels -------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["a/b", "../../esc"])
def test_a_method_name_that_is_not_a_plain_file_name_is_refused_up_front(tmp_path, monkeypatch, name):
    plugin(tmp_path, monkeypatch, "name", HEAD + "class Bad(FMPolicy):\n    label = 'Bad FM'\n", name=name)
    single_error(train(tmp_path, name), "package 'slfm-bad-name'", "a method name names run folders and tables")
    single_error(runner.invoke(app, ["sweep", "--task", "crossing", "--methods", name, "--seeds", "0", "--runs",
                                     str(tmp_path / "runs"), "--results", str(tmp_path / "res")]),
                 "a method name names run folders")
    assert not (tmp_path / "runs").exists() or not any((tmp_path / "runs").iterdir())
    assert not (tmp_path.parent / "esc").exists()


@pytest.mark.parametrize("kind", ["same_handle", "same_noise", "noise_resample", "same_handle_new_noise"])
def test_a_reserved_change_kind_is_refused(tmp_path, monkeypatch, kind):
    body = (HEAD.replace("FMPolicy", "SLFMPolicy")
            + f"class Bad(SLFMPolicy):\n    label = 'Bad'\n    change_kind = '{kind}'\n")
    plugin(tmp_path, monkeypatch, "kind", body)
    single_error(train(tmp_path), "package 'slfm-bad-kind'", f"change_kind '{kind}' is reserved")


@pytest.mark.parametrize(("label", "needle"), [
    ("FM | injected |\n| row", "cannot stand in a report table"),
    ("two\nlines", "cannot stand in a report table"),
    ("SL-FM", "is that of method 'slfm'"),
    ("fm", "is that of method 'fm'"),
])
def test_a_label_that_breaks_or_repeats_a_report_row_is_refused(tmp_path, monkeypatch, label, needle):
    plugin(tmp_path, monkeypatch, "label", HEAD + f"class Bad(FMPolicy):\n    label = {label!r}\n")
    single_error(train(tmp_path), "package 'slfm-bad-label'", needle)


def test_a_plugin_without_a_label_is_named_by_its_entry_point_not_its_base_class(tmp_path, monkeypatch):
    plugin(tmp_path, monkeypatch, "nolabel", HEAD + "class Bad(FMPolicy):\n    pass\n")
    assert methods.label("bad") == "bad" and methods.label("fm") == "FM"


def test_slfms_own_labels_are_distinct():
    shown = [methods.label(name).casefold() for name in methods.BUILTIN_METHODS]
    assert len(set(shown)) == len(shown)


def test_noise_dim_is_bounded_with_one_line_stating_the_limit(tmp_path, monkeypatch):
    body = HEAD + "class Bad(FMPolicy):\n    label = 'Bad'\n    noise_dim = 4e6\n"
    plugin(tmp_path, monkeypatch, "noise_dim", body)
    single_error(train(tmp_path), "package 'slfm-bad-noise_dim'",
                 f"noise_dim must be an integer in [1, {methods.MAX_NOISE_DIM}]", "got 4000000.0")


def test_the_method_source_names_package_version_and_a_digest_of_its_code(tmp_path, monkeypatch):
    module = plugin(tmp_path, monkeypatch, "source", HEAD + "class Bad(FMPolicy):\n    label = 'Bad'\n")
    first = methods.method_source("bad")
    assert first["package"] == "slfm-bad-source" and first["version"] == "0.1.0"
    assert first["entry_point"] == f"{module}:Bad" and len(first["source_sha256"]) == 64
    (tmp_path / f"{module}.py").write_text(HEAD + "class Bad(FMPolicy):\n    label = 'Bad (v2)'\n")
    methods._source.cache_clear()
    assert methods.method_source("bad")["source_sha256"] != first["source_sha256"]
