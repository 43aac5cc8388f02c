"""Trace of the DMPC framework's loss of balance at twice the paper's push (the sweep's
amplitude-2 falls): CoM, torso tilt, CoP, contact and DMPC iterations around the pushes.

    python experiments/push_recovery_trace.py [--planner dmpc] [--amplitude 2.0] [--mu 0.5]
        [--set key=value ...] [--out FILE.json]

``--out`` writes the run's settings (planner, amplitude, mu, overrides, library commit, date,
machine), the printed time series (every 25th physics step from ``--from-time``) and a
summary: fall, torso tilt extremes and their times, the times the CoM is outside the planned
support (the stance sole's rectangle, in double support the hull of both,
:func:`jaxdmpc.metrics.support_distance`) and where the CoP is then, and the planner's
iterations and not-converged periods.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np
from provenance import provenance

from jaxdmpc import support
from jaxdmpc.config import load_config
from jaxdmpc.metrics import support_distance
from jaxdmpc.mjx_comparison import rollout_fn, setup

OUTSIDE = 1e-4  # m: a point farther than this from the planned support is outside it


def _intervals(mask, dt, dist):
    """[(start s, end s, max distance m)] of the runs of True in mask."""
    out, k, n = [], 0, len(mask)
    while k < n:
        if mask[k]:
            e = k
            while e + 1 < n and mask[e + 1]:
                e += 1
            out.append([k * dt, e * dt, float(np.max(dist[k : e + 1]))])
            k = e + 1
        else:
            k += 1
    return out


def _extremes(x, dt):
    """Max and min of x (T,) with their times."""
    i, j = int(np.argmax(x)), int(np.argmin(x))
    return {"max": float(x[i]), "t_max": i * dt, "min": float(x[j]), "t_min": j * dt}


def summary(cfg, a, r, sched, ref, k_fall):
    """The traced quantities of a rollout ``r`` (numpy) as a JSON-able dict."""
    s, dt, n_sub = r.steps, cfg.sim.physics_dt, cfg.sim.substeps
    T = len(s.fallen)
    k_end = T if k_fall is None else k_fall + 1  # up to the fall, inclusive
    kk = np.minimum(np.arange(T), len(ref.t) - 1)
    com_xy = s.com[:, 0, :2]
    com_out = support_distance(ref, kk, com_xy)
    cop_out = support_distance(ref, kk, s.cop)
    a_seg, d_seg = support.segments(ref, kk)
    edge = support.closest_point(com_xy.astype(float), a_seg, d_seg)[0]
    cop_to_edge = np.linalg.norm(s.cop - edge, axis=-1)  # CoP to the support point under the CoM
    push_t = [p.t for p in cfg.scenario.pushes if a.amplitude * cfg.scenario.push_amplitude > 0]
    settle = int(0.1 / dt)  # the first 0.1 s: the soles settle into the floor
    mask = np.zeros(T, bool)
    mask[settle:k_end] = com_out[settle:k_end] > OUTSIDE
    stretches = _intervals(mask, dt, com_out)
    k0 = int(round(push_t[0] / dt)) if push_t else settle
    after = [iv for iv in stretches if iv[1] >= k0 * dt]
    final = None  # the stretch outside that lasts until the fall
    if stretches and k_fall is not None and abs(stretches[-1][1] - (k_end - 1) * dt) < 1e-9:
        final = stretches[-1]
    leave = None
    if final is not None:
        ks = int(round(final[0] / dt))
        ke = max(k_fall, ks + 1)  # [the CoM leaves, the fall)
        leave = {
            "note": (
                "the CoM's last exit from the planned support, which lasts until the fall; "
                "CoP figures over [t, fall): the CoP (x, y) percentiles, its distance to the "
                "support point nearest the CoM (the edge the CoM crossed) and to the support"
            ),
            "t": final[0],
            "com_outside_max_m": final[2],
            "support_point_under_com_median": np.median(edge[ks:ke], axis=0).tolist(),
            "cop_p05": np.percentile(s.cop[ks:ke], 5, axis=0).tolist(),
            "cop_median": np.median(s.cop[ks:ke], axis=0).tolist(),
            "cop_p95": np.percentile(s.cop[ks:ke], 95, axis=0).tolist(),
            "cop_to_com_edge_point_median_m": float(np.median(cop_to_edge[ks:ke])),
            "cop_to_com_edge_point_max_m": float(np.max(cop_to_edge[ks:ke])),
            "cop_outside_support_median_m": float(np.median(cop_out[ks:ke])),
            "cop_outside_support_max_m": float(np.max(cop_out[ks:ke])),
        }
    j_end = min(-(-k_end // n_sub), len(r.plans.iterations))
    it = r.plans.iterations[:j_end]
    conv = r.plans.flags[:j_end, 0].astype(bool)
    tilt = s.torso[:k_end]
    return {
        "fallen": bool(k_fall is not None),
        "fall_time_s": None if k_fall is None else k_fall * dt,
        "torso_tilt_rad": {
            "note": "torso tilt about world x and y, t in [0, fall] (whole walk if none)",
            "x": _extremes(tilt[:, 0], dt),
            "y": _extremes(tilt[:, 1], dt),
        },
        "com_outside_support": {
            "note": (
                "CoM (horizontal) farther than 0.1 mm from the planned support (stance sole "
                "rectangle, half-size 80 x 36 mm; in double support the hull of both soles), "
                "t in [0.1 s, fall]; intervals [start s, end s, max distance m]"
            ),
            "first_after_first_push_s": after[0][0] if after else None,
            "until_fall": leave,
            "intervals": stretches,
        },
        "planner": {
            "note": "planner periods up to the fall; iterations and converged flag of the DMPC",
            "periods": int(j_end),
            "iterations_total": int(np.sum(it)),
            "iterations_max": int(np.max(it)) if len(it) else 0,
            "iterations_mean": float(np.mean(it)) if len(it) else 0.0,
            "at_max_iter": int(np.sum(it >= cfg.dmpc.max_iter)),
            "not_converged": int(np.sum(~conv)) if a.planner == "dmpc" else None,
            "failed": int(np.sum(r.plans.failed[:j_end])),
        },
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--planner", default="dmpc")
    ap.add_argument("--amplitude", type=float, default=2.0)
    ap.add_argument("--mu", type=float, default=0.5)
    ap.add_argument("--from-time", type=float, default=1.9)
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="further config overrides, e.g. sim.planner_state=planned",
    )
    ap.add_argument("--out", metavar="FILE", help="write settings, trace and summary as JSON")
    a = ap.parse_args(argv)
    cfg = load_config(
        overrides=[f"scenario.push_amplitude={a.amplitude}", f"scenario.mu={a.mu}", *a.set]
    )
    robot, sched, ref = setup(cfg)
    fn = rollout_fn(cfg, robot, a.planner)
    t0 = time.perf_counter()
    r = jax.tree.map(np.asarray, fn(cfg.weights.to_weights(jnp.float32), sched))
    wall = time.perf_counter() - t0
    s, dt, n_sub = r.steps, cfg.sim.physics_dt, cfg.sim.substeps
    k_fall = int(np.argmax(s.fallen)) if s.fallen.any() else None
    print(f"{a.planner}: fall registered at", None if k_fall is None else f"{k_fall * dt:.3f} s")
    end = min((k_fall or len(s.fallen)) + 30, len(s.fallen))
    series = {k: [] for k in ("t", "com", "tilt", "cop", "ref", "contact", "nu", "planner_iters")}
    series.update(com_outside_support_m=[], cop_outside_support_m=[])
    kk = np.minimum(np.arange(len(s.fallen)), len(ref.t) - 1)
    com_out = support_distance(ref, kk, s.com[:, 0, :2])
    cop_out = support_distance(ref, kk, s.cop)
    for k in range(int(a.from_time / dt), end, 25):
        print(
            f"t={k * dt:.3f} com={np.round(s.com[k, 0], 3)} tilt={np.round(s.torso[k], 3)} "
            f"cop={np.round(s.cop[k], 3)} ref={np.round(np.asarray(sched.zmp[k]), 3)} "
            f"contact={s.contact[k]} nu={s.nu[k]:.2f} "
            f"planner_iters={r.plans.iterations[k // n_sub]}"
        )
        series["t"].append(round(k * dt, 6))
        series["com"].append(s.com[k, 0].tolist())
        series["tilt"].append(s.torso[k].tolist())
        series["cop"].append(s.cop[k].tolist())
        series["ref"].append(np.asarray(sched.zmp[k]).tolist())
        series["contact"].append([bool(c) for c in s.contact[k]])
        series["nu"].append(float(s.nu[k]))
        series["planner_iters"].append(int(r.plans.iterations[k // n_sub]))
        series["com_outside_support_m"].append(float(com_out[k]))
        series["cop_outside_support_m"].append(float(cop_out[k]))
    if a.out:
        doc = {
            "script": "experiments/push_recovery_trace.py",
            "argv": argv if argv is not None else __import__("sys").argv[1:],
            "planner": a.planner,
            "amplitude": a.amplitude,
            "mu": a.mu,
            "overrides": a.set,
            "resolved": {
                "scenario.push_amplitude": cfg.scenario.push_amplitude,
                "scenario.mu": cfg.scenario.mu,
                "weights.mu": cfg.weights.mu,
                "sim.planner_state": cfg.sim.planner_state,
                "wbc.w_torso": cfg.wbc.w_torso,
                "pushes": [[p.t, p.duration, list(p.force)] for p in cfg.scenario.pushes],
            },
            **provenance(),
            "rollout_wall_s": wall,
            "summary": summary(cfg, a, r, sched, ref, k_fall),
            "series": {"note": f"every 25th physics step (dt {dt} s) from --from-time", **series},
        }
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        with open(a.out, "w") as f:
            json.dump(doc, f, indent=1)
        print("wrote", a.out)


if __name__ == "__main__":
    main()
