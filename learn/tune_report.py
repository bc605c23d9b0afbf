"""The paper's Fig. 8 for a study: (a) the parameters per iteration, (b) success, overtime and collision
per iteration, (c) Y_BO per iteration with the best marked; PNG files and a markdown summary.
Plotting never stops a study: a failure to draw becomes a warning."""

from __future__ import annotations

import warnings
from pathlib import Path

from learn.tune import PARAMS, ZONE

__all__ = ["plot_study", "markdown_summary", "write_report"]


def plot_study(summary: dict, out_dir: str | Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = [r for r in summary["trials"] if r["value"] is not None]
    x = [r["number"] for r in rows]
    n_initial = summary["config"]["n_initial"]
    best = summary.get("best")
    short = [r.get("fidelity") == "short" for r in rows]
    paths = []

    def shade(ax):
        ax.axvspan(-0.5, n_initial - 0.5, color="grey", alpha=0.12, label="initial design")
        if best:
            ax.axvline(best["number"], color="tab:red", linestyle=":", alpha=0.7)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)

    fig, ax = plt.subplots(figsize=(6, 3.6))
    names = PARAMS + ((ZONE,) if rows and ZONE in rows[0]["params"] else ())
    for name, colour in zip(names, ("tab:blue", "tab:orange", "tab:green", "tab:purple")):
        values = [r["params"][name] for r in rows]
        if name == "D_S":
            values = [v * 10 for v in values]
        ax.plot(x, values, marker="o", color=colour, label=name + (" × 10" if name == "D_S" else " (m)"))
    shade(ax)
    ax.set_title("(a) parameters per iteration")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "tuning_params.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.6))
    for key, colour in (("success_rate", "tab:green"), ("overtime_rate", "tab:orange"),
                        ("collision_rate", "tab:red")):
        ax.plot(x, [r["metrics"][key] for r in rows], marker="o", color=colour, label=key.replace("_rate", ""))
    shade(ax)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("(b) mean rates over the tasks per iteration")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "tuning_metrics.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.6))
    ax.plot(x, [r["value"] for r in rows], color="tab:blue", alpha=0.6)
    ax.scatter([xi for xi, s in zip(x, short) if not s], [r["value"] for r, s in zip(rows, short) if not s],
               color="tab:blue", label="trained fully", zorder=3)
    if any(short):
        ax.scatter([xi for xi, s in zip(x, short) if s], [r["value"] for r, s in zip(rows, short) if s],
                   facecolors="none", edgecolors="tab:blue", label="short run only", zorder=3)
    if best:
        ax.scatter([best["number"]], [best["value"]], marker="*", s=220, color="tab:red", label="best", zorder=4)
    shade(ax)
    ax.set_ylabel("Y_BO (lower is better)")
    ax.set_title("(c) objective per iteration")
    ax.legend(fontsize=8)
    fig.tight_layout()
    paths.append(out / "tuning_objective.png")
    fig.savefig(paths[-1], dpi=110)
    plt.close(fig)
    return paths


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.1%}"


def _zoned(summary: dict) -> bool:
    return ZONE in summary["config"].get("space", {})


def _cells(p: dict, zoned: bool) -> str:
    """A parameter set's table cells: D_T, D_F, D_S, and the task zone's radius where the study tunes it ("logs'"
    where a held-out row runs each log's own)."""
    cells = f"{p.get('D_T', 0):.3f} | {p.get('D_F', 0):.3f} | {p.get('D_S', 0):.4f}"
    if zoned:
        cells += f" | {p[ZONE]:.3f}" if ZONE in p else " | logs'"
    return cells


def markdown_summary(summary: dict, final: dict | None = None) -> str:
    c = summary["config"]
    zoned = _zoned(summary)
    head, rule = ("| D_T | D_F | D_S | task zone |", "|---|---|---|---|") if zoned else ("| D_T | D_F | D_S |", "|---|---|---|")
    where = (f" on {len(c['worlds'])} recorded worlds (each trial re-runs them with the "
             f"{'given' if c.get('policy') else 'shipped'} policies: no training)" if c.get("worlds") else "")
    lines = [f"# Tuning study: tasks {', '.join(c['tasks'])}{where}", "",
             f"{summary['evaluations']} evaluations, converged: {summary['converged']}, best-so-far within 5% of the "
             f"final best after {summary['evaluations_to_within_5pct']} evaluations; {summary['train_steps']:,} "
             f"training cell steps, {summary['eval_steps']:,} evaluation cell steps.", "",
             f"| iteration {head} fidelity | success | overtime | collision | Y_BO |",
             f"|---{rule}---|---|---|---|---|"]
    for r in summary["trials"]:
        p = r["params"]
        if r["value"] is None:
            lines.append(f"| {r['number']} | {_cells(p, zoned)} | failed: {r.get('error', '')} | | | | |")
            continue
        m = r["metrics"]
        lines.append(f"| {r['number']} | {_cells(p, zoned)} | {r.get('fidelity', 'full')} | "
                     f"{_pct(m['success_rate'])} | {_pct(m['overtime_rate'])} | {_pct(m['collision_rate'])} | "
                     f"{r['value']:.4f} |")
    best = summary.get("best")
    if best:
        b = best["params"]
        zone = f", task zone {b[ZONE]:.3f} m" if ZONE in b else ""
        lines += ["", f"Best: iteration {best['number']}, D_T = {b['D_T']:.3f} m, D_F = {b['D_F']:.3f} m, D_S = "
                  f"{b['D_S']:.4f}{zone}, Y_BO = {best['value']:.4f}."]
    if final:
        lines += ["", "| final policies, fresh episodes | success | overtime | collision |", "|---|---|---|---|"]
        for where in ("kinematic", "twin"):
            for task, m in final.get(where, {}).items():
                lines.append(f"| {where} {task} | {_pct(m['success_rate'])} | {_pct(m['overtime_rate'])} | "
                             f"{_pct(m['collision_rate'])} |")
            mean = final.get(f"{where}_mean")
            if mean:
                lines.append(f"| **{where} mean** | **{_pct(mean['success_rate'])}** | **{_pct(mean['overtime_rate'])}** | "
                             f"**{_pct(mean['collision_rate'])}** |")
        lines.append("| paper (§4.2.1) | 98.2% | 1.0% | 0.8% |")
    held = summary.get("held_out")
    if held:
        n = max(c["episodes"] for c in held.values())
        lines += ["", f"Held out: {n} recorded episodes the study never saw, re-run in their logged worlds.", "",
                  f"| parameters {head} success | overtime | collision | Y_BO |", f"|---{rule}---|---|---|---|"]
        for name, c in held.items():
            lines.append(f"| {name} | {_cells(c['params'], zoned)} | {_pct(c['success_rate'])} | "
                         f"{_pct(c['overtime_rate'])} | {_pct(c['collision_rate'])} | {c['value']:.4f} |")
    return "\n".join(lines) + "\n"


def write_report(summary: dict, out_dir: str | Path, final: dict | None = None, strict: bool = False) -> list[Path]:
    """Plots and ``summary.md`` under ``out_dir``; a drawing failure warns unless ``strict``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    try:
        paths += plot_study(summary, out)
    except Exception as e:  # never let a plot lose a study
        if strict:
            raise
        warnings.warn(f"tune report: plots not drawn ({type(e).__name__}: {e})", stacklevel=2)
    md = out / "summary.md"
    md.write_text(markdown_summary(summary, final))
    return [*paths, md]
