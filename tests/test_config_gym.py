"""The [gym] section of the run config (the generic gymnasium task): stored only where it is set."""

import json

import pytest

from slfm_cli.core.config import ConfigError, RunConfig, build, from_dict


def test_default_configs_store_no_gym_section():
    # every config of another task serialises as before the section existed (tables, run ids)
    assert "gym" not in RunConfig().to_dict()
    assert "gym" not in json.loads(build("avoiding", "slfm", 0, {}).to_json())


def test_a_set_gym_section_round_trips():
    cfg = build("gym", "fm", 0, {}, overrides={"gym": {"env_id": "Pendulum-v1", "dataset": "pendulum",
                                                        "labeller": "my_labels:swing", "max_steps": 200}})
    stored = json.loads(cfg.to_json())
    assert stored["gym"]["env_id"] == "Pendulum-v1" and stored["gym"]["max_steps"] == 200
    assert from_dict(stored) == cfg


@pytest.mark.parametrize("bad, message", [({"format": "zarr"}, "gym.format"), ({"max_steps": -1}, "gym.max_steps"),
                                          ({"env": "x"}, "unknown config key 'gym.env'")])
def test_bad_gym_values_are_refused(bad, message):
    with pytest.raises(ConfigError, match=message):
        build("gym", "fm", 0, {}, overrides={"gym": bad})
