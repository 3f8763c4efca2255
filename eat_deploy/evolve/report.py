"""What an evolution session shows and leaves behind: trial table, convergence plot, report."""

from __future__ import annotations

from pathlib import Path

from rich.table import Table

from eat_deploy.evolve.journal import atomic_write

PLOT_NAME = "convergence.png"
REPORT_NAME = "report.md"


def fmt_result(t: dict) -> str:
    if t["status"] == "failed":
        return f"failed: {t.get('reason') or ''}".strip()
    if t.get("result_m") is None:
        return "-"
    return f"{t['result_m']:.2f} m" + (" (walked through)" if t.get("walked_through") else "")


def parts_label(parts: dict) -> str:
    spacers = "+".join(parts.get("spacers") or []) or "none"
    return f"front {parts['FR']}, hind {parts['HR']}, spacers {spacers}"


def trials_table(status: dict, title: str | None = None) -> Table:
    """A rich table of every trial (undone ones struck through in the status column)."""
    best = (status.get("best") or {}).get("index")
    table = Table(title=title or f"Trials ({status['mode']}, controller {status.get('controller') or '-'})")
    for col, just in (("#", "right"), ("torso", "right"), ("front", "right"), ("hind", "right"),
                      ("parts", "left"), ("result", "left"), ("status", "left")):
        table.add_column(col, justify=just)
    for t in status["trials"]:
        e = t["embodiment"]
        mark = " *best*" if t["index"] == best else ""
        table.add_row(str(t["index"]), f"{e[0]:.3f}", f"{e[1]:.3f}", f"{e[2]:.3f}", parts_label(t["parts"]),
                      fmt_result(t), t["status"] + mark)
    return table


def cap_summary(rows: list[dict], first_is_stock: bool = False) -> list[dict]:
    """Per step height of ``evolve trial`` rows: how many bodies walk through, their mean score.

    With ``first_is_stock`` the first body is the stock shape, reported apart and not counted:
    "the stock shape fails and at most N % of random bodies reach the cap" is how the task is chosen.
    """
    out = []
    for h in dict.fromkeys(r["step_height"] for r in rows):
        at = [r for r in rows if r["step_height"] == h]
        stock, bodies = (at[0], at[1:]) if first_is_stock else (None, at)
        scores = [r["result_m"] or 0.0 for r in bodies]
        through = sum(1 for r in bodies if r["status"] == "done" and r["walked_through"])
        s = {"step_height": h, "bodies": len(bodies), "walked_through": through,
             "fraction": round(through / len(bodies), 4) if bodies else 0.0,
             "mean_m": round(sum(scores) / len(scores), 4) if scores else 0.0}
        if stock is not None:
            s.update(stock_m=stock["result_m"], stock_walked_through=bool(stock["walked_through"]))
        out.append(s)
    return out


def best_line(status: dict) -> str:
    b = status.get("best")
    n = sum(1 for t in status["trials"] if t["status"] in ("done", "failed"))
    if b is None:
        return f"best so far: none ({n} of {status['iterations']} trials)"
    e = b["embodiment"]
    return (f"best so far: trial {b['index']}, {b['result_m']:.2f} m with torso {e[0]:.3f}, front {e[1]:.3f}, "
            f"hind {e[2]:.3f} ({parts_label(b['parts'])}); {n} of {status['iterations']} trials")


def best_so_far(status: dict) -> list[float]:
    """Best distance after each active trial (failed trials count 0)."""
    out, best = [], 0.0
    for t in status["trials"]:
        if t["status"] not in ("done", "failed"):
            continue
        v = t["result_m"] if t["status"] == "done" and t["result_m"] is not None else 0.0
        best = max(best, v)
        out.append(best)
    return out


def plot_convergence(status: dict, path: Path, cap_m: float = 1.5) -> Path:
    """PNG: each trial's distance and the best so far, against the trial number (Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    act = [t for t in status["trials"] if t["status"] in ("done", "failed")]
    xs = list(range(1, len(act) + 1))
    ys = [t["result_m"] if t["status"] == "done" and t["result_m"] is not None else 0.0 for t in act]
    failed = [i for i, t in zip(xs, act, strict=True) if t["status"] == "failed"]
    ax.plot(xs, ys, "o", color="tab:blue", alpha=0.6, label="trial")
    if failed:
        ax.plot(failed, [0.0] * len(failed), "x", color="tab:red", label="failed")
    if xs:
        ax.step(xs, best_so_far(status), where="post", color="tab:green", label="best so far")
    ax.axhline(cap_m, color="grey", ls="--", lw=1, label=f"cap {cap_m:g} m")
    ax.set_xlabel("trial")
    ax.set_ylabel("distance past the step edge [m]")
    ax.set_ylim(-0.05, cap_m * 1.1)
    ax.set_xlim(0.5, max(len(xs), 1) + 0.5)
    ax.set_title(f"Morphology evolution ({status['mode']}, {status.get('controller') or 'operator'})")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.legend(loc="center right", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp)
    plt.close(fig)
    tmp.replace(path)
    return path


def report_markdown(status: dict, plot_name: str = PLOT_NAME) -> str:
    lines = ["# Morphology evolution report", ""]
    lines += [f"- session: `{status['session']}`", f"- mode: {status['mode']}",
              f"- controller: {status.get('controller') or '-'}", f"- seed: {status['seed']}",
              f"- budget: {status['iterations']} trials; stopped: {status.get('stop_reason') or 'not finished'}", ""]
    b = status.get("best")
    lines += ["## Best morphology", ""]
    if b is None:
        lines += ["No completed trial.", ""]
    else:
        e = b["embodiment"]
        lines += [f"Trial {b['index']}: **{b['result_m']:.2f} m** past the edge"
                  + (" (walked through, the cap)" if b.get("walked_through") else ""),
                  "", f"- embodiment (torso, front tibia, hind tibia): {e[0]:.3f}, {e[1]:.3f}, {e[2]:.3f} m",
                  f"- parts: {parts_label(b['parts'])}", ""]
    lines += ["## Trials", "", "| # | torso | front | hind | parts | result | status |",
              "|---|---|---|---|---|---|---|"]
    for t in status["trials"]:
        e = t["embodiment"]
        lines.append(f"| {t['index']} | {e[0]:.3f} | {e[1]:.3f} | {e[2]:.3f} | {parts_label(t['parts'])} | "
                     f"{fmt_result(t)} | {t['status']} |")
    lines += ["", f"![convergence]({plot_name})", ""]
    return "\n".join(lines)


def write_report(status: dict, directory: Path) -> Path:
    path = Path(directory) / REPORT_NAME
    atomic_write(path, report_markdown(status).encode())
    return path


def plot_compare(curves: dict[str, list[list[float]]], path: Path, cap_m: float = 1.5, title: str = "") -> Path:
    """PNG: best-so-far distance per trial, one colour per controller (thin: seeds; thick: mean)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.ticker import MaxNLocator

    fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=100)
    for i, (name, runs) in enumerate(curves.items()):
        color = f"C{i}"
        n = max((len(r) for r in runs), default=0)
        padded = np.array([r + [r[-1]] * (n - len(r)) if r else [0.0] * n for r in runs]) if n else np.zeros((0, 0))
        for r in padded:
            ax.plot(range(1, n + 1), r, color=color, alpha=0.3, lw=1, drawstyle="steps-post")
        if n:
            ax.plot(range(1, n + 1), padded.mean(axis=0), color=color, lw=2.5, drawstyle="steps-post",
                    label=f"{name} (mean of {len(runs)} seeds)")
    ax.axhline(cap_m, color="grey", ls="--", lw=1, label=f"cap {cap_m:g} m")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("best distance past the edge so far [m]")
    ax.set_ylim(-0.05, cap_m * 1.1)
    ax.set_title(title or "Morphology evolution: controllers under the same optimiser")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return Path(path)
