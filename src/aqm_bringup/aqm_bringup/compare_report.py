"""What ``aqm compare`` shows: the tables, the paper's claims checked, the figures, docs/results.md.

Everything here is made from a :class:`aqm_bringup.compare_defs.CompareResult` (the
cells' results; nothing is simulated here; this module reads the definitions of
:mod:`aqm_bringup.compare_defs` and never imports the sweep), so changing a table or the text
of the document does not invalidate the cached cells.  Every number in the
document comes from the result or from the design rules; the prose that
depends on an outcome is chosen by that outcome.
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from aqm_common.text import fmt

from .closed_loop import PAPER_NOMINAL
from .compare_defs import CASES, COLUMNS, ENTRIES, CompareResult
from .compare_steps import plot_steps, robustness_section, steps_section

PAPER_TP = PAPER_NOMINAL[2]

__all__ = ["Claim", "claims", "results_table", "design_table", "plot_figures", "versions", "write_doc",
           "document", "REGENERATE"]

# ---------------------------------------------------------------------------- tables and claims
def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(out)


def results_table(res: CompareResult, case: str) -> str:
    """The metrics of one case as a markdown table (mean ± spread over the seeds)."""
    rows = []
    for r in res.rows:
        if r.case != case:
            continue
        cells = [r.label, r.plant]
        for key, _, spec in COLUMNS:
            cells.append(r.metrics[key].text(spec) if key in r.metrics else "n/a")
        if r.failed:
            cells[0] += f" (failed: {', '.join(r.failed)})"
        rows.append(cells)
    return _md_table(["controller", "plant"] + [h for _, h, _ in COLUMNS], rows)


def design_table(res: CompareResult, case: str) -> str:
    """The controllers of one case: gains, rule, and the linear analysis of their loops."""
    rows = []
    for e in res.entries:
        if not ENTRIES[e].applies(case):
            continue
        d = res.designs[case].get(e)
        if d is None:
            rows.append([ENTRIES[e].label, "design failed", "", "", "", "", ""])
            continue
        info, g = d["info"], d["info"].get("gains")
        gains = "-" if g is None else ", ".join(fmt(g[k], ".4g") for k in ("Kp", "Ki", "Kd"))
        lin = [fmt(info.get("psi_nominal"), ".4g"), fmt(info.get("abscissa_nominal"), ".3g"),
               fmt(info.get("abscissa_real"), ".3g")] if "psi_nominal" in info else ["-", "-", "-"]
        rows.append([ENTRIES[e].label, d["values"]["law"], gains, *lin, info.get("rule", "")])
    return _md_table(["controller", "law", "Kp, Ki, Kd" , "Psi (nominal)", "abscissa nominal [1/s]",
                      "abscissa real [1/s]", "rule"], rows)


@dataclass
class Claim:
    """One of the paper's claims checked against the runs."""

    claim: str
    verdict: str          # "reproduces"/"does not reproduce" (the paper's), "holds"/"does not hold", "partly", "not run"
    evidence: str


def _m(res: CompareResult, case, entry, plant, metric) -> float:
    r = res.row(case, entry, plant)
    return r.metrics[metric].mean if r is not None and metric in r.metrics else math.nan


def _kendall(res: CompareResult, case: str, a: str, b: str, metric: str = "ise"):
    from scipy.stats import kendalltau

    xs, ys = [], []
    for e in res.entries:
        x, y = _m(res, case, e, a, metric), _m(res, case, e, b, metric)
        if math.isfinite(x) and math.isfinite(y):
            xs.append(x)
            ys.append(y)
    if len(xs) < 3:
        return math.nan, len(xs)
    return float(kendalltau(xs, ys).statistic), len(xs)


def claims(res: CompareResult) -> list[Claim]:
    """The paper's claims (and this issue's), with the measured evidence."""
    out = []
    plants = [p for p in ("fluid", "flows", "packet", "linux") if p in res.plants]
    if "example" in res.cases and "paper_optimum" in res.entries:
        ov = {p: _m(res, "example", "paper_optimum", p, "overshoot") for p in plants}
        ok = all(math.isfinite(v) and v < 2.0 for v in ov.values())
        extra = ""
        if "optimum" in res.entries:
            extra = "; the certified optimum: " + ", ".join(
                f"{fmt(_m(res, 'example', 'optimum', p, 'overshoot'), '.3g')} % ({p})" for p in plants)
        out.append(Claim("no overshoot for the proposed PID (the paper's example, from an empty queue)",
                         "reproduces" if ok else "does not reproduce",
                         "overshoot of the paper's optimum: " + ", ".join(
                             f"{fmt(v, '.3g')} % ({p})" for p, v in ov.items()) + extra))
        pis = [e for e in ("pi_hollot", "pi_hollot_pm") if e in res.entries]
        if pis:
            parts, verdicts = [], []
            for p in plants:
                s = _m(res, "example", "paper_optimum", p, "settling_time")
                for e in pis:
                    s_pi = _m(res, "example", e, p, "settling_time")
                    shorter = math.isfinite(s) and (not math.isfinite(s_pi) or s < s_pi)
                    verdicts.append(shorter)
                    parts.append(f"{p}: {fmt(s, '.3g')} s vs {fmt(s_pi, '.3g')} s "
                                 f"({ENTRIES[e].label}{', never settles' if not math.isfinite(s_pi) else ''})")
                r, r_pi = (_m(res, "example", "paper_optimum", p, "rise_time"),
                           _m(res, "example", pis[-1], p, "rise_time"))
                parts.append(f"{p} rise time {fmt(r, '.3g')} s vs {fmt(r_pi, '.3g')} s")
            verdict = ("reproduces" if all(verdicts) else "does not reproduce" if not any(verdicts)
                       else "partly")
            out.append(Claim("shorter settling time than the PI (with a longer rise time)", verdict,
                             "2 % settling of the paper's optimum vs Hollot's PI: " + "; ".join(parts)))
    if "robustness" in res.cases:
        p = plants[0]
        pairs = [(o, b) for o, b in (("paper_optimum", "paper_boundary"),
                                      ("paper_optimum_known", "paper_boundary_known"))
                 if o in res.entries and ENTRIES[o].applies("robustness")]
        for opt, bnd in pairs:
            q = {k: _m(res, "robustness", opt, p, k) for k in ("q_min", "q_p5", "q_p95", "q_max")}
            bulk = q["q_p5"] >= 50.0 and q["q_p95"] <= 140.0
            whole = q["q_min"] >= 50.0 and q["q_max"] <= 140.0
            text = (f"{p} plant, t >= {res.transient:g} s, means over the seeds: {ENTRIES[opt].label}: "
                    f"q p5..p95 = [{fmt(q['q_p5'], '.3g')}, {fmt(q['q_p95'], '.3g')}], min..max = "
                    f"[{fmt(q['q_min'], '.3g')}, {fmt(q['q_max'], '.3g')}]")
            wide = None
            if bnd in res.entries:
                b = {k: _m(res, "robustness", bnd, p, k) for k in ("q_min", "q_p5", "q_p95", "q_max")}
                text += (f"; {ENTRIES[bnd].label}: p5..p95 = [{fmt(b['q_p5'], '.3g')}, "
                         f"{fmt(b['q_p95'], '.3g')}], min..max = [{fmt(b['q_min'], '.3g')}, "
                         f"{fmt(b['q_max'], '.3g')}]")
                wide = (b["q_p95"] - b["q_p5"]) >= 1.5 * (q["q_p95"] - q["q_p5"])
            if whole and wide is not False:
                verdict = "reproduces"
            elif whole or bulk:
                verdict = "partly"
            else:
                verdict = "does not reproduce"
            out.append(Claim("under the robustness scenario the queue stays in [50, 140] at the optimum, "
                             f"versus [0, 250] at a boundary point ({ENTRIES[opt].label})", verdict, text))
    for case in res.cases:
        base = "fluid" if "fluid" in res.plants else None
        for other in ("flows", "packet"):
            if base is None:
                continue
            if other not in res.plants:
                if other == "packet":
                    out.append(Claim(f"the ranking of the laws (by ISE) holds on the packet-level plant "
                                     f"({case})", "not run", "the packet-level plant was not run"))
                continue
            tau, n = _kendall(res, case, base, other)
            verdict = ("holds" if tau >= 0.7 else "partly" if tau >= 0.3 else "does not hold") \
                if math.isfinite(tau) else "not run"
            out.append(Claim(f"the ranking of the laws (by ISE) on the {other} plant agrees with the fluid "
                             f"plant's ({case})", verdict,
                             f"Kendall's tau between the fluid and {other} ISE of {n} controllers: "
                             f"{fmt(tau, '.3f')}"))
    if "decay" in res.entries and "optimum" in res.entries and "example" in res.cases:
        parts, ok = [], []
        for p in plants:
            a, b = (_m(res, "example", "decay", p, "overshoot"), _m(res, "example", "optimum", p, "overshoot"))
            ok.append(math.isfinite(a) and math.isfinite(b) and a < b)
            parts.append(f"{p}: {fmt(a, '.3g')} % vs {fmt(b, '.3g')} %")
        out.append(Claim("the decay-constrained design overshoots less than the plain optimum on the "
                         "paper's real plant (issue 12)", "holds" if all(ok) else
                         "does not hold" if not any(ok) else "partly", "; ".join(parts)))
    return out


# ---------------------------------------------------------------------------- figures
def _robustness_cases(res: CompareResult) -> list[str]:
    return [c for c in res.cases if CASES[c].kind == "robustness"]


def _suffix(case: str) -> str:
    """The figure names' suffix of a case: '' for the paper's two, '_slow' for robustness_slow."""
    kind = CASES[case].kind
    return "" if case == kind else case[len(kind):] if case.startswith(kind) else f"_{case}"


def _colours(n: int):
    import matplotlib

    cmap = matplotlib.colormaps["tab20"]
    return [cmap(i % 20) for i in range(n)]


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_figures(res: CompareResult, directory: str | os.PathLike, prefix: str = "results_") -> list[Path]:
    """The step responses together, the robustness responses, the scenario's N, C, Tp, the step
    scenario's queues and estimates (one PNG each)."""
    from .loop_figures import _pyplot

    plt = _pyplot()
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    written = []
    seed = res.seeds[0]
    colours = dict(zip(res.entries, _colours(len(res.entries))))
    names = {"fluid": "fluid", "flows": "per-flow", "packet": "packet-level"}
    if "example" in res.cases:
        window = min(40.0, res.durations["example"])
        fig, axes = plt.subplots(1, len(res.plants), figsize=(6.5 * len(res.plants), 5.2), squeeze=False,
                                 sharey=True)
        for ax, plant in zip(axes[0], res.plants):
            for e in res.entries:
                tr = res.traces.get(("example", e, plant, seed))
                if tr:
                    t = np.asarray(tr["t"], dtype=float)
                    keep = t <= window
                    baseline = res.designs["example"][e]["values"]["law"] != "pid"
                    ax.plot(t[keep], np.asarray(tr["q"], dtype=float)[keep], lw=1.1, color=colours[e],
                            ls="--" if baseline else "-", label=ENTRIES[e].label)
            ax.axhline(100.0, color="k", ls=":", lw=0.8)
            ax.set_title(f"the paper's example, {names.get(plant, plant)} plant (seed {seed})")
            ax.set_xlabel("time [s]")
            ax.set_xlim(0, window)
            ax.set_ylim(0, 300)
            ax.grid(True, alpha=0.3)
        axes[0, 0].set_ylabel("queue length q [packets]")
        handles, labels = axes[0, 0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
        fig.tight_layout(rect=(0, 0.16, 1, 1))
        fig.savefig(directory / f"{prefix}step.png", dpi=100)
        plt.close(fig)
        written.append(directory / f"{prefix}step.png")
    for case in _robustness_cases(res):
        suffix = _suffix(case)
        hold = res.scenarios.get(case, {}).get("hold")
        held = f", values held {hold:g} s" if hold is not None else ""
        entries = [e for e in res.entries if ENTRIES[e].applies(case)]
        n = len(entries)
        cols = 3
        rows = math.ceil(n / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(15, 2.6 * rows), squeeze=False, sharex=True, sharey=True)
        for ax, e in zip(axes.flat, entries):
            for i, plant in enumerate(res.plants):
                tr = res.traces.get((case, e, plant, seed))
                if tr:
                    ax.plot(tr["t"], tr["q"], lw=0.7, color=f"C{i}", label=names.get(plant, plant))
            ax.axhspan(50, 140, color="C2", alpha=0.08)
            ax.axhline(100.0, color="k", ls="--", lw=0.6)
            ax.set_title(ENTRIES[e].label, fontsize=9)
            ax.set_ylim(0, 300)
            ax.grid(True, alpha=0.3)
        for ax in axes.flat[n:]:
            ax.set_visible(False)
        for ax in axes.flat[max(0, n - cols):n]:      # the lowest plot of each column: its time axis
            ax.tick_params(labelbottom=True)
            ax.set_xlabel("time [s]")
        axes[0, 0].legend(fontsize=7, loc="upper right")
        for ax in axes[:, 0]:
            ax.set_ylabel("q [packets]")
        fig.suptitle(f"the paper's robustness scenario{held} (seed {seed}); shaded: [50, 140] packets")
        written.append(_save(plt, fig, directory / f"{prefix}robustness{suffix}.png"))
        tr = next((res.traces[k] for k in sorted(res.traces) if k[0] == case and k[3] == seed
                   and {"N", "C", "Tp"} <= set(res.traces[k])), None)
        if tr:
            fig, axes = plt.subplots(3, 1, figsize=(9, 6.5), sharex=True)
            for ax, (k, label) in zip(axes, (("C", "C [packets/s]"), ("N", "N [flows]"), ("Tp", "Tp [s]"))):
                ax.plot(tr["t"], tr[k], lw=0.8, color="C2")
                ax.set_ylabel(label)
                ax.grid(True, alpha=0.3)
            axes[-1].set_xlabel("time [s]")
            fig.suptitle(f"the robustness scenario's network{held} (seed {seed})")
            written.append(_save(plt, fig, directory / f"{prefix}scenario{suffix}.png"))
    for case in (c for c in res.cases if CASES[c].kind == "steps"):
        if plot_steps(res, case, directory / f"{prefix}{case}.png"):
            written.append(directory / f"{prefix}{case}.png")
    return written


# ---------------------------------------------------------------------------- the document
def versions() -> dict[str, str]:
    """Versions of Python, the libraries and this tree (git commit, '+' when modified)."""
    import platform
    import subprocess
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version()}
    for pkg in ("numpy", "scipy", "matplotlib", "dask", "distributed", "ns3"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    root = Path(__file__).resolve().parents[3]
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10).stdout.strip()
        out["aqm (git)"] = (head + ("+" if dirty else "")) if head else "unknown"
    except (OSError, subprocess.SubprocessError):
        out["aqm (git)"] = "unknown"
    return out


def _rel(path: Path, doc: Path) -> str:
    return os.path.relpath(path, doc.parent).replace(os.sep, "/")


def write_doc(res: CompareResult, path: str | os.PathLike, figures: Sequence[Path], command: str) -> Path:
    """docs/results.md: the command, versions, seeds, the tables, the figures and the discussion."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(document(res, figures=[_rel(Path(f), path) for f in figures],
                                          command=command, versions=versions(), claims=claims(res)))
    return path



# ---------------------------------------------------------------------------- the document text
REGENERATE = ".venv/bin/aqm compare --seeds 3 --doc docs/results.md --figures docs/figures"


def _info(res: CompareResult, case: str, entry: str, key: str) -> float:
    d = res.designs.get(case, {}).get(entry)
    v = None if d is None else d["info"].get(key)
    return math.nan if v is None else float(v)


def _g(x: float, spec: str = ".3g") -> str:
    return fmt(x, spec)


def _list(items: Sequence[str]) -> str:
    items = list(items)
    if not items:
        return "none"
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " and " + items[-1]


def _run_section(res: CompareResult, command: str, versions: dict) -> list[str]:
    out = ["## What was run", ""]
    out.append(f"- This document: `{command}`, {time.strftime('%Y-%m-%d')}: "
               f"{res.cells['design']} design and {res.cells['loop']} closed-loop cells on "
               f"{res.executor or 'local processes'}; the cells took {res.cells.get('compute_seconds', 0):.0f} s "
               f"of worker time when they were computed; this invocation {res.wall_seconds:.0f} s wall "
               f"({res.cells['cached']} cells read from the cache, {res.cells['failed']} failed)"
               + (f"; {os.cpu_count()} cores, load average {os.getloadavg()[2]:.1f} over the last "
                  "15 minutes at the end (the machine is shared: the wall time depends on it)."
                  if hasattr(os, "getloadavg") else "."))
    for c in res.cases:
        out.append(f"- Case `{c}`: {CASES[c].title}; {res.durations[c]:g} s simulated per run; "
                   f"'after the transient' means t >= {min(res.transient, 0.5 * res.durations[c]):g} s.")
    out.append("- Controllers: " + "; ".join(f"`{e}` {ENTRIES[e].label}" +
                                           ("" if ENTRIES[e].cases is None else
                                            f" ({', '.join(ENTRIES[e].cases)} only)")
                                           for e in res.entries) + ".")
    out.append(f"- Plant models: {_list([f'`{p}`' for p in res.plants])}.")
    for kind, why in res.unavailable.items():
        for name, reason in why.items():
            out.append(f"- **Not run** ({kind[:-1]} `{name}`): {reason}. It appears here when it is "
                       "installed: rerun the command.")
    out.append(f"- Seeds {', '.join(map(str, res.seeds))} (the plant's `seed`: the per-flow model's "
               "marks and the robustness scenario's random network; the fluid model on the constant "
               "example is deterministic, so its spread is 0). Tables: mean ± sample standard "
               "deviation over the seeds; `(k/n)`: only k of the n seeds have a value; `-`: none has "
               "(e.g. never settles); figures: the first seed.")
    out.append("- Versions: " + ", ".join(f"{k} {v}" for k, v in versions.items()) + ".")
    return out + [""]


def _discussion(res: CompareResult) -> list[str]:
    """Paragraphs that explain the outcomes; each written only when its runs exist, and worded
    by what was measured."""
    from aqm_tuner.baseline_designs import HOLLOT_EXAMPLE, hollot_pi
    from aqm_tuner.linear_model import operating_point

    out = ["## Discussion", ""]
    p0 = res.plants[0]

    def has(case: str, *entries: str) -> bool:
        return case in res.cases and all(e in res.designs.get(case, {}) for e in entries)

    def m(case, entry, metric, plant=p0):
        return _m(res, case, entry, plant, metric)

    def stable_word(abscissa: float) -> str:
        return "unstable" if abscissa > 0 else "stable"

    if "example" in res.cases:
        nom, real = res.networks["example"]["nominal"], res.networks["example"]["real"]
        op_real = operating_point(*real, nom[3])
        rises = [m("example", e, "rise_time") for e in res.designs["example"]]
        rises = [r for r in rises if math.isfinite(r)]
        if rises:
            text = (f"**The start from an empty queue.** Every law rises alike (rise times "
                    f"{_g(min(rises))}–{_g(max(rises))} s on the {p0} plant): the queue starts at 0 with "
                    "every window at 1 packet, the laws mark little or nothing while the queue is far "
                    "below the set point, and the rise is the windows' additive growth. By the time q reaches q0 the windows have "
                    f"grown past the real plant's W0 = {_g(op_real.W0, '.4g')} packets, and the marking "
                    f"that brings them back acts a round trip ({_g(op_real.R0)} s) later: the overshoot "
                    "is a large-signal transient, which the linearisation the designs rest on does not "
                    "describe.")
            if has("example", "paper_optimum"):
                text += (f" The paper's optimum overshoots by {_g(m('example', 'paper_optimum', 'overshoot'))} % "
                         f"on the {p0} plant; the paper does not state its initial condition.")
            if has("example", "paper_optimum", "optimum"):
                better = m("example", "optimum", "settling_time") < m("example", "paper_optimum", "settling_time")
                text += (" The certified optimum overshoots "
                         + ("more" if m("example", "optimum", "overshoot") > m("example", "paper_optimum", "overshoot")
                            else "less")
                         + f" ({_g(m('example', 'optimum', 'overshoot'))} %): it minimises Psi, a "
                         "frequency-domain cost, not the step response; its linearised loop on the real "
                         f"plant decays faster (spectral abscissa {_g(_info(res, 'example', 'optimum', 'abscissa_real'))} "
                         f"1/s against {_g(_info(res, 'example', 'paper_optimum', 'abscissa_real'))} 1/s for "
                         "the paper's point) and it settles "
                         + ("sooner" if better else "later")
                         + f" ({_g(m('example', 'optimum', 'settling_time'))} s against "
                         f"{_g(m('example', 'paper_optimum', 'settling_time'))} s).")
            out += [text, ""]
        if has("example", "pi_hollot"):
            a = _info(res, "example", "pi_hollot", "abscissa_real")
            ex = hollot_pi(*HOLLOT_EXAMPLE)
            z, R0 = _info(res, "example", "pi_hollot", "z"), _info(res, "example", "pi_hollot", "R0")
            text = ("**Hollot's PI on the paper's example.** Designed by the published rule for the nominal "
                    f"network, its loop is {stable_word(a)} on the real plant (spectral abscissa {_g(a)} 1/s; "
                    f"{_g(_info(res, 'example', 'pi_hollot', 'abscissa_nominal'))} 1/s on the nominal one). "
                    f"The real plant has {_g(real[0])} flows against the design's {_g(nom[0])} and a round "
                    f"trip of {_g(op_real.R0)} s against {_g(R0)} s, while Hollot et al.'s design holds for "
                    "N >= N- and R0 <= R+ of the design values. And on the nominal network the TCP pole "
                    f"({_g(z)} rad/s) is close to the queue pole 1/R0 = {_g(1 / R0)} rad/s, where their "
                    f"example had {_g(ex.z)} against {_g(1 / ex.R0)} rad/s: crossing over at the TCP pole "
                    f"leaves a phase margin of {_g(_info(res, 'example', 'pi_hollot', 'phase_margin'), '.2g')} "
                    f"deg instead of {_g(ex.phase_margin, '.2g')} deg.")
            if a > 0:
                text += (f" The queue oscillates between {_g(m('example', 'pi_hollot', 'q_min'))} and "
                         f"{_g(m('example', 'pi_hollot', 'q_max'))} packets.")
            if has("example", "pi_hollot_pm"):
                text += (" The same rule with the crossover chosen for the published design's phase margin "
                         f"(`pi_hollot_pm`, abscissa {_g(_info(res, 'example', 'pi_hollot_pm', 'abscissa_real'))} "
                         f"1/s on the real plant) is {stable_word(_info(res, 'example', 'pi_hollot_pm', 'abscissa_real'))}"
                         f" there; its 2 % settling time is {_g(m('example', 'pi_hollot_pm', 'settling_time'))} s"
                         + (f" against the paper's optimum's {_g(m('example', 'paper_optimum', 'settling_time'))} s"
                            if has("example", "paper_optimum") else "") + ".")
            out += [text, ""]
        if has("example", "pie"):
            a = _info(res, "example", "pie", "abscissa_real")
            g = res.designs["example"]["pie"]["info"]["gains"]
            text = ("**PIE.** RFC 8033's alpha and beta come with its 15 ms target delay and 15 ms update "
                    f"period; here the round trip is {_g(op_real.R0)} s and the target q0/C = "
                    f"{_g(nom[3] / nom[1])} s. Near p0 the default PIE is the PI Kp = {_g(g['Kp'])} /packet, "
                    f"Ki = {_g(g['Ki'])} /(packet s), whose linearised loop is {stable_word(a)} (abscissa "
                    f"{_g(a)} 1/s): the queue moves between {_g(m('example', 'pie', 'q_min'))} and "
                    f"{_g(m('example', 'pie', 'q_max'))} packets after the transient, with "
                    f"{_g(m('example', 'pie', 'signal_rate'))} signals per packet.")
            if has("example", "pie_tuned"):
                at_q0 = abs(m("example", "pie_tuned", "q_p50") - nom[3]) <= 0.05 * nom[3]
                text += (" Tuned (its equivalent PI set to `pi_hollot_pm`), PIE "
                         + ("regulates at q0 after the transient" if at_q0 else
                            f"holds a median queue of {_g(m('example', 'pie_tuned', 'q_p50'))} packets")
                         + f"; from the empty queue it overshoots by {_g(m('example', 'pie_tuned', 'overshoot'))} %"
                         + (f" (Hollot's PI with the same linear part: {_g(m('example', 'pi_hollot_pm', 'overshoot'))} %)"
                            if has("example", "pi_hollot_pm") else "")
                         + ": while p is small the RFC's automatic scaling divides the adjustments by up to "
                         "2048, so p grows late.")
            out += [text, ""]
        if has("example", "red"):
            text = ("**RED** has no integral action: its queue settles where p_b(q) equals the real plant's "
                    f"equilibrium marking at that queue, median {_g(m('example', 'red', 'q_p50'))} packets after "
                    f"the transient against q0 = {_g(nom[3])} (max_p = 2 p0 puts the equilibrium at q0 only on "
                    "the nominal network it is set for).")
            out += [text, ""]
        if "flows" in res.plants:
            present = [(e, lab) for e, lab in (("optimum", "the certified optimum"),
                                                ("paper_optimum", "the paper's optimum")) if has("example", e)]
            spread = {e: m("example", e, "q_p95", "flows") - m("example", e, "q_p5", "flows") for e, _ in present}
            settled = [e for e in res.designs["example"]
                       if math.isfinite(m("example", e, "settling_time", "flows"))]
            text = (f"**The per-flow plant.** {_g(real[0])} flows with random marks keep the queue moving"
                    + (" (p5–p95 spread " + _list([f"{_g(spread[e])} packets for {lab}" for e, lab in present])
                       + ")" if present else "") + ", more than the 2 % band of 2 packets: "
                    + ("no controller settles in the 2 % sense there (`-`)" if not settled else
                       f"only {_list([ENTRIES[e].label for e in settled])} settle(s) in the 2 % sense")
                    + "; its step metrics mix the transient with the noise.")
            if len(present) == 2:
                tighter = spread["paper_optimum"] < spread["optimum"]
                text += (" The paper's point (more derivative, less integral gain) holds the per-flow queue "
                         + ("tighter" if tighter else "looser") + " than the Psi optimum.")
            out += [text, ""]
    if has("robustness", "paper_optimum"):
        nom, real = res.networks["robustness"]["nominal"], res.networks["robustness"]["real"]
        a = _info(res, "robustness", "paper_optimum", "abscissa_nominal")
        text = ("**The robustness scenario.** The paper's published gains were designed for Tp = "
                f"{_g(PAPER_TP)} s; the scenario's controller knows Tp = {_g(nom[2])} s and the network averages "
                f"Tp = {_g(real[2])} s. With those gains the linearised loop is {stable_word(a)} at the known "
                f"network (abscissa {_g(a)} 1/s): the queue stays between "
                f"{_g(m('robustness', 'paper_optimum', 'q_min'))} and {_g(m('robustness', 'paper_optimum', 'q_max'))} "
                f"packets after the transient (p5–p95: {_g(m('robustness', 'paper_optimum', 'q_p5'))}–"
                f"{_g(m('robustness', 'paper_optimum', 'q_p95'))}).")
        if has("robustness", "paper_optimum_known"):
            ak = _info(res, "robustness", "paper_optimum_known", "abscissa_nominal")
            text += (" Read as a point of the normalised plane, (r0, r1, r2) = (1.2189, 3.15, 2.246) mapped to "
                     f"gains at the known network (`paper_optimum_known`), the loop is {stable_word(ak)} (abscissa "
                     f"{_g(ak)} 1/s) and the queue stays between {_g(m('robustness', 'paper_optimum_known', 'q_min'))} "
                     f"and {_g(m('robustness', 'paper_optimum_known', 'q_max'))} packets (p5–p95: "
                     f"{_g(m('robustness', 'paper_optimum_known', 'q_p5'))}–"
                     f"{_g(m('robustness', 'paper_optimum_known', 'q_p95'))}). The paper does not say which it "
                     "simulated.")
        for opt, bnd in (("paper_optimum", "paper_boundary"), ("paper_optimum_known", "paper_boundary_known")):
            if has("robustness", opt, bnd):
                wider = (m("robustness", bnd, "q_p95") - m("robustness", bnd, "q_p5")
                         > m("robustness", opt, "q_p95") - m("robustness", opt, "q_p5"))
                text += (f" The boundary point `{bnd}`"
                         + (" (r0 raised to the stability limit at the optimum's r1, r2)" if bnd == "paper_boundary"
                            else "") + f" is {stable_word(_info(res, 'robustness', bnd, 'abscissa_real'))} at the scenario's mean "
                         "network and its queue swings " + ("wider" if wider else "no wider")
                         + f" than `{opt}`'s (p5–p95: {_g(m('robustness', bnd, 'q_p5'))}–"
                         f"{_g(m('robustness', bnd, 'q_p95'))}).")
        text += (" The extremes follow the pulses of N, Tp and C (the scenario figure): the p5–p95 range is "
                 "the steadier measure.")
        out += [text, ""]
    if has("example", "decay", "optimum"):
        info = res.designs["example"]["decay"]["info"]
        plain_a = _info(res, "example", "optimum", "abscissa_real")
        text = (f"**The decay-constrained design.** A decay rate on the design network alone does not "
                "lower the overshoot on the real plant: the design's roots move left mainly by giving up "
                "derivative gain, and on the real plant (a longer round trip) the dominant pair is then less "
                "damped (docs/tuning.md, section 15, measured for sigma up to 1.5). The `decay` controller "
                f"asks for sigma = {_g(info.get('sigma'))} 1/s on the design network *and* on the real plant "
                f"with the same gains; its real-plant abscissa is {_g(info.get('abscissa_real'))} 1/s against "
                f"the plain optimum's {_g(plain_a)} 1/s. Overshoot, decay versus plain optimum: "
                + _list([f"{_g(m('example', 'decay', 'overshoot', p))} % vs "
                         f"{_g(m('example', 'optimum', 'overshoot', p))} % ({p})" for p in res.plants])
                + "; 2 % settling on the fluid plant: "
                f"{_g(m('example', 'decay', 'settling_time', 'fluid'))} s vs "
                f"{_g(m('example', 'optimum', 'settling_time', 'fluid'))} s. The price is Psi "
                f"{_g(info.get('design_psi'))} against the optimum's "
                f"{_g(_info(res, 'example', 'optimum', 'design_psi'))}; and the decay rate is certified on "
                "the two networks named, not on those between them.")
        out += [text, ""]
    out += _hold_discussion(res)
    if "packet" in res.plants and "example" in res.cases:
        ex = [e for e in ("optimum", "paper_optimum") if has("example", e)]
        rises = [m("example", e, "rise_time", "packet") for e in res.designs["example"]]
        rises = [r for r in rises if math.isfinite(r)]
        taus = {c: _kendall(res, c, "fluid", "packet")[0] for c in res.cases if "fluid" in res.plants}
        text = ("**The packet-level plant** (ns-3, TCP NewReno with ECN; docs/plant.md). Its flows start in "
                "slow start, doubling their windows every round trip instead of adding a packet, so "
                + (f"the queue reaches q0 sooner (rise times {_g(min(rises))}–{_g(max(rises))} s) and " if rises else "")
                + "the start overshoots more than on the models, by how much still depending on the law: "
                + _list([f"{_g(m('example', e, 'overshoot', 'packet'))} % for {ENTRIES[e].label}" for e in ex])
                + (" (fluid plant: " + _list([f"{_g(m('example', e, 'overshoot', 'fluid'))} %" for e in ex])
                   + ")" if "fluid" in res.plants else "")
                + ". After the transient "
                + _list([f"{ENTRIES[e].label} holds the median queue at {_g(m('example', e, 'q_p50', 'packet'))} "
                         f"packets (p5–p95 {_g(m('example', e, 'q_p5', 'packet'))}–"
                         f"{_g(m('example', e, 'q_p95', 'packet'))})" for e in ex])
                + (". Whether the ranking of the laws by ISE carries over to real TCP: Kendall's tau between "
                   "the fluid and the packet plant " + _list([f"{fmt(t, '.3f')} ({c})" for c, t in taus.items()])
                   + " (the claims above)" if taus else "")
                + ".")
        if "flows" in res.plants:
            tf = {c: _kendall(res, c, "fluid", "flows")[0] for c in taus}
            closer = [c for c in taus if tf[c] > taus[c]]
            text += (" The per-flow model (no slow start, no packet-level bursts) ranks the laws "
                     + ("closer to the fluid ranking in " + _list(closer) if closer else
                        "no closer to the fluid ranking")
                     + " (tau " + _list([f"{fmt(tf[c], '.3f')} ({c})" for c in tf]) + ").")
        text += (" Part of the packet plant's ISE is the slow-start overshoot of the start, which no law "
                 "controls; [docs/validation.md](validation.md) compares the three plant models in "
                 "steady state.")
        out += [text, ""]
    if "packet" not in res.plants:
        out += ["**The packet-level plant** was not run in this install (see *What was run*): whether the "
                "ranking of the laws holds there is open until the command is rerun with it. Between the "
                "fluid and the per-flow plants the ranking by ISE is compared in the claims above "
                "(Kendall's tau).", ""]
    return out


def _hold_text(res: CompareResult) -> list[str]:
    """Why the robustness scenario is also run as a physical case: its random values held longer, Tp
    slewing, the senders' timer as Linux's (the numbers from the scenario itself,
    :func:`aqm_plant.scenarios.churn`, averaged over the seeds)."""
    fast, slow = res.scenarios.get("robustness"), res.scenarios.get("robustness_slow")
    if not slow:
        return []
    N, C, Tp = res.networks["robustness_slow"]["real"]
    R0 = res.networks["robustness_slow"]["nominal"][3] / C + Tp
    text = ("**Why a physical case.** The paper does not say how often its random N, C and Tp change; "
            f"its figures were made with Simulink's Random Number block, whose sample time is "
            f"{_g(fast['hold'] if fast else 0.1)} s, and the `robustness` case holds each draw that long, Tp "
            "jumping to each new value. In the fluid model that is harmless: N is a real number, a change of "
            "N a change of the arrival rate. Where the flows are TCP connections (the per-flow and packet "
            "plants) every change of N starts or resets connections")
    if fast:
        text += (f": at {_g(fast['hold'])} s, {_g(fast['flow_starts'])} connections start and "
                 f"{_g(fast['flow_stops'])} are reset every second, the median flow started lives "
                 f"{_g(fast['median_flow_life'])} s, {_g(fast['median_flow_life'] / R0, '.2g')} of a round trip "
                 f"(R0 = q0/C + Tp = {_g(R0)} s at the scenario's means), and Tp jumps "
                 f"{_g(fast['Tp_changes'])} times a second, by up to {_g(fast['Tp_rate_max'] * 0.01)} s at once")
    text += (". A flow that lives less than a round trip never leaves slow start: it cannot fill the link, "
             "whatever the AQM does, and its handshakes and resets are packets the queue counts; a jump of Tp "
             "beyond the senders' retransmission timers makes every flow time out at once. The physical case "
             f"(`robustness_slow`) holds every draw {_g(slow['hold'])} s: {_g(slow['flow_starts'])} connections "
             f"start and {_g(slow['flow_stops'])} are reset per second, the median flow started lives "
             f"{_g(slow['median_flow_life'])} s ({_g(slow['median_flow_life'] / R0, '.2g')} round trips), and "
             f"each {_g(slow['pulse_period'] * slow['duty'])} s that a pulse of N or Tp is on or off still holds "
             f"{_g(slow['pulse_period'] * slow['duty'] / slow['hold'], '.2g')} draws")
    if slow.get("Tp_slew"):
        text += (f"; Tp moves towards each new value at most {_g(slow['Tp_slew'])} s per second "
                 f"({_g(slow['Tp_slew'] * R0, '.2g')} s within a round trip, {_g(100 * slow['Tp_slew'], '.2g')} % of "
                 "R0: the senders' RTT estimators follow it), a route that changes no faster than a round trip")
    if slow.get("rto") == "linux":
        text += ("; and the senders' retransmission timer is Linux's, RTO = SRTT + max(200 ms, 4 RTTVAR) "
                 f"(`packet_rto: linux`): ns-3's default one (RFC 6298 with a 1 ms clock, at least 1 s) fires "
                 f"spuriously at round trips above its 1 s floor (R0 = {_g(R0)} s here) even on a constant "
                 "network, because the RTT sample of every ack keeps its RTTVAR far below the queue's swings "
                 "([docs/plant.md](plant.md) measures it on the scenario's mean network)")
    text += (". The controllers are the robustness scenario's (a design does not know these); "
             "`robust_resample_period`, `robust_Tp_slew` and `packet_rto` set them (docs/plant.md).")
    return [text]


def _hold_discussion(res: CompareResult) -> list[str]:
    """The two hold times side by side on the connection-level plants, from the tables."""
    if not {"robustness", "robustness_slow"} <= set(res.cases):
        return []
    plants = [p for p in ("packet", "flows") if p in res.plants]
    if not plants:
        return []
    hf, hs = res.scenarios["robustness"]["hold"], res.scenarios["robustness_slow"]["hold"]

    def best(case: str, plant: str) -> str | None:
        vals = {e: _m(res, case, e, plant, "ise_after") for e in res.designs.get(case, {})}
        vals = {e: v for e, v in vals.items() if math.isfinite(v)}
        return min(vals, key=vals.get) if vals else None

    parts, wider = [], []
    for p in plants:
        bits = []
        for e in ("packet", "optimum", "paper_optimum_known", "red"):
            if e in res.designs.get("robustness_slow", {}) and e in res.designs.get("robustness", {}):
                v = {k: (_m(res, "robustness_slow", e, p, k), _m(res, "robustness", e, p, k))
                     for k in ("q_p50", "q_p5", "q_p95", "utilisation", "timeouts")}
                wider.append(v["q_p95"][0] - v["q_p5"][0] > v["q_p95"][1] - v["q_p5"][1])
                bits.append(f"{ENTRIES[e].label}: median queue {_g(v['q_p50'][0])} ({_g(v['q_p50'][1])}) packets, "
                            f"p5–p95 {_g(v['q_p5'][0])}–{_g(v['q_p95'][0])} ({_g(v['q_p5'][1])}–"
                            f"{_g(v['q_p95'][1])}), utilisation {_g(v['utilisation'][0], '.3f')} "
                            f"({_g(v['utilisation'][1], '.3f')}), timeouts {_g(v['timeouts'][0])} "
                            f"({_g(v['timeouts'][1])})")
        text = f"on the {p} plant, " + "; ".join(bits) if bits else f"on the {p} plant"
        b_slow, b_fast = best("robustness_slow", p), best("robustness", p)
        if b_slow and b_fast:
            text += (f"; the lowest ISE after the transient of the controllers run: {ENTRIES[b_slow].label} "
                     f"({ENTRIES[b_fast].label})")
        parts.append(text)
    text = (f"**The two cases.** Each value in the physical case (held {_g(hs)} s), in brackets the default "
            f"case (held {_g(hf)} s): " + "; ".join(parts) + ".")
    if wider and all(wider):
        text += (f" The queue's p5–p95 range is wider at {_g(hs)} s for every one of these: a draw held "
                 "longer is a disturbance inside the loop's band, where a draw held 0.1 s is one the "
                 "plant averages out.")
    return [text, ""]


def _baselines_section(res: CompareResult) -> list[str]:
    from aqm_tuner.baseline_designs import HOLLOT_EXAMPLE, hollot_pi

    ex = hollot_pi(*HOLLOT_EXAMPLE)
    a, b = ex.coefficients(1 / 160)
    out = ["## How the controllers are built", ""]
    out.append(
        "The rules are `aqm_tuner/baseline_designs.py` (pure; unit tests in "
        "`src/aqm_tuner/test/test_baseline_designs.py` against values derived by hand); each takes the "
        "network the controller knows (the case's tuner section) and returns controller parameters. "
        "The design tables above give each controller's gains, its rule, and the spectral abscissa "
        "of the tuner's linearised loop (derived coefficients, the 10 ms digital loop) at those gains "
        "on the nominal network and on the real one (the example's plant; the scenario's means); "
        "a positive abscissa is a linearly unstable loop.")
    out.append("")
    out.append(
        "**Hollot et al.'s PI** (INFOCOM 2001). Without the queue-delay term of the round trip the "
        "linearised plant is P(s) = (C²/2N) e^{-sR0} / ((s + 2N/(R0²C))(s + 1/R0)). The PI "
        "C(s) = K_PI (s/z + 1)/s puts its zero on the TCP pole, z = 2N/(R0²C), which leaves "
        "L(s) = K_PI ((R0C)³/4N²) e^{-sR0} / (s (R0 s + 1)); K_PI sets the gain crossover ω_g: "
        "K_PI = ω_g √((ω_g R0)² + 1) · 4N²/(R0C)³, phase margin 90° − atan(ω_g R0) − ω_g R0. "
        f"The published example (N = 60, C = 3750 packets/s, Tp = 0.2 s, q0 = 175) crosses over at "
        f"the TCP pole itself: z = ω_g = {ex.z:.4f} rad/s, K_PI = {ex.K_PI:.4e} (published "
        f"9.64e-6 with z = 0.53: their R+ = 0.2467 s gives 9.6426e-6), phase margin "
        f"{ex.phase_margin:.1f}°; Kp = K_PI/z, Ki = K_PI; at 160 Hz the bilinear rule gives "
        f"a = {a:.4e}, b = {b:.4e}, and from the printed K_PI and z exactly the published "
        "a = 1.822e-5, b = 1.816e-5 (test). `pi_hollot` applies the rule as published (ω_g at the "
        "TCP pole); `pi_hollot_pm` chooses ω_g for the published design's phase margin "
        f"({ex.phase_margin:.1f}°), i.e. its normalised crossover ω_g R0 = {ex.omega_g * ex.R0:.4f}. "
        "Both start from p = 0, as Hollot et al.'s implementation does, at the controller's 10 ms "
        "sample period.")
    out.append("")
    out.append(
        "**PIE** (RFC 8033). Every T_UPDATE, drop_prob += [α(τ − τ_ref) + β(τ − τ_old)]/s(p) with "
        "τ = q/C and s(p) the RFC's scaling divisor (2048 below p = 1e-6 ... 1 above 0.1). Summed over "
        "updates near p0 this is the PI on the queue Kp = β/(s(p0) C), Ki = α/(s(p0) T_UPDATE C). "
        "`pie`: the RFC's α = 0.125, β = 1.25 Hz, T_UPDATE = 15 ms, burst allowance 150 ms, target "
        "τ_ref = q0/C. `pie_tuned`: the stated rule is α, β such that this equivalent PI at the "
        "nominal network's p0 is `pi_hollot_pm` (α = Ki s(p0) T_UPDATE C, β = Kp s(p0) C), with the "
        "automatic scaling kept, so that the two differ only by PIE's own mechanisms (the update "
        "timer, the scaling away from p0, the burst allowance, the small-queue safeguards); the "
        "Hollot rule with the published margin is the PI rule here that holds on the real plant.")
    out.append("")
    out.append(
        "**RED**: min_th = q0/2, max_th = 3q0/2, max_p = 2 p0 (p0 = 2/W0² of the nominal network), "
        "w_q = 0.002 per packet, gentle; then p_b(q0) = p0: RED's equilibrium is q0 on the network "
        "it is set for. **The paper's points**: its published gains (`paper_optimum`, `paper_remark`); "
        "`paper_boundary`: r1 = 3.15, r2 = 2.246 and r0 raised to the stability boundary (bisection "
        "of the tuner's stability test) on the loop that runs at the paper's nominal network, the "
        "paper not giving its boundary point's values; in the robustness case also the optimum's "
        "normalised point and that boundary at the network the controller knows (`*_known`). "
        "**The tuner's designs**: `optimum`, `optimum_paper` are `aqm design` for the case's tuner "
        "section (derived / the paper's coefficients); `robust` minimises the worst-case Psi over "
        "the vertices of a box of networks (the example: from the nominal to the real values; the "
        "scenario: mean − 2 std to mean + pulse + 2 std of each quantity); `decay` (the example "
        "only) minimises Psi with every root left of Re s = −σ on the network the tuner designs for "
        "and, with the same gains, on the real plant (`aqm design --decay σ --decay-network N,C,Tp`), "
        "σ = 0.6 1/s unless `--decay` gives it (0.65 is the largest 0.05 step both reach; "
        "docs/tuning.md, section 15). Every PID "
        "gets p_ff = p0, q_ref = q0 and the tuner's derivative filter, as the tuner pushes them.")
    return out + [""]


RUNNING_TEXT = """## Running a sweep elsewhere

Every cell is a pure function of a JSON spec (`aqm_bringup/runner.py`): the *design* cell
(`aqm_bringup.compare:design_cell`: a case's values and a controller name -> the controller's
parameter values) and the *loop* cell (`aqm_bringup.loop_cells:loop_cell`: the three nodes' values
-> the closed loop in-process, `PlantSimulator.run` with `make_law`, the same trajectory as
`aqm simulate` bit for bit -> metrics and a decimated trajectory). `run_cells(fn, specs,
executor=..., cache=CellCache(dir))` runs them on an `Executor`: `LocalExecutor(workers)`
(local processes; 1: in this process) or `DaskExecutor(address)`; both call the same
function on the same spec, and give identical results (tested with a local Dask cluster).
For a cluster, install this project on every worker (same versions), start a scheduler and
workers with the `distributed` package's commands (`dask scheduler`, `dask worker
tcp://HOST:8786`), and pass `--scheduler tcp://HOST:8786`. A failed cell is listed with its
error (the command exits with status 1) and is computed again on the next run.
"""


METRICS_TEXT = """## Metrics

Per run (`aqm_bringup/loop_cells.py`: `run_metrics`, on top of `aqm_bringup/metrics.py`), against
the set point q0 = 100 packets: rise time 10 % -> 90 % of the step from the empty queue [s];
2 % settling time, the first time after which |q − q0| stays within 2 packets (`-` if it never
does, or only in the last quarter of the run); overshoot [% of the step]; ISE, the integral of
(q − q0)² over the whole run [packets² s]. After the transient (a fixed time, the same for every
controller): the ISE over that part of the run alone [packets² s] (the start from the empty queue
is slow start on the packet plant, which no law controls), the queue's p5/p50/p95 [packets], the median queueing delay q/C(t) [s], the mean
utilisation, the congestion signals (marks + drops) per packet arriving at the queue (the
per-flow and packet plants count marks, the fluid model's marks are ∫ p·arrival dt); drops over
the run; retransmission timeouts where the plant reports them (`-`: the fluid and per-flow
models have none).
"""


def document(res: CompareResult, *, figures: Sequence[str], command: str, versions: dict,
             claims: Sequence[Claim]) -> str:
    """The whole of docs/results.md as text."""
    names = {"fluid": "fluid", "flows": "per-flow", "packet": "packet-level"}
    plants = _list([names.get(p, p) for p in res.plants])
    out = [f"# Results: the paper's comparison on the {plants} plant{'s' if len(res.plants) > 1 else ''}",
           "",
           "*Generated by `aqm compare` (`src/aqm_bringup/aqm_bringup/compare.py`); do not edit by hand, "
           "rerun the command.* To regenerate it with every controller and plant model the install "
           "can build and run (the packet-level plant and the decay-constrained design included, "
           "once they are installed), from the repository root:",
           "",
           f"    {REGENERATE}",
           "",
           "Finished cells are kept in `results/compare/cells` (keyed by the cell and the code): an "
           "interrupted run resumes, and adding a plant or a controller computes only the new cells. "
           "`--scheduler tcp://HOST:8786` runs the cells on a Dask cluster instead of the local cores.",
           ""]
    if "linux" not in res.plants:
        out += ["The Linux plant (the kernel's TCP in real time, never a default: a 100 s cell takes "
                "100 s) has a document of its own, [results_linux.md](results_linux.md): the paper's "
                "example on it, `aqm compare --plants linux --cases example --doc docs/results_linux.md "
                "--figures docs/figures/linux`.", ""]
    out += _run_section(res, command, versions)
    out += ["## The paper's claims", "",
            "| claim | verdict | measured |", "|---|---|---|"]
    out += [f"| {c.claim} | **{c.verdict}** | {c.evidence} |" for c in claims]
    out.append("")
    figs = {f.rsplit("/", 1)[-1]: f for f in figures}
    for case in res.cases:
        title = {"example": "The paper's example", "robustness": "The robustness scenario",
                 "robustness_slow": "The robustness scenario, the physical case",
                 "steps": "The step scenario: self-tuning (issue 17)"}.get(case, case)
        out += [f"## {title}", "", CASES[case].title[0].upper() + CASES[case].title[1:] + ".", ""]
        if case == "robustness_slow":
            out += _hold_text(res) + [""]
        out += ["Controllers (gains in 1/packet, 1/(packet s), s/packet):", "", design_table(res, case), "",
                "Closed loop (mean ± spread over the seeds):", "", results_table(res, case), ""]
        if CASES[case].kind == "steps":
            out += steps_section(res, case)
        elif CASES[case].kind == "robustness":
            out += robustness_section(res, case)
        names = (["results_step.png"] if case == "example" else [f"results_{case}.png"]
                 if CASES[case].kind == "steps"
                 else [f"results_robustness{_suffix(case)}.png", f"results_scenario{_suffix(case)}.png"])
        for n in names:
            if n in figs:
                out += [f"![{n}]({figs[n]})", ""]
    out += _discussion(res)
    out += _baselines_section(res)
    out.append(METRICS_TEXT)
    out.append(RUNNING_TEXT)
    if res.failures:
        out += ["## Failed cells", ""] + [f"- {f['cell']}: {f['error']}" for f in res.failures] + [""]
    return "\n".join(out)
