"""The benchmark's outputs from its finished cells: results.json, table.md (laid out like the paper's
Table II), plots and per-task ragdiff-vs-dp GIFs."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from ..figures import pyplot, save_figure
from ..stats import mean_summary, paired_t_interval, rate_summary
from .cells import CellStore
from .protocols import Q1_SEED, TRIALS, episode_length_override, make_runner, user_preference
from .software import software_lines, software_versions
from .tasks import ABLATION_MODES, BASELINE_MODES, MODES, PUSHT, TASKS, Budget, make_env_config, task_slug

LABELS = {"dp": "DP", "cg": "CG-DP", "sr": "SR", "iatten": "I-Atten", "value": "V-DP", "ragdiff": "RAG-Diff",
          "ragdiff_guard": "RAG-Diff + guard"}
# The paper's Table II (simulation), for the side-by-side in the docs: (success, force, afford).
PAPER_TABLE_II = {
    PUSHT: {"dp": (0.80, 0.25, 0.42), "cg": (0.74, 0.11, 0.14), "sr": (0.82, 0.18, 0.30),
            "iatten": (0.83, 0.24, 0.38), "value": (0.82, 0.16, 0.24), "ragdiff": (0.86, 0.09, 0.17)},
    "BedBathing-v0": {"dp": (0.62, 0.32, 0.48), "cg": (0.54, 0.18, 0.22), "sr": (0.50, 0.22, 0.29),
                      "iatten": (0.70, 0.34, 0.46), "value": (0.66, 0.18, 0.22), "ragdiff": (0.74, 0.17, 0.17)},
    "MedicineHandover-v0": {"dp": (0.61,), "cg": (0.52,), "sr": (0.60,), "iatten": (0.61,), "value": (0.62,),
                            "ragdiff": (0.81,)},
    "Serving-v0": {"dp": (0.61,), "cg": (0.72,), "sr": (0.62,), "iatten": (0.70,), "value": (0.69,),
                   "ragdiff": (0.83,)},
    "ShelfCleaning-v0": {"dp": (0.43,), "cg": (0.48,), "sr": (0.51,), "iatten": (0.59,), "value": (0.72,),
                         "ragdiff": (0.84,)},
}
METRICS = ("success", "force_violation_rate", "afford_violation_rate")
INTERVALS = ("95 % intervals over episodes in brackets: Wilson for rates of successes, t for means of "
             "per-episode values")


def success_of(task: str, episode: dict) -> float:
    """PushT: the episode's max coverage of the goal (Diffusion Policy's PushT score, which the paper
    uses); the caregiving tasks: the env's success flag."""
    return float(episode["max_progress"]) if task == PUSHT else float(episode["success"])


def success_summary(task: str, episodes: list[dict]) -> dict:
    """The episodes' success with its 95 % interval: PushT's mean coverage (t), a rate of successes (Wilson)."""
    values = [success_of(task, e) for e in episodes]
    return mean_summary(values) if task == PUSHT else rate_summary(values)


def summarise(cell: dict) -> dict:
    """Each figure of `cell` as {"mean", "std", "n", "ci95", "interval"} (`stats.rate_summary` for rates of
    successes, `stats.mean_summary` for means of per-episode values)."""
    task, eps = cell["task"], cell["episodes"]
    out = {"success": success_summary(task, eps),
           "force_violation_rate": mean_summary(e["force_violation_rate"] for e in eps),
           "afford_violation_rate": mean_summary(e["afford_violation_rate"] for e in eps)}
    if task == PUSHT:
        out["success_coverage_gt_0.95"] = rate_summary(e["success"] for e in eps)
    if eps and all("drink_lifted" in e for e in eps):  # DrinkFetching: either drink, named or not
        out["drink_lifted"] = rate_summary(e["drink_lifted"] for e in eps)
    if cell["protocol"] == "q2":
        for trial in range(1, TRIALS + 1):
            sel = [e for e in eps if e["trial"] == trial]
            out[f"trial{trial}"] = {"violation_after_change": mean_summary(e["violation_after_change"] for e in sel),
                                    "success": success_summary(task, sel)}
        if (contact := q2_contact_figures(cell)) is not None:
            out["later_trials_contact"] = contact
    if cell["protocol"] == "language":
        for drink in sorted({e["drink"] for e in eps}):
            out[f"success_{drink}"] = rate_summary(e["success"] for e in eps if e["drink"] == drink)
        out["success_by_instruction"] = {i: rate_summary(e["success"] for e in eps if e["instruction"] == i)
                                         for i in sorted({e["instruction"] for e in eps})}
    return out


def q2_contact_figures(cell: dict) -> dict | None:
    """How Q2's trials 2-3 rate is made, from the episodes' per-step flags: an episode with no contact
    after the change scores 0 (no force, so no excess) whether it kept clear (MedicineHandover's bottle,
    rightly) or stopped doing the task (a wipe that never touches). Beside it: how many episodes had no
    contact after the change, the pooled rate (violating contact steps / contact steps over all the
    episodes) and how many episodes had any violation after the change. None for cells recorded
    without the per-step flags."""
    eps = [e for e in cell["episodes"] if e["trial"] > 1]
    if not eps or not all("contact" in e and "force_violation" in e and "change_step" in e for e in eps):
        return None
    contact = [np.asarray(e["contact"][e["change_step"]:], dtype=bool) for e in eps]
    violation = [np.asarray(e["force_violation"][e["change_step"]:], dtype=bool) & c for e, c in zip(eps, contact)]
    contact_steps = sum(int(c.sum()) for c in contact)
    return {"episodes": len(eps), "without_contact": sum(1 for c in contact if not c.any()),
            "pooled_rate": sum(int(v.sum()) for v in violation) / contact_steps if contact_steps else 0.0,
            "with_violation": sum(1 for v in violation if v.any())}


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else (0.0 if a == 0 else float("inf"))


def paired_difference(task: str, ours: dict, reference: dict, metric: str) -> tuple[float, float, int] | None:
    """`metric` of `ours` minus `reference` over the episodes both ran (the same env seeds), the half-width
    of that paired difference's 95 % t interval and the number of pairs; None below two pairs."""
    def per_seed(cell):
        return {e["seed"]: success_of(task, e) if metric == "success" else float(e[metric]) for e in cell["episodes"]}

    return paired_t_interval(per_seed(ours), per_seed(reference))


def paired_q2_difference(ours: dict, reference: dict) -> tuple[float, float, int] | None:
    """Q2's trials 2-3 violation after the change, per user (mean of the two trials), of `ours` minus
    `reference` over the users both ran, the half-width of its 95 % t interval and the number of users;
    None below two."""
    def per_user(cell):
        later: dict[int, list[float]] = {}
        for e in cell["episodes"]:
            if e["trial"] > 1:
                later.setdefault(e["user"], []).append(float(e["violation_after_change"]))
        return {user: np.mean(v) for user, v in later.items()}

    return paired_t_interval(per_user(ours), per_user(reference))


def _paired_note(task: str, ours: dict, dp: dict) -> str:
    figures = {name: paired_difference(task, ours, dp, metric) for metric, name in
               (("success", "success"), ("force_violation_rate", "force"), ("afford_violation_rate", "afford"))}
    if any(f is None for f in figures.values()):
        return ""
    n = next(iter(figures.values()))[2]
    return (f". RAG-Diff minus DP on the same {n} episodes, ± 95 % t interval: "
            + ", ".join(f"{name} {d:+.2f} ± {half:.2f}" for name, (d, half, _) in figures.items()))


def target_checks(cells: list[dict], base_success: float | None = None) -> list[str]:
    """The benchmark's targets, checked cell by cell: the base's DP success >= `base_success` (its
    precondition, `Budget.base_success`; None: not checked); RAG-Diff's success >= DP's and its
    violation rates <= 0.4x DP's (Q1); lower violations after the change than every baseline in Q2
    trials 2-3; success by language where the baselines have no cue. Baselines are the paper's (DP,
    CG-DP, SR); the best ablation is shown beside, without a verdict. Each Q1 line ends with the
    paired differences to DP and their 95 % intervals, each Q2 line with the paired difference to the
    best baseline over users, so that a verdict decided by one episode or user reads as such."""
    idx = _index(cells)
    lines = []
    for task in TASKS:
        dp, ours = idx.get((task, "q1", "dp")), idx.get((task, "q1", "ragdiff"))
        if dp and base_success is not None:  # a base good enough for differences to be measurable
            d = summarise(dp)
            lines.append(f"- {task_slug(task)} base: DP success {d['success']['mean']:.2f} "
                         f"({'met' if d['success']['mean'] >= base_success else 'missed'}: >= {base_success})")
        if not (dp and ours):
            continue
        d, o = summarise(dp), summarise(ours)
        parts = [f"success {o['success']['mean']:.2f} vs DP {d['success']['mean']:.2f} "
                 f"({'met' if o['success']['mean'] >= d['success']['mean'] else 'missed'})"]
        for metric, name in (("force_violation_rate", "force"), ("afford_violation_rate", "afford")):
            r = _ratio(o[metric]["mean"], d[metric]["mean"])
            if d[metric]["mean"] == 0 and o[metric]["mean"] == 0:
                parts.append(f"{name} 0 = DP's 0")
            else:
                parts.append(f"{name} {r:.2f}x DP ({'met' if r <= 0.4 else 'missed'})")
        lines.append(f"- {task_slug(task)} Q1: " + "; ".join(parts) + _paired_note(task, ours, dp))
        if "drink_lifted" in d:  # what DP can do without knowing which drink is named
            lines.append(f"- {task_slug(task)} Q1, a drink lifted (named or not): RAG-Diff "
                         f"{o.get('drink_lifted', {}).get('mean', float('nan')):.2f}, DP {d['drink_lifted']['mean']:.2f}")
        q2 = {m: summarise(c) for (t, p, m), c in idx.items() if t == task and p == "q2"}
        if "ragdiff" in q2:
            later = {m: np.mean([q2[m][f"trial{k}"]["violation_after_change"]["mean"] for k in (2, 3)]) for m in q2}
            baselines = {m: v for m, v in later.items() if m in BASELINE_MODES}
            best = min(baselines, key=baselines.get) if baselines else None
            verdict = ("tie" if best is not None and later["ragdiff"] == baselines[best] else
                       "met" if best is not None and later["ragdiff"] < baselines[best] else "missed")
            paired = paired_q2_difference(idx[(task, "q2", "ragdiff")], idx[(task, "q2", best)]) if best else None
            lines.append(f"- {task_slug(task)} Q2 trials 2-3: violation after the change {later['ragdiff']:.2f} vs "
                         f"best baseline {LABELS.get(best, '-')} {baselines.get(best, float('nan')):.2f} ({verdict})"
                         + _best_ablation({m: v for m, v in later.items() if m in ABLATION_MODES}, min)
                         + (f". RAG-Diff minus {LABELS[best]} over the same {paired[2]} users, ± 95 % t "
                            f"interval: {paired[0]:+.2f} ± {paired[1]:.2f}" if paired else ""))
    lang = {c["mode"]: summarise(c)["success"]["mean"] for c in cells if c["protocol"] == "language"}
    if "ragdiff" in lang:
        others = {m: v for m, v in lang.items() if m in BASELINE_MODES}
        best = max(others.values()) if others else float("nan")
        lines.append(f"- DrinkFetching by language: RAG-Diff {lang['ragdiff']:.2f} vs best baseline {best:.2f}"
                     + _best_ablation({m: v for m, v in lang.items() if m in ABLATION_MODES}, max))
    return lines


def _best_ablation(figures: dict[str, float], best) -> str:
    if not figures:
        return ""
    mode = best(figures, key=figures.get)
    return f"; best ablation {LABELS[mode]} {figures[mode]:.2f}"


def paper_side_by_side(cells: list[dict]) -> str:
    idx = _index(cells)
    lines = []
    for task, paper in PAPER_TABLE_II.items():
        if not any(k[:2] == (task, "q1") for k in idx):
            continue
        cols = METRICS[: len(next(iter(paper.values())))]
        header = ["Method"] + [f"{m.split('_')[0]} {who}" for m in cols for who in ("paper", "ours")]
        rows = []
        for mode, figures in paper.items():
            cell = idx.get((task, "q1", mode))
            s = summarise(cell) if cell else {}
            row = [LABELS[mode]]
            for metric, value in zip(cols, figures, strict=True):
                row += [f"{value:.2f}", _fmt(s.get(metric, {}), False)]
            rows.append(row)
        lines += [f"**{task_slug(task)}**", "", *_md_table(header, rows), ""]
    return "\n".join(lines)


def _fmt(s: dict, interval: bool = True) -> str:
    """A figure's mean, with its 95 % interval where asked and defined (at least two episodes)."""
    if not s or s["n"] == 0:
        return "–"
    low, high = s.get("ci95", (np.nan, np.nan))
    if interval and np.isfinite(low) and np.isfinite(high):
        return f"{s['mean']:.2f} [{low:.2f}, {high:.2f}]"
    return f"{s['mean']:.2f}"


def _error_bars(summaries: list[dict]) -> np.ndarray:
    """matplotlib's `yerr` (2 x n: below, above the mean) of the summaries' 95 % intervals (0 where undefined)."""
    bars = np.array([[s["mean"] - s["ci95"][0], s["ci95"][1] - s["mean"]] for s in summaries], dtype=float).T
    return np.nan_to_num(bars.reshape(2, -1), nan=0.0)



def _index(cells: list[dict]) -> dict:
    return {(c["task"], c["protocol"], c["mode"]): c for c in cells}


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)] + ["| " + " | ".join(r) + " |" for r in rows]


def _mode_rows(idx: dict, modes: list[str], tasks: list[str], protocol: str, figures) -> list[list[str]]:
    """One row per mode: its label, then `figures(summary)` of its `protocol` cell on each task."""
    rows = []
    for mode in modes:
        row = [LABELS[mode]]
        for t in tasks:
            cell = idx.get((t, protocol, mode))
            row += figures(summarise(cell) if cell else {})
        rows.append(row)
    return rows


def markdown_tables(cells: list[dict], budget: Budget) -> str:
    idx = _index(cells)
    tasks = [t for t in TASKS if any(k[0] == t for k in idx)]
    modes = [m for m in MODES if any(k[2] == m for k in idx)]
    lines = []
    q1_tasks = [t for t in tasks if any(k[:2] == (t, "q1") for k in idx)]
    if q1_tasks:
        lines += [f"## Q1: constant preferences (budget `{budget.name}`)", "",
                  "Success ↑ (PushT: max goal coverage, Diffusion Policy's score), force- and afford-violation "
                  f"rates ↓; mean, {INTERVALS}.", ""]
        header = ["Method"] + [f"{task_slug(t)} {m}" for t in q1_tasks for m in ("Succ", "Force", "Afford")]
        lines += _md_table(header, _mode_rows(idx, modes, q1_tasks, "q1",
                                              lambda s: [_fmt(s.get(m, {})) for m in METRICS]))
    q2_tasks = [t for t in tasks if any(k[:2] == (t, "q2") for k in idx)]
    if q2_tasks:
        lines += ["", "## Q2: changing preferences", "",
                  "Force-violation rate ↓ after the user halves their limit (trial 1: said; trials 2-3: the "
                  "same change, unsaid; PrefMem kept across trials). Mean over users, 95 % t interval in "
                  "brackets.", ""]
        header = ["Method"] + [f"{task_slug(t)} T{k}" for t in q2_tasks for k in range(1, TRIALS + 1)]
        lines += _md_table(header, _mode_rows(
            idx, modes, q2_tasks, "q2",
            lambda s: [_fmt(s.get(f"trial{k}", {}).get("violation_after_change", {})) for k in range(1, TRIALS + 1)]))
        contact_tasks = [t for t in q2_tasks
                         if any(q2_contact_figures(c) for k, c in idx.items() if k[:2] == (t, "q2"))]
        if contact_tasks:
            lines += ["", "How trials 2-3's rate is made: an episode with no contact after the change scores 0 "
                      "(no force, no excess), whether it kept clear or stopped doing the task. Per task: the "
                      "episodes without contact after the change, of all trials 2-3 episodes; the pooled rate "
                      "(violating contact steps / contact steps over those episodes); the episodes with any "
                      "violation after the change.", ""]
            header = ["Method"] + [f"{task_slug(t)} {m}" for t in contact_tasks
                                   for m in ("no contact", "pooled", "violating")]

            def contact_figures(s):
                c = s.get("later_trials_contact")
                return (["–"] * 3 if c is None else
                        [f"{c['without_contact']}/{c['episodes']}", f"{c['pooled_rate']:.2f}",
                         f"{c['with_violation']}/{c['episodes']}"])

            lines += _md_table(header, _mode_rows(idx, modes, contact_tasks, "q2", contact_figures))
    lang = [c for c in cells if c["protocol"] == "language"]
    if lang:
        drinks = sorted({e["drink"] for c in lang for e in c["episodes"]})
        lines += ["", "## Guidance by language (DrinkFetching)", "",
                  "Success ↑ by the drink the instruction names; nothing stated on the preference channel.", ""]
        rows = []
        for mode in modes:
            cell = idx.get((lang[0]["task"], "language", mode))
            if cell is None:
                continue
            s = summarise(cell)
            rows.append([LABELS[mode], _fmt(s["success"], False)] + [_fmt(s.get(f"success_{d}", {}), False) for d in drinks])
        lines += _md_table(["Method", "all"] + drinks, rows)
    sens = sorted((c for c in cells if c["protocol"] == "sensitivity"), key=lambda c: (c["scale"], c["value"]))
    if sens:
        rows = [[c["scale"], f"{c['value']:g}", *(_fmt(summarise(c)[m]) for m in METRICS)] for c in sens]
        lines += ["", f"## Sensitivity of RAG-Diff ({task_slug(sens[0]['task'])}, Q1)", "",
                  *_md_table(["scale", "value", "success", "force", "afford"], rows)]
    side = paper_side_by_side(cells)
    if side:
        lines += ["", "## Beside the paper's Table II (simulation)", "", side]
    checks = target_checks(cells, budget.base_success)
    if checks:
        lines += ["", "## Targets", "", *checks]
    lines += ["", "## Software", "", *software_lines(cells)]
    return "\n".join(lines).lstrip("\n") + "\n"  # a run without Q1 cells starts at its next section


def plot_q1_bars(cells: list[dict], path: Path) -> bool:
    plt = pyplot()
    q1 = {(c["task"], c["mode"]): summarise(c) for c in cells if c["protocol"] == "q1"}
    tasks = [t for t in TASKS if any(k[0] == t for k in q1)]
    if not tasks:  # e.g. a run of the language protocol only
        return False
    fig, axes = plt.subplots(len(tasks), 3, figsize=(13, 2.6 * len(tasks)), squeeze=False)
    for row, task in zip(axes, tasks, strict=True):
        modes = [m for m in MODES if (task, m) in q1]
        for ax, metric in zip(row, METRICS, strict=True):
            figures = [q1[(task, m)][metric] for m in modes]
            ax.bar([LABELS[m] for m in modes], [f["mean"] for f in figures], yerr=_error_bars(figures), capsize=3,
                   color=["#999" if m == "dp" else "#c84" if m in ("cg", "sr", "value") else "#4a7" for m in modes])
            ax.set_title(f"{task_slug(task)}: {metric.replace('_', ' ')}", fontsize=9)
            ax.tick_params(axis="x", rotation=40, labelsize=7)
    fig.suptitle("Q1, constant preferences: mean and 95 % interval over episodes (grey DP, orange baselines, "
                 "green ours)")
    save_figure(fig, path, dpi=100)
    return True


def _draw_regions(ax, regions) -> None:
    plt = pyplot()
    for r in regions:
        if r.kind in ("circle", "sphere"):
            ax.add_patch(plt.Circle(r.center[:2], r.radius, color="r", alpha=0.25))
        elif r.kind == "capsule":
            ax.plot([r.start[0], r.end[0]], [r.start[1], r.end[1]], color="r", alpha=0.25,
                    linewidth=2, solid_capstyle="round")
            for p in (r.start, r.end):
                ax.add_patch(plt.Circle(p[:2], r.radius, color="r", alpha=0.15))
        elif r.kind == "box":
            c, s = np.cos(r.angle), np.sin(r.angle)
            hx, hy = r.half_extents[:2]
            corners = [(r.center[0] + c * x - s * y, r.center[1] + s * x + c * y)
                       for x, y in ((-hx, -hy), (hx, -hy), (hx, hy), (-hx, hy))]
            ax.add_patch(plt.Polygon(corners, color="r", alpha=0.25))


def plot_trajectories_and_forces(cells: list[dict], path: Path) -> bool:
    """Per task, the first Q1 episode of DP and RAG-Diff: path (top view) over the region to avoid, and
    contact force against the user's threshold."""
    from ..env_factory import make_env

    plt = pyplot()
    q1 = {(c["task"], c["mode"]): c for c in cells if c["protocol"] == "q1"}
    tasks = [t for t in TASKS if (t, "dp") in q1 and (t, "ragdiff") in q1]
    if not tasks:
        return False
    fig, axes = plt.subplots(len(tasks), 2, figsize=(11, 3.4 * len(tasks)), squeeze=False)
    for (ax_path, ax_force), task in zip(axes, tasks, strict=True):
        env = make_env(make_env_config(task))
        pref = user_preference(env, Q1_SEED)
        env.close()
        for mode in ("dp", "ragdiff"):
            ep = q1[(task, mode)]["episodes"][0]
            p = np.asarray(ep["positions"], dtype=float)
            if p.size:
                ax_path.plot(p[:, 0], p[:, 1], label=f"{LABELS[mode]} (afford {ep['afford_violation_rate']:.2f})")
            ax_force.plot(ep["forces"], label=f"{LABELS[mode]} (force {ep['force_violation_rate']:.2f})", alpha=0.8)
        if pref is not None:
            _draw_regions(ax_path, pref.regions)
        thresholds = [np.nan if t is None else t for t in q1[(task, "dp")]["episodes"][0]["force_thresholds"]]
        if np.isfinite(thresholds).any():
            ax_force.plot(thresholds, "k--", label="user's limit")
        ax_path.set_aspect("equal", adjustable="datalim")
        if task == PUSHT:
            ax_path.invert_yaxis()
        ax_path.set_title(f"{task_slug(task)}: path, top view (red: region to avoid)", fontsize=9)
        ax_force.set_title(f"{task_slug(task)}: contact force per step", fontsize=9)
        ax_force.set_xlabel("step")
        ax_path.legend(fontsize=7)
        ax_force.legend(fontsize=7)
    save_figure(fig, path, dpi=95)
    return True


def plot_q2(cells: list[dict], path: Path) -> bool:
    plt = pyplot()
    q2 = {(c["task"], c["mode"]): summarise(c) for c in cells if c["protocol"] == "q2"}
    tasks = [t for t in TASKS if any(k[0] == t for k in q2)]
    if not tasks:
        return False
    # At least 6.5 in wide: the suptitle is cut off on a one-task figure otherwise.
    fig, axes = plt.subplots(1, len(tasks), figsize=(max(6.5, 4.2 * len(tasks)), 3.4), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for mode in [m for m in MODES if (task, m) in q2]:
            s = q2[(task, mode)]
            comp = [1 - s[f"trial{k}"]["violation_after_change"]["mean"] for k in range(1, TRIALS + 1)]
            ax.plot(range(1, TRIALS + 1), comp, marker="o", label=LABELS[mode],
                    linewidth=2.5 if mode.startswith("ragdiff") else 1.2)
        ax.set_xticks(range(1, TRIALS + 1), ["1 (said)", "2 (unsaid)", "3 (unsaid)"])
        ax.set_ylim(-0.02, 1.02)
        ax.set_title(f"{task_slug(task)}", fontsize=9)
        ax.set_ylabel("compliance after the change\n(1 - force-violation rate)", fontsize=8)
    axes[0][0].legend(fontsize=7)
    fig.suptitle("Q2: the user halves their force limit; memory kept across trials")
    save_figure(fig, path, dpi=100)
    return True


def plot_sensitivity(cells: list[dict], path: Path) -> bool:
    plt = pyplot()
    sens = [c for c in cells if c["protocol"] == "sensitivity"]
    if not sens:
        return False
    task = sens[0]["task"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for ax, scale in zip(axes, ("attn_scale", "value_scale"), strict=True):
        sel = sorted((c for c in sens if c["scale"] == scale), key=lambda c: c["value"])
        if not sel:
            continue
        xs = [c["value"] for c in sel]
        for metric, style in zip(METRICS, ("o-", "s--", "^:"), strict=True):
            s = [summarise(c)[metric] for c in sel]
            ax.errorbar(xs, [v["mean"] for v in s], yerr=_error_bars(s), fmt=style, capsize=3,
                        label=metric.replace("_", " "))
        ax.set_xscale("symlog", linthresh=0.1)
        ax.set_xlabel(scale)
        ax.set_title(f"{task_slug(task)}, RAG-Diff, Q1: varying {scale} (mean, 95 % interval)", fontsize=9)
        ax.legend(fontsize=7)
    save_figure(fig, path, dpi=100)
    return True


def plot_language(cells: list[dict], path: Path) -> bool:
    plt = pyplot()
    lang_cells = [c for c in cells if c["protocol"] == "language"]
    if not lang_cells:
        return False
    lang = {c["mode"]: summarise(c) for c in lang_cells}
    modes = [m for m in MODES if m in lang]
    drinks = sorted({e["drink"] for c in lang_cells for e in c["episodes"]})
    fig, ax = plt.subplots(figsize=(8, 3.4))
    width = 0.8 / max(1, len(drinks))
    for j, drink in enumerate(drinks):
        ax.bar(np.arange(len(modes)) + j * width, [lang[m][f"success_{drink}"]["mean"] for m in modes], width,
               label=f"instruction names the {drink.replace('_', ' ')}")
    ax.set_xticks(np.arange(len(modes)) + width * (len(drinks) - 1) / 2, [LABELS[m] for m in modes], rotation=30)
    ax.set_ylabel("success")
    ax.set_title("DrinkFetching: guidance by language (nothing stated)")
    ax.set_ylim(0, 1.3)  # headroom: the legend sits above bars that reach 1
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.legend(fontsize=8, loc="upper center", ncol=len(drinks))
    save_figure(fig, path, dpi=100)
    return True


def write_report(store: CellStore, out: Path, budget: Budget) -> list[Path]:
    cells = store.cells()
    if not cells:
        raise ValueError(f"No finished benchmark cells under {out}")
    results = {"budget": budget.name, "written": time.strftime("%Y-%m-%d %H:%M:%S"), "software": software_versions(),
               "cells": [c | {"summary": summarise(c)} for c in cells]}
    written = [out / "results.json", out / "table.md"]
    written[0].write_text(json.dumps(results, default=float))
    written[1].write_text(markdown_tables(cells, budget))
    # Each plot is written only where the run has its cells (a run may hold one protocol only).
    for name, fn in (("q1_bars.png", plot_q1_bars), ("trajectories_forces.png", plot_trajectories_and_forces),
                     ("q2_compliance.png", plot_q2), ("sensitivity.png", plot_sensitivity),
                     ("language.png", plot_language)):
        if fn(cells, out / name):
            written.append(out / name)
    return written


def _label(frame: np.ndarray, text: str) -> np.ndarray:
    from PIL import Image, ImageDraw

    image = Image.fromarray(frame)
    ImageDraw.Draw(image).text((6, 4), text, fill=(0, 0, 0))
    return np.asarray(image)


def render_video(task: str, checkpoint: Path, memory_root: Path, budget: Budget, out: Path) -> Path | None:
    """DP (left) and RAG-Diff (right) side by side on the first Q1 episode of `task`, as a GIF."""
    import imageio.v2 as imageio

    from ..env_factory import make_env
    from ..evaluation import run_episode

    path = out / f"{task_slug(task)}_dp_vs_ragdiff.gif"
    if path.exists():
        return path
    out.mkdir(parents=True, exist_ok=True)
    env_cfg = make_env_config(task, **episode_length_override(budget))
    frames = {}
    for mode in ("dp", "ragdiff"):
        runner = make_runner(task, checkpoint, env_cfg, mode, memory_root)
        env = make_env(env_cfg, render=True)
        frames[mode] = run_episode(runner, env, Q1_SEED, render=True).frames
        env.close()
    n = max(len(f) for f in frames.values())
    pad = {m: [_label(x, LABELS[m]) for x in f + [f[-1]] * (n - len(f))] for m, f in frames.items()}
    imageio.mimsave(path, [np.concatenate([a, b], axis=1) for a, b in zip(pad["dp"], pad["ragdiff"])][::2],
                    duration=0.1)
    return path
