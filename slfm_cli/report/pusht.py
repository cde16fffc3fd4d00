"""PushT sections of the report: mean max coverage beside the paper's, the contact-strategy
protocol (two-level bootstrap as on Avoiding) and the branch figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..core.tables import save_figure
from .common import interval, training_length_figure

# The paper's PushT column (mean max coverage)
PAPER_PUSHT = {"fm": 0.801, "cpd": 0.814, "mm-fm": 0.279, "modal-coupling": 0.839, "z-field": 0.833, "slfm": 0.852}
ORDER = ["fm", "cpd", "mm-fm", "modal-coupling", "z-field", "slfm-nolift", "slfm", "dp", "dp-ddpm", "dp-unet",
         "dp-unet-ddpm"]
# Diffusion Policy's published Push-T rows with state observations (Chi et al., RSS 2023, arXiv 2303.04137,
# Table 1): (max over checkpoints, mean of the last 10 checkpoints) of the same score, each averaged over 3
# training seeds x 50 initial conditions. Not run here: the observation is ours (9 keypoints and the agent),
# but the CNN's row conditions by inpainting, training runs 4500 epochs, and the max is taken over
# checkpoints evaluated every 50 epochs, where ours is the last checkpoint's.
PUBLISHED_PUSHT = [("LSTM-GMM", 0.67, 0.61), ("IBC", 0.90, 0.84), ("BET", 0.79, 0.70),
                   ("Diffusion Policy (CNN)", 0.95, 0.91), ("Diffusion Policy (Transformer)", 0.95, 0.79)]
KIND_ORDER = ["noise_resample", "change_z", "change_handle", "same_handle_new_noise", "same_noise", "same_handle"]


def _ordered(methods) -> list[str]:
    return sorted(set(methods), key=lambda m: (ORDER.index(m) if m in ORDER else 99, m))


def _recipe_rank(rows: pd.DataFrame) -> dict[str, tuple[str, int]]:
    """Each recipe's place in a table: by preset, then by training length (200 epochs before 1000)."""
    return {r.recipe: (r.recipe_preset, int(r.epochs))
            for r in rows.drop_duplicates("recipe")[["recipe", "recipe_preset", "epochs"]].itertuples()}


def _spread(v: np.ndarray) -> str:
    return f"{v.mean():.3f}" if len(v) == 1 else f"{v.mean():.3f} ± {v.std(ddof=1):.3f}"


def pusht_section(episodes: pd.DataFrame) -> str:
    """One row per method x training recipe: mean over seeds of the per-seed mean max coverage."""
    rank = _recipe_rank(episodes)
    per_seed = (episodes.groupby(["method", "recipe", "seed"])
                .agg(coverage=("max_coverage", "mean"), success=("success", "mean"), n=("episode", "size"),
                     first_seed=("reset_seed", "min"))
                .reset_index())
    lines = ["## PushT (gym-pusht, Diffusion Policy's human demonstrations)", "",
             "Mean max coverage: per test episode the maximum over its 300 steps of min(coverage / 0.95, 1), "
             "averaged over the episodes of a seed (test reset seeds from 100000), then mean ± s.d. over training "
             "seeds (per-seed values beside). Success: coverage > 0.95. Recipe: the training preset and epochs; "
             "`cpu` has 3 residual layers in encoder and field and 1 in the source head, learned source scales "
             "(floor sigma_min = 0.5), the one-handle loss estimator and batch 512, where the paper's appendix "
             "(its Avoiding recipe; the PushT one is not given) has six layers everywhere, sigma_iso = 1.0, the "
             "full sum over handles and 2000 epochs. Observation 2 frames, 16-step chunks, 8 executed. Paper: its "
             "PushT column.", "",
             "| Method | Recipe | Seeds | Episodes / seed | Mean max coverage | Per seed | Success | Paper |",
             "|---|---|---|---|---|---|---|---|"]
    for (method, recipe), g in sorted(per_seed.groupby(["method", "recipe"]),
                                      key=lambda item: (_ordered(per_seed.method).index(item[0][0]), rank[item[0][1]])):
        paper = PAPER_PUSHT.get(method)
        values = ", ".join(f"{v:.3f}" for v in g.sort_values("seed").coverage)
        lines.append(f"| {method} | {recipe} | {len(g)} | {int(g.n.min())} | {_spread(g.coverage.to_numpy())} | "
                     f"{values} | {_spread(g.success.to_numpy())} | {'n/a' if paper is None else f'{paper:.3f}'} |")
    lines += ["", "Published, not run here: Diffusion Policy's Push-T rows with state observations (Chi et al., "
              "RSS 2023, Table 1), the same score as max over checkpoints / mean of the last 10 checkpoints, each "
              "over 3 training seeds x 50 initial conditions, with our observation (9 block keypoints and the "
              "agent, 2 frames) and chunking. They train 4500 epochs, their CNN row conditions by inpainting "
              "(`dp-unet` here conditions by FiLM, as their low-dim config does), and the max over checkpoints "
              "favours their column; ours is the last checkpoint's.", "",
              "| Method (published, not run here) | Max over checkpoints | Mean of last 10 checkpoints |",
              "|---|---|---|"]
    lines += [f"| {name} | {best:.2f} | {last:.2f} |" for name, best, last in PUBLISHED_PUSHT]
    return "\n".join(lines)


def pusht_intervention_section(pairs: pd.DataFrame, out: Path) -> str:
    df = pairs.copy()
    df["strategy_changed"] = df.strategy_changed.astype(float)
    df["both_contact"] = ((df.side_a != "none") & (df.side_b != "none")).astype(float)
    df["both_contact_change"] = df.both_contact * df.strategy_changed
    df["cluster"] = df.seed.astype(str) + "/" + df.state_id.astype(str)
    lines = ["## PushT same-prefix protocol: contact strategy", "",
             "Decision call: the first policy call with the agent within the rule's distance of the T's outline "
             "and no contact yet. Strategy: the side of the T a branch touches first (cap, left, right, foot; none "
             "= never). Strategy changed: the two branches of a pair first touch different sides (one touching and "
             "one not counts); Both touch: the same among the pairs whose branches both touch; Main side changed: the "
             "sides the two branches touched for the most env steps differ (the pushing strategy). Mean [95% two-level "
             "bootstrap: seeds, then states]; per-seed means beside. "
             "States: distinct decision states. Chunk gap: distance between the two target chunks (flattened, px) "
             "the policy produced at the decision call. The paper shows PushT branches as figures only "
             "(no numbers).", "",
             "| Method | Recipe | Rule | Intervention | Seeds | Pairs | States | Median decision step | "
             "Strategy changed | Per seed | Both touch: changed | Main side changed | Agent sep. (px) | "
             "Block sep. (px) | Chunk gap (px) |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    # the recipe splits rows: one seed's checkpoints at two training lengths are two runs, never pooled
    rank = _recipe_rank(df)
    for (method, recipe, rule, kind), g in sorted(
            df.groupby(["method", "recipe", "decision_rule", "intervention"]),
            key=lambda it: (_ordered(df.method).index(it[0][0]), rank[it[0][1]], it[0][2],
                            KIND_ORDER.index(it[0][3]) if it[0][3] in KIND_ORDER else 99)):
        seeds, clusters = g.seed.to_numpy(), g.cluster.to_numpy()
        purpose = f"pusht/{method}/{recipe}/{rule}/{kind}"
        lo, hi = interval(g.strategy_changed.to_numpy(), seeds, clusters, purpose + "/changed")
        per = ", ".join(f"{v:.3f}" for v in g.groupby("seed").strategy_changed.mean())
        both = g[g.both_contact > 0]
        both_text = (f"{both.strategy_changed.mean():.3f} (n={len(both)})" if len(both) else "n/a")
        gap = f"{g.first_chunk_gap_px.mean():.1f}" if "first_chunk_gap_px" in g.columns else "—"
        if "main_side_changed" in g.columns and g.main_side_changed.notna().all():
            v = g.main_side_changed.astype(float).to_numpy()
            m_lo, m_hi = interval(v, seeds, clusters, purpose + "/main")
            main_text = f"{v.mean():.3f} [{m_lo:.3f}, {m_hi:.3f}]"
        else:
            main_text = "—"
        lines.append(f"| {method} | {recipe} | {rule} | {kind} | {g.seed.nunique()} | {len(g)} | "
                     f"{g.decision_state.nunique()} | {g.decision_step.median():.0f} | "
                     f"{g.strategy_changed.mean():.3f} [{lo:.3f}, {hi:.3f}] | {per} | {both_text} | "
                     f"{main_text} | {g.future_sep_px.mean():.1f} | {g.block_sep_px.mean():.1f} | {gap} |")
    figure = out / "pusht_branches.png"
    if branch_figure(pairs, figure):
        lines += ["", "Branches from matched states (first seed of each method and recipe; colour = forced handle or "
                  "noise branch; the 80 env steps after the decision: solid = agent path, dotted = block centre, "
                  "dashed T = the block after them, black T = the block at the decision, grey = goal; dot = the agent "
                  "one step after the decision).", "",
                  f"![PushT branches]({figure.name})"]
    return "\n".join(lines)


def branch_figure(pairs: pd.DataFrame, target: Path, n_states: int = 4, horizon: int = 80) -> bool:
    """A grid: rows = (method, recipe) runs, columns = the first matched states, every branch of each state over
    the `horizon` env steps after the decision (where the contact strategy plays out)."""
    controls = pairs[pairs.intervention.isin(["same_handle", "same_noise"]) & pairs.agent_path.notna()]
    if controls.empty:
        return False
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from tasks.pusht import T_OUTLINE

    rank = _recipe_rank(controls)
    runs = sorted(controls.groupby(["method", "recipe"]).groups,
                  key=lambda run: (_ordered(controls.method).index(run[0]), rank[run[1]]))
    fig, axes = plt.subplots(len(runs), n_states, figsize=(3.2 * n_states, 3.2 * len(runs)), squeeze=False)
    colours = plt.get_cmap("tab10")

    def outline(x, y, angle):
        c, s = np.cos(angle), np.sin(angle)
        pts = T_OUTLINE @ np.array([[c, s], [-s, c]]) + [x, y]
        return np.vstack([pts, pts[:1]])

    goal = outline(256.0, 256.0, np.pi / 4)
    for r, (method, recipe) in enumerate(runs):
        g = controls[(controls.method == method) & (controls.recipe == recipe)]
        g = g[g.seed == g.seed.min()]
        state_ids = sorted(g.state_id.unique())[:n_states]
        for c, state_id in enumerate(state_ids):
            ax = axes[r, c]
            ax.fill(goal[:, 0], goal[:, 1], color="0.88", lw=0)
            first = True
            for row in g[g.state_id == state_id].itertuples():
                agent = np.asarray(row.agent_path, dtype=float).reshape(-1, 2)[:horizon]
                block = np.asarray(row.block_path, dtype=float).reshape(-1, 3)[:horizon]
                if not len(agent):
                    continue
                if first:  # the block at the decision (one step after it, identical in every branch)
                    start = outline(*block[0])
                    ax.plot(start[:, 0], start[:, 1], color="k", lw=0.8)
                    first = False
                colour = colours(int(row.handle_a) % 10)
                ax.plot(agent[:, 0], agent[:, 1], color=colour, lw=1.0, label=f"{row.handle_a}: {row.side_a}")
                ax.plot(block[:, 0], block[:, 1], color=colour, lw=0.8, ls=":")
                end = outline(*block[-1])
                ax.plot(end[:, 0], end[:, 1], color=colour, lw=0.8, ls="--")
                ax.scatter(agent[:1, 0], agent[:1, 1], color="k", s=10, zorder=3)
            ax.set_xlim(0, 512)
            ax.set_ylim(512, 0)  # image coordinates, as gym-pusht renders
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{method} ({recipe}) s{int(g.seed.min())}, state {state_id}", fontsize=8)
            ax.legend(fontsize=6, loc="lower right", title="branch: first side", title_fontsize=6)
        for c in range(len(state_ids), n_states):
            axes[r, c].set_visible(False)
    save_figure(fig, target)
    return True


def training_length_section(episodes: pd.DataFrame, out: Path) -> str:
    """Mean max coverage against training epochs, for every method and preset trained to two or more
    lengths: is the PushT column measured at convergence? Empty when no method has two lengths."""
    per_seed = (episodes.groupby(["method", "recipe_preset", "epochs", "seed", "machine"])
                .agg(coverage=("max_coverage", "mean"), success=("success", "mean")).reset_index())
    curves = [(key, g) for key, g in per_seed.groupby(["method", "recipe_preset"]) if g.epochs.nunique() >= 2]
    if not curves:
        return ""
    curves.sort(key=lambda item: (_ordered(per_seed.method).index(item[0][0]), item[0][1]))
    lines = ["## PushT: coverage against training length", "",
             "The same method and preset trained for different numbers of epochs (a longer run continues the "
             "shorter one: the learning rate is constant, so epoch N of a 2000-epoch run is epoch N of a "
             "200-epoch run). Mean max coverage, mean ± s.d. over the seeds at each length (per-seed values "
             "beside, with the CPU kind each was trained on: another kind trains other weights); Paper: its PushT "
             "column, whose training length the paper does not give.", "",
             "| Method | Preset | Epochs | Seeds | Mean max coverage | Per seed | Success | Trained on | Paper |",
             "|---|---|---|---|---|---|---|---|---|"]
    for (method, preset), g in curves:
        paper = PAPER_PUSHT.get(method)
        for epochs, e in g.groupby("epochs"):
            values = ", ".join(f"{v:.3f} (s{int(s)})" for s, v in zip(e.seed, e.coverage, strict=True))
            lines.append(f"| {method} | {preset} | {epochs} | {len(e)} | {_spread(e.coverage.to_numpy())} | {values} | "
                         f"{_spread(e.success.to_numpy())} | {'; '.join(sorted(e.machine.unique()))} | "
                         f"{'n/a' if paper is None else f'{paper:.3f}'} |")
    figure = out / "pusht_training_length.png"
    training_length_figure([(f"{method} ({preset})", g, (PAPER_PUSHT.get(method),)) for (method, preset), g in curves],
                           [("coverage", "mean max coverage")], figure)
    lines += ["", "Mean max coverage against epochs (one line per training seed and CPU kind, so a length with fewer "
              "seeds is compared seed by seed and a seed retrained on another kind is not joined to the first run; "
              "dashed: the paper's number).",
              "", f"![PushT coverage against training length]({figure.name})"]
    return "\n".join(lines)
