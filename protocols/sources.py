"""Source separation of a trained policy's handles, on the task's demonstration states.

Forcing handle b instead of a with the same noise eps moves the source's action part from
mu_a + sigma_a eps to mu_b + sigma_b eps: over eps ~ N(0, I) its root-mean-square length is
sqrt(|mu_b - mu_a|^2 + d_a (sigma_b - sigma_a)^2). Redrawing eps with the handle held moves it by
sigma (eps' - eps), mean square 2 d_a sigma^2 (averaged over the pair's two handles here). Their
ratio is the handle's displacement in units of the noise's before the field maps either; the
same-prefix protocol's first-chunk gaps are the same comparison after it. Forcing b also moves the
lift coordinate by lambda |tau_b - tau_a|, which the field sees but the noise redraw never changes.
Everything is a function of the checkpoint and the states: no random draws.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import torch

from slfm_cli.core.checkpoint import Checkpoint
from slfm_cli.core.config import ConfigError
from slfm_cli.core.policy import FlowPolicy
from slfm_cli.core.tables import FLOAT, INT, STR, TableSchema

# The per-state table (`TASK_sources`), for every task alike.
SOURCES_SCHEMA = TableSchema(
    {"method": STR, "seed": INT, "state": INT, "handle_a": INT, "handle_b": INT, "pi_entropy": FLOAT,
     "sigma_a": FLOAT, "sigma_b": FLOAT, "mean_gap": FLOAT, "handle_shift_rms": FLOAT, "noise_shift_rms": FLOAT,
     "lift_gap": FLOAT}, ("method", "seed", "state", "handle_a", "handle_b"))


def state_rows(n_rows: int, n_states: int) -> np.ndarray:
    """`n_states` dataset rows spread evenly over all of them (every row when there are fewer)."""
    if n_states >= n_rows:
        return np.arange(n_rows)
    return np.unique(np.linspace(0, n_rows - 1, n_states).round().astype(np.int64))


def require_handles(ck: Checkpoint) -> None:
    if not ck.policy.has_handles or ck.policy.n_handles < 2:
        raise ConfigError(f"{ck.cfg.method} has no handles: its source is one component, nothing to compare")
    if not isinstance(ck.policy, FlowPolicy):  # a plugin may sample without a per-handle Gaussian source
        raise ConfigError(f"{ck.cfg.method} is not a FlowPolicy: it has no per-handle source means and scales "
                          f"to compare")


@torch.no_grad()
def source_pairs(ck: Checkpoint, obs: np.ndarray, rows: np.ndarray) -> pd.DataFrame:
    """One row per (state, unordered handle pair): the source geometry the pair's handles have there."""
    require_handles(ck)
    policy = ck.policy
    x = torch.from_numpy(ck.obs_norm.encode(obs[rows])).float()
    src = policy.source(policy.encoder(x))
    mu, sigma, tau, pi = (t.double().numpy() for t in (src.mu, src.sigma, src.tau, src.log_pi.exp()))
    f32 = np.float32  # stored in single precision: the table is a diagnostic, kept small
    d_a = mu.shape[2]
    entropy = -(pi * np.log(np.clip(pi, 1e-300, None))).sum(axis=1) / np.log(policy.n_handles)
    lift_scale = ck.cfg.model.lift_scale
    frames = []
    for a in range(policy.n_handles):
        for b in range(a + 1, policy.n_handles):
            mean_gap = np.linalg.norm(mu[:, b] - mu[:, a], axis=1)
            handle_shift = np.sqrt(mean_gap**2 + d_a * (sigma[:, b] - sigma[:, a]) ** 2)
            frames.append(pd.DataFrame({
                "state": rows, "pi_entropy": entropy, "handle_a": a, "handle_b": b, "pi_a": pi[:, a], "pi_b": pi[:, b],
                "sigma_a": sigma[:, a], "sigma_b": sigma[:, b], "mean_gap": mean_gap,
                "lift_gap": lift_scale * np.linalg.norm(tau[:, b] - tau[:, a], axis=1),  # 0 without a lift
                "handle_shift_rms": handle_shift,
                "noise_shift_rms": np.sqrt(d_a * (sigma[:, a] ** 2 + sigma[:, b] ** 2)),
            }).astype({c: f32 for c in ("pi_entropy", "pi_a", "pi_b", "sigma_a", "sigma_b", "mean_gap", "lift_gap",
                                        "handle_shift_rms", "noise_shift_rms")}))
    df = pd.concat(frames, ignore_index=True)
    df.insert(0, "seed", ck.cfg.seed)
    df.insert(0, "method", ck.cfg.method)
    df["act_dim"] = d_a
    return df.sort_values(["state", "handle_a", "handle_b"], kind="stable").reset_index(drop=True)
