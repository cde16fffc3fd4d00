"""A tiny Kitchen Minari dataset the tests record themselves: scripted demos on FrankaKitchen-v1 through
Minari's DataCollector, in the hdf5 format of the D4RL datasets, under ROOT/minari/DATASET_ID."""

from __future__ import annotations

from pathlib import Path

DATASET_ID = "slfm-test/kitchen/scripted-v0"
N_DEMOS = 4  # demos 0..3 at seed SEED: both orders twice
SEED = 0


def record_kitchen_dataset(root: Path, n_demos: int = N_DEMOS, seed: int = SEED) -> list[str]:
    """Record scripted demos 0..n-1 into root/minari/DATASET_ID; returns the order each completed."""
    import gymnasium as gym
    import minari
    import pytest

    from tasks.kitchen import ENV_ID, ensure_joint_access
    from tasks.kitchen_data import record_scripted

    ensure_joint_access()
    with pytest.MonkeyPatch.context() as mp:  # DataCollector writes under $MINARI_DATASETS_PATH
        mp.setenv("MINARI_DATASETS_PATH", str(root / "minari"))
        env = minari.DataCollector(gym.make(ENV_ID, max_episode_steps=1000), data_format="hdf5")
        orders = [record_scripted(env, demo, seed) for demo in range(n_demos)]
        env.create_dataset(dataset_id=DATASET_ID, algorithm_name="slfm scripted Kitchen demonstrator",
                           author="slfm tests", author_email="none", code_permalink="tests/kitchen_dataset.py",
                           eval_env=ENV_ID, description="scripted light-switch and slide-cabinet pushes")
        env.close()
    return orders
