"""Summary, figures and report of a sweep, from its results table (also ``jaxdmpc plot DIR``).

* success rate over mu x push amplitude, one heatmap per planner (``success_<planner>.png``);
* mu_min against push amplitude per planner (``mu_min.png``): the lowest floor friction of
  the grid from which every higher one succeeds (:func:`jaxdmpc.sweep.success`: no fall or
  stop, no loaded sole slipping more than ``SLIP_LIMIT``, every signal finite, no failed
  controller call);
* the distribution of max nu per planner (``nu_max_hist.png``);
* CoP tracking error in the critical windows against push amplitude (``cop_vs_push.png``);
* the horizon study (``horizons.png``) when the sweep has an ``n_s`` or ``n_t`` axis.
"""

from __future__ import annotations

import json
import os
from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .linalg import matmul_precision  # noqa: E402
from .metrics import fmt  # noqa: E402
from .planners import file_stem  # noqa: E402
from .plotting import save  # noqa: E402

PAPER = {"mu_min": {"dmpc": 0.25, "zmp_preview": 0.34}, "horizon": "n_t = n_s = 0.25 s best"}


def _by(table, *keys):
    out = defaultdict(list)
    for r in table:
        out[tuple(r.get(k) for k in keys)].append(r)
    return out


# the share of a walk's control steps in which the ADMM whole-body QP may miss wbc.admm_tol
# before the report warns: the main job's pushed walks miss it in 1 of 3400, the walks that
# succeed in the ADMM sweep (configs/sweeps/wbc_admm_cpu.toml) in 0-2 (2026-12-17)
ADMM_NOT_CONVERGED_SHARE = 0.01
MAX_LEVELS = 10  # an axis with more distinct values (a random draw) is shown in this many bins


def binned(table, key: str, random_axes=(), max_levels: int = MAX_LEVELS) -> list[dict]:
    """``table`` with ``key`` replaced by the centre of one of ``max_levels`` equal-width bins
    when ``key`` is a random axis (in ``random_axes``) with more distinct values than that
    (100 draws of the push amplitude would make 100 columns of one rollout each per
    friction); unchanged otherwise (a grid axis keeps its levels, however many)."""
    if key not in random_axes:
        return table
    vals = sorted({r[key] for r in table if r.get(key) not in (None, "")})
    if len(vals) <= max_levels:
        return table
    lo, hi = float(vals[0]), float(vals[-1])
    width = (hi - lo) / max_levels

    def centre(v):
        i = min(int((float(v) - lo) / width), max_levels - 1)
        return round(lo + (i + 0.5) * width, 6)

    return [{**r, key: centre(r[key])} if r.get(key) not in (None, "") else r for r in table]


def mu_min(table, random_axes=()) -> dict:
    """{planner: {amplitude: mu_min or None}} (None: no friction of the grid is enough).

    A random amplitude axis of more than ``MAX_LEVELS`` draws is binned
    (:func:`binned`) and mu_min is the lowest sampled friction of the bin from which every
    higher sampled one succeeds."""
    res: dict = {}
    for (planner, amp), rows in sorted(
        _by(binned(table, "push_amplitude", random_axes), "planner", "push_amplitude").items(),
        key=lambda kv: (str(kv[0][0]), kv[0][1] or 0),
    ):
        by_mu = _by(rows, "mu")
        mus = sorted(m for (m,) in by_mu if m is not None)
        ok = {m: all(r["success"] > 0.5 for r in by_mu[(m,)]) for m in mus}
        best = None
        for m in reversed(mus):
            if not ok[m]:
                break
            best = m
        res.setdefault(str(planner), {})[str(amp)] = best
    return res


def mu_min_spread(table, random_axes=()) -> dict | None:
    """{planner: {amplitude: {"min", "max", "replicates", "none"}}}: mu_min of each
    ``push_jitter`` replicate (:func:`mu_min` over that replicate's rows; a replicate that no
    friction of the grid holds counts in ``none``, and "min" / "max" are over the others,
    None if none has one); None when the table has no push_jitter axis.

    The grid's mu_min (:func:`mu_min`, every replicate together) is the conservative figure:
    the lowest friction from which every replicate succeeds, the spread's "max" whenever no
    replicate has ``none``. The spread is its error bar: one grid step or more says the
    figure rests on walks on the edge of sliding, which float-level changes flip."""
    # binned over the whole table first: every replicate's amplitudes fall in the same bins
    table = binned(table, "push_amplitude", random_axes)
    jit = [r for r in table if r.get("push_jitter") not in (None, "")]
    if not jit:
        return None
    per: dict = {}
    for (_j,), rows in _by(jit, "push_jitter").items():
        for p, d in mu_min(rows).items():
            for a, v in d.items():
                per.setdefault(p, {}).setdefault(a, []).append(v)
    out: dict = {}
    for p, d in per.items():
        for a, vals in d.items():
            got = [v for v in vals if v is not None]
            out.setdefault(p, {})[a] = {
                "min": min(got) if got else None,
                "max": max(got) if got else None,
                "replicates": len(vals),
                "none": len(vals) - len(got),
            }
    return out


def format_spread(s: dict, lowest=None) -> str:
    """A :func:`mu_min_spread` cell: "0.300 to 0.350 (5)", "0.300 (5)" when every replicate
    agrees, "<= 0.250 to 0.300 (5)" where the lowest replicate's is the grid's lowest friction
    (an upper bound, :func:`format_mu_min`), with "+k none" for replicates that no friction of
    the grid holds."""
    if s["min"] is None:
        text = "none"
    elif s["min"] == s["max"]:
        text = format_mu_min(s["min"], lowest)
    else:
        text = f"{format_mu_min(s['min'], lowest)} to {s['max']:.3f}"
    none = f" +{s['none']} none" if s["none"] and s["min"] is not None else ""
    return f"{text}{none} ({s['replicates']})"


def format_mu_min(v, lowest=None) -> str:
    """A mu_min cell as the report (and ``jaxdmpc sweep``'s console line) prints it: "none",
    or three decimals (a linspace friction reads 0.400, not 0.39999999999999997), with "<= "
    where the grid's lowest friction ``lowest`` already succeeds (an upper bound)."""
    if v is None:
        return "none"
    return f"<= {v:.3f}" if lowest is not None and v <= lowest else f"{v:.3f}"


def _measured(rows, key) -> list[float]:
    """``key``'s values over the rows that have it (NaN: not measured, e.g. a critical-window
    metric of a walk without a push)."""
    vals = [float(r[key]) for r in rows if r.get(key) not in (None, "")]
    return [v for v in vals if np.isfinite(v)]


def _median(rows, key):
    """Median of ``key`` over the rows that have it (:func:`_measured`), None if none has."""
    vals = _measured(rows, key)
    return float(np.median(vals)) if vals else None


def _mean(rows, pred) -> float:
    return float(np.mean([bool(pred(r)) for r in rows])) if rows else float("nan")


def _axis_text(name, values, max_levels: int = MAX_LEVELS) -> str:
    if len(values) <= max_levels or not all(isinstance(v, int | float) for v in values):
        return f"{name} = {[round(v, 6) if isinstance(v, float) else v for v in values]}"
    return f"{name} = {len(values)} values in [{min(values):.4g}, {max(values):.4g}]"


def _cell(r) -> tuple:
    """The walk's values of the array axes (one floor, one push), shared by the planners and
    horizon groups of a sweep: rows of one cell are the same walk under other controllers."""
    from .sweep import ARRAY_AXES

    return tuple(r.get(k) for k in ARRAY_AXES)


def _stood(r) -> bool:
    """Neither fell nor stopped, and its controllers held (:func:`jaxdmpc.sweep.
    controller_failed`): a walk whose planner returned NaN stands because the loop held the
    robot in place, and its tracking and nu are the hold's, not the controller's."""
    from .sweep import controller_failed

    stood = float(r["fallen"]) < 0.5 and float(r.get("stopped", 0) or 0) < 0.5
    return stood and not controller_failed(r)


def stood_cells(rows) -> set:
    """The cells (:func:`_cell`) where every one of ``rows`` neither fell nor stopped and
    had no controller failure (:func:`_stood`).

    A figure compared between controllers is taken over these only: over each controller's
    own standing walks, one that falls on the hardest pushes would drop its worst cases and
    look better than one that holds them (a 33 % fall rate reading as the best tracking)."""
    ok: dict = {}
    for r in rows:
        c = _cell(r)
        ok[c] = ok.get(c, True) and _stood(r)
    return {c for c, v in ok.items() if v}


# Within this share of the floor's mu, a walk's max nu is at the friction cone's cap: in MJX
# the measured nu cannot exceed mu (jaxdmpc.metrics), so there it says mu, not the demand.
NU_CAPPED_SHARE = 0.99


def nu_rows(table, random_axes=()) -> tuple[list, float | None]:
    """(the rows at the grid's highest floor friction, that friction or None): max nu is
    compared there, where the cone caps it least (pooled over a friction grid, the rows
    below a planner's demand read nu = mu and the median says the grid). A random friction
    axis of more than ``MAX_LEVELS`` draws: its top bin (:func:`binned`)."""
    levels = binned(table, "mu", random_axes)
    mus = [r.get("mu") for r in levels if r.get("mu") not in (None, "")]
    if not mus:
        return list(table), None
    top = max(float(m) for m in mus)
    return [r for r, b in zip(table, levels, strict=True) if b.get("mu") == top], top


def per_planner(table, random_axes=()) -> dict:
    """{planner: success, fall, stop and controller-failure rates
    (:func:`jaxdmpc.sweep.controller_failed`), max nu, the critical CoP RMS, WBC health}.

    The critical CoP RMS median is over the walks of the cells where every planner and
    horizon group of the table stood (:func:`stood_cells`; ``cop_rms_critical_walks`` of
    them have a critical window, i.e. a push); max nu's median over those walks at the
    highest floor friction (:func:`nu_rows`, ``nu_mu``; a falling robot drags its soles at
    the cap), with the share of them at the cone's cap (``nu_max_capped_share``,
    :data:`NU_CAPPED_SHARE`)."""
    from .sweep import controller_failed

    stood = stood_cells(table)
    nu_all, nu_mu = nu_rows(table, random_axes)
    per = {}
    for (planner,), rows in _by(table, "planner").items():
        matched = [r for r in rows if _cell(r) in stood]
        at_top = [r for r in nu_all if r["planner"] == planner and _cell(r) in stood]
        capped = [
            r
            for r in at_top
            if r.get("mu") not in (None, "")
            and np.isfinite(float(r["nu_max"]))
            and float(r["nu_max"]) >= NU_CAPPED_SHARE * float(r["mu"])
        ]
        per[str(planner)] = {
            "rollouts": len(rows),
            "success_rate": _mean(rows, lambda r: r["success"] > 0.5),
            "fall_rate": _mean(rows, lambda r: r["fallen"] > 0.5),
            "stop_rate": _mean(rows, lambda r: r.get("stopped", 0) > 0.5),
            "controller_failure_rate": _mean(rows, controller_failed),
            "nu_max_median": _median(at_top, "nu_max"),
            "nu_mu": nu_mu,
            "nu_max_capped_share": len(capped) / len(at_top) if at_top else None,
            "cop_rms_critical_median": _median(matched, "cop_rms_critical"),
            "cop_rms_critical_walks": len(_measured(matched, "cop_rms_critical")),
            # the whole-body QP's health: on a sound setup a walk that succeeds has none
            # (a float32 product on TF32 made them thousands, jaxdmpc.linalg.true_float32)
            "wbc_not_converged_steps_median": _median(rows, "wbc_not_converged_steps"),
            "wbc_failed_steps_median": _median(rows, "wbc_failed_steps"),
        }
    return per


def summarise(sw, table, wall: float, n_dev: int, chunk: int, ledger=None, resumed_from=0) -> dict:
    """``wall``: this call's time; ``ledger``: {"compute_s", "computed"} over every call of the
    sweep (a resumed sweep adds to its checkpoint's), from which the throughput is taken."""
    import jax

    n = len(table)
    per = per_planner(table, sw.random_axes)
    ledger = ledger or {"compute_s": wall, "computed": n}
    comp_s, computed = float(ledger["compute_s"]), int(ledger["computed"])
    duration = sw.base.scenario.resolved_duration(sw.base.walk)
    return {
        "name": sw.name,
        "hash": sw.hash,
        "rollouts": n,
        "axes": {k: list(v) for k, v in sw.axes.items()},
        "wall_time_s": wall,
        "resumed_from": int(resumed_from),
        "compute_time_s": comp_s,
        "rollouts_computed": computed,
        "rollouts_per_s": computed / comp_s if comp_s > 0 and computed else None,
        "devices": n_dev,
        "device_kind": jax.devices()[0].device_kind,
        "matmul_precision": matmul_precision(),
        "chunk": chunk,
        "duration_s": duration,
        "wbc_solver": sw.base.wbc.solver,
        "control_steps": round(duration / sw.base.sim.physics_dt),
        "per_planner": per,
        "mu_min": mu_min(table, sw.random_axes) if "mu" in sw.axes else None,
        "mu_min_spread": mu_min_spread(table, sw.random_axes) if "mu" in sw.axes else None,
        "random_axes": list(sw.random_axes),
        "paper": PAPER,
    }


def figures(out_dir: str, table, random_axes=()) -> list[str]:
    paths = []
    planners = sorted({str(r["planner"]) for r in table})
    table_b = binned(binned(table, "mu", random_axes), "push_amplitude", random_axes)
    mus = sorted({r["mu"] for r in table_b if r.get("mu") not in (None, "")})
    amps = sorted(
        {r["push_amplitude"] for r in table_b if r.get("push_amplitude") not in (None, "")}
    )
    if mus and amps:
        for p in planners:
            grid = np.full((len(amps), len(mus)), np.nan)
            for (mu, a), rows in _by(
                [r for r in table_b if str(r["planner"]) == p], "mu", "push_amplitude"
            ).items():
                grid[amps.index(a), mus.index(mu)] = np.mean([r["success"] for r in rows])
            fig, ax = plt.subplots(figsize=(6, 3.6))
            im = ax.imshow(
                grid,
                origin="lower",
                aspect="auto",
                vmin=0,
                vmax=1,
                cmap="RdYlGn",
                extent=(-0.5, len(mus) - 0.5, -0.5, len(amps) - 0.5),
            )
            ax.set_xticks(range(len(mus)), [f"{m:.2f}" for m in mus], rotation=45, fontsize=7)
            ax.set_yticks(range(len(amps)), [f"{a:g}" for a in amps], fontsize=7)
            ax.set_xlabel("floor friction mu")
            ax.set_ylabel("push amplitude")
            ax.set_title(f"success rate, {p}")
            fig.colorbar(im, ax=ax)
            paths.append(save(fig, os.path.join(out_dir, f"success_{file_stem(p)}.png")))
        mm = mu_min(table, random_axes)
        spread = mu_min_spread(table, random_axes) or {}
        fig, ax = plt.subplots(figsize=(6, 3.4))
        # with replicates, each planner's points set a little apart, so that bars do not hide
        # one another
        span = (max(amps) - min(amps)) or 1.0
        for i, p in enumerate(planners):
            dx = 0.015 * span * (i - (len(planners) - 1) / 2) if spread else 0.0
            xs = [float(a) + dx for a in mm.get(p, {})]
            ys = [np.nan if v is None else v for v in mm.get(p, {}).values()]
            (line,) = ax.plot(xs, ys, "o-", label=p)
            cells = spread.get(p, {})
            bars = [(float(a) + dx, c["min"], c["max"]) for a, c in cells.items() if c["min"]]
            if bars:  # the replicates' range: the error bar of the conservative figure
                ax.vlines(*zip(*bars, strict=True), color=line.get_color(), lw=4, alpha=0.35)
            # replicates that no friction holds: the conservative figure is none (no point);
            # an open triangle on the bar's top says the bar leaves them out
            tops = [(float(a) + dx, c["max"]) for a, c in cells.items() if c["min"] and c["none"]]
            if tops:
                ax.plot(*zip(*tops, strict=True), "^", mfc="none", color=line.get_color(), ms=8)
        ax.set_xlabel("push amplitude")
        ax.set_ylabel("mu_min")
        ax.legend(fontsize=8)
        title = "lowest floor friction from which the walk succeeds"
        if spread:
            title += "\n(bars: push_jitter replicates' mu_min; open triangle: some hold on none)"
        ax.set_title(title, fontsize=10 if spread else None)
        paths.append(save(fig, os.path.join(out_dir, "mu_min.png")))
    fig, ax = plt.subplots(figsize=(6, 3.4))
    nu_table, nu_mu = nu_rows(table, random_axes)
    for p in planners:
        vals = [float(r["nu_max"]) for r in nu_table if str(r["planner"]) == p]
        vals = [v for v in vals if np.isfinite(v)]  # NaN: a rollout with non-finite signals
        if vals:
            ax.hist(vals, bins=20, alpha=0.5, label=p)
    if nu_mu is not None:
        ax.axvline(nu_mu, color="k", lw=0.8, ls="--", label=f"floor mu (the cap), {nu_mu:.3g}")
    where = "" if nu_mu is None else f", walks at the grid's highest mu = {nu_mu:.3g}"
    ax.set_xlabel(f"max required friction nu{where}")
    ax.set_ylabel("rollouts")
    ax.legend(fontsize=8)
    paths.append(save(fig, os.path.join(out_dir, "nu_max_hist.png")))
    if amps:
        fig, ax = plt.subplots(figsize=(6, 3.4))
        stood = stood_cells(table)  # the pushes every planner withstood (cells of table)
        for p in planners:
            by = _by(
                [
                    rb
                    for r, rb in zip(table, table_b, strict=True)
                    if str(r["planner"]) == p and _cell(r) in stood
                ],
                "push_amplitude",
            )
            xs = sorted(a for (a,) in by)
            ys = [_median(by[(a,)], "cop_rms_critical") for a in xs]
            keep = [(x, 1e3 * y) for x, y in zip(xs, ys, strict=True) if y is not None]
            if keep:  # unpushed walks have no critical window: no point
                ax.plot(*zip(*keep, strict=True), "o-", label=p)
        ax.set_xlabel("push amplitude")
        ax.set_ylabel("CoP RMS error, critical windows (mm)")
        ax.set_title("median over the walks every planner kept standing", fontsize=8)
        ax.legend(fontsize=8)
        paths.append(save(fig, os.path.join(out_dir, "cop_vs_push.png")))
    hz = [k for k in ("n_s", "n_t") if any(r.get(k) not in (None, "") for r in table)]
    if hz:
        fig, ax = plt.subplots(figsize=(6, 3.4))
        # the walks every horizon group kept standing (the DMPC's rows; a baseline has none)
        stood = stood_cells([r for r in table if any(r.get(k) not in (None, "") for k in hz)])
        for (ns, nt), rows in sorted(_by(table, "n_s", "n_t").items(), key=lambda kv: str(kv[0])):
            if ns in (None, "") and nt in (None, ""):  # a baseline's rows (no horizon)
                continue
            y = _median([r for r in rows if _cell(r) in stood], "cop_rms_critical")
            if y is None:
                continue
            ax.scatter([ns if ns not in (None, "") else nt], [1e3 * y], label=f"n_s={ns}, n_t={nt}")
        ax.set_xlabel("horizon (steps of dmpc.dt)")
        ax.set_ylabel("CoP RMS error, critical windows (mm)")
        ax.set_title("median over the walks every horizon kept standing", fontsize=8)
        ax.legend(fontsize=6)
        paths.append(save(fig, os.path.join(out_dir, "horizons.png")))
    return paths


def write_report(out_dir: str, summary: dict, table, figs=None) -> str:
    """Write ``report.md`` (keeping its notes section, :data:`NOTES_HEADING`) and return its
    text; ``figs``: the figure paths if already drawn, else they are drawn here."""
    if figs is None:
        figs = figures(out_dir, table, summary.get("random_axes", ()))
    rate = summary.get("rollouts_per_s")
    resumed = summary.get("resumed_from", 0)
    timing = (
        f"in {summary['wall_time_s']:.1f} s"
        if not resumed
        else f"resumed with {resumed} done, this call {summary['wall_time_s']:.1f} s"
    )
    lines = [
        f"# Sweep `{summary['name']}`",
        "",
        f"{summary['rollouts']} rollouts of {summary['duration_s']:.2f} s on "
        f"{summary['devices']} x {summary['device_kind']} {timing} "
        f"({'-' if rate is None else f'{rate:.3g}'} rollouts/s over "
        f"{summary.get('rollouts_computed', summary['rollouts'])} computed in "
        f"{summary.get('compute_time_s', summary['wall_time_s']):.1f} s); chunk "
        f"{summary['chunk']}; sweep hash "
        f"`{summary['hash']}`; float32 products: "
        f"{summary.get('matmul_precision', 'not recorded')}. Axes: "
        + ", ".join(_axis_text(k, v) for k, v in summary["axes"].items()),
        "",
        "| planner | rollouts | success rate | fall rate | stop rate | controller failures "
        "| median max nu, pushes all withstood (at mu; capped) | median critical CoP RMS, "
        "pushes all withstood (mm; walks) | WBC steps not converged / failed (median) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def _n(v):
        return "-" if v is None else f"{v:.0f}"

    for p, s in summary["per_planner"].items():
        lines.append(
            f"| {p} | {s['rollouts']} | {s['success_rate']:.2f} | {s['fall_rate']:.2f} | "
            f"{fmt(s.get('stop_rate'), '.2f')} | {fmt(s.get('controller_failure_rate'), '.2f')} | "
            f"{fmt(s['nu_max_median'], '.3f')} ({fmt(s.get('nu_mu'), '.3g')}; "
            f"{fmt(s.get('nu_max_capped_share'), '.0%')}) | "
            f"{fmt(s['cop_rms_critical_median'], '.1f', 1e3)} "
            f"({_n(s.get('cop_rms_critical_walks'))}) | "
            f"{_n(s.get('wbc_not_converged_steps_median'))} / "
            f"{_n(s.get('wbc_failed_steps_median'))} |"
        )
    lines += [
        "",
        "Both medians are over the walks of the pushes (a floor and a push) that every "
        "planner and horizon of the sweep withstood (stood with no controller failure: a "
        "walk held in place after a failed plan is not counted), so that a planner falling "
        "on the hardest pushes does not drop its worst cases. Max nu: those walks at the grid's "
        "highest floor friction (in brackets, that friction and the share of them at the "
        "friction cone's cap, where the measured nu says mu, not the demand). Critical CoP "
        "RMS: in brackets, how many walks.",
    ]
    ok = [r for r in table if r.get("success", 0) > 0.5]
    sick = _median(ok, "wbc_not_converged_steps") if ok else None
    admm = summary.get("wbc_solver") == "admm"
    # the interior points converge in every step of a sound walk; the warm-started ADMM
    # misses admm_tol in a few steps of 3400 (ADMM_NOT_CONVERGED_SHARE)
    limit = 1 if not admm else max(1, ADMM_NOT_CONVERGED_SHARE * summary.get("control_steps", 0))
    if sick is not None and sick >= limit:
        knobs = "`wbc.admm_iter` and `wbc.admm_tol`" if admm else "`wbc.max_iter`"
        lines += [
            "",
            f"**Warning: the whole-body QP did not converge in a median of {sick:.0f} steps of "
            "the walks that succeeded** ("
            + (f"under {ADMM_NOT_CONVERGED_SHARE:.0%} of the steps" if admm else "none")
            + " on a sound setup). Its solutions are suspect: check the float32 "
            f"matrix-product precision (`jaxdmpc.linalg.true_float32`) and {knobs}.",
        ]
    if summary.get("mu_min"):
        lines += [
            "",
            "## mu_min (lowest floor friction from which every higher one succeeds)",
            "",
            "| planner | "
            + " | ".join(f"amp {a}" for a in next(iter(summary["mu_min"].values())))
            + " | paper (peak nu at mu = 0.5) |",
            "|---|" + "---|" * (len(next(iter(summary["mu_min"].values()))) + 1),
        ]
        lowest = min((float(r["mu"]) for r in table if r.get("mu") not in (None, "")), default=None)
        for p, d in summary["mu_min"].items():
            paper = PAPER["mu_min"].get(p, "-")
            cells = " | ".join(format_mu_min(v, lowest) for v in d.values())
            lines.append(f"| {p} | {cells} | {paper} |")
        spread = summary.get("mu_min_spread")
        if spread:
            lines += [
                "",
                "mu_min of each `push_jitter` replicate (the same walks with every push "
                "changed by a hair), lowest to highest (replicates): the error bar of the "
                "figures above, which are the replicates' conservative value",
                "",
                "| planner | " + " | ".join(f"amp {a}" for a in next(iter(spread.values()))) + " |",
                "|---|" + "---|" * len(next(iter(spread.values()))),
            ]
            for p, d in spread.items():
                lines.append(
                    f"| {p} | " + " | ".join(format_spread(c, lowest) for c in d.values()) + " |"
                )
        lines += [
            "",
            "mu_min is taken over every other axis of the sweep together (a friction counts "
            "only when every rollout at it and above succeeds, a sole sliding less than "
            "SLIP_LIMIT included). The paper's column is another figure, for its own walk and "
            "push: the peak required friction nu of the walk on its nominal floor, mu = 0.5 "
            "(Fig. 12), the friction below which its contacts could slip; a walk may still "
            "succeed below it by slipping a little, or fail above it for another reason. Set "
            "side by side, they are not equal by definition.",
        ]
    lines += ["", *[f"![{os.path.basename(f)}]({os.path.basename(f)})" for f in figs]]
    text = "\n".join(lines) + "\n"
    path = os.path.join(out_dir, "report.md")
    notes = _notes(path)
    if notes:
        text += "\n" + notes
    with open(path + ".tmp", "w") as f:
        f.write(text)
    os.replace(path + ".tmp", path)
    return text


NOTES_HEADING = "## Command, machine, and what it says against the paper"


def _notes(path: str) -> str:
    """The researcher's section of an existing report (from :data:`NOTES_HEADING` to the
    end), which a redraw keeps; empty if there is none."""
    try:
        with open(path) as f:
            old = f.read()
    except OSError:
        return ""
    at = old.find(NOTES_HEADING)
    return old[at:] if at >= 0 else ""


def plot(out_dir: str) -> list[str]:
    """Redraw the figures and report of a finished sweep from ``results.csv`` and
    ``summary.json`` (no rollout is rerun)."""
    from .sweep import read_results

    table = read_results(out_dir)
    path = os.path.join(out_dir, "summary.json")
    with open(path) as f:
        summary = json.load(f)
    # what derives from the table is recomputed (a summary from an older version may lack it)
    summary["per_planner"] = per_planner(table, summary.get("random_axes", ()))
    if summary.get("mu_min") is not None:
        summary["mu_min"] = mu_min(table, summary.get("random_axes", ()))
        summary["mu_min_spread"] = mu_min_spread(table, summary.get("random_axes", ()))
    try:  # atomic; a read-only results folder keeps its summary
        with open(path + ".tmp", "w") as f:
            json.dump(summary, f, indent=2)
        os.replace(path + ".tmp", path)
    except OSError:
        pass
    figs = figures(out_dir, table, summary.get("random_axes", ()))
    write_report(out_dir, summary, table, figs)
    return figs
