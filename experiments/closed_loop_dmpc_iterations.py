"""How many DMPC iterations a batched closed loop executes per planner period, against how
many its walks need: the cost of one ``vmap`` over a sweep's walks, whose ``while_loop`` runs
each period until the slowest walk of the batch has converged.

Reproduces no paper figure; it is issue 5's measurement for the closed loop at sweep scale.
Runs pushed DMPC walks of the paper's scenario over a mu x push grid (the sweep's own group
function, :func:`jaxdmpc.sweep._make_group_fn`, on the CPU one walk after another), records
each walk's iterations per planner period, shape (walks, periods), and from them, for batches
of B walks drawn with replacement from the measured ones (the same period of each: the pushes
come at the same times), the iterations a period executes per walk:

* ``vmap``: the batch's maximum, rounded up to whole metric blocks (``many.block_end``);
* ``compact``: :func:`jaxdmpc.many.solve_compact`'s passes: every walk to the first pass's
  bound, then only the unconverged walks, gathered into a batch of ``capacity(B)``, to the next
  pass's bound, and so on (their maximum within the pass, in whole blocks); a pass whose
  unconverged walks outnumber its capacity runs the whole batch;
* ``need``: each walk's own count in whole blocks (the floor of any batched scheme);

each as measured (the DMPC solving on after a fall: ``sim.plan_after_fall = true``) and with
the iterations of every period that starts fallen set to zero (the default since
2026-12-17, ``false``: no iteration there).

    python experiments/closed_loop_dmpc_iterations.py [--mu ...] [--push ...]
        [--batch-sizes 64 1024 8192] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np

from jaxdmpc import config, many
from jaxdmpc import sweep as sw_mod


def executed(iters: np.ndarray, dm, bounds, capacity) -> dict:
    """Per-walk executed iterations of one batched period, for the batch ``iters`` (B,), in
    whole metric blocks of the DMPC config ``dm`` (its first blocks too)."""
    max_iter = dm.max_iter
    blocks = lambda n: many.block_end(dm, n)  # noqa: E731
    need = blocks(iters)
    out = {"need": float(np.mean(need)), "vmap": float(blocks(iters.max()))}
    B = iters.size
    cost, start, alive = 0.0, 0, np.ones(B, bool)
    for i, end in enumerate(list(bounds) + [max_iter]):
        todo = alive & (iters > start)
        if not todo.any():
            break
        width = B if i == 0 else capacity(B)
        width = B if todo.sum() > width else width
        ran = min(end, int(blocks(iters[todo].max()))) - start
        cost += width * ran
        alive, start = todo, end
    out["compact"] = cost / B
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mu", type=float, nargs="+", default=[0.2, 0.3, 0.4, 0.5])
    ap.add_argument("--push", type=float, nargs="+", default=[0.5, 1.0, 2.0, 3.0])
    ap.add_argument("--batch-sizes", type=int, nargs="+", default=[64, 1024, 8192])
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--out", default="experiments/results/closed_loop_dmpc_iterations.json")
    ap.add_argument("--from", dest="src", help="a previous run's JSON: recompute the table only")
    args = ap.parse_args(argv)
    if args.src:
        with open(args.src) as f:
            res = json.load(f)
        return report(res, args)
    text = (
        # the DMPC solving on after a fall (the default stops it): what it would cost
        '[sweep]\nname = "dmpc_iterations"\nplanners = ["dmpc"]\n'
        'set = ["sim.plan_after_fall=true"]\n[axes]\n'
        f"mu = {args.mu}\npush_amplitude = {args.push}\n"
    )
    sw = sw_mod.loads_sweep(text)
    rows = sw_mod.grid(sw)
    base = sw.base
    robot, sched, t = sw_mod.walk_setup(base)
    cfg, planner = sw_mod._group_config(sw, rows[0])
    fn = sw_mod._make_group_fn(cfg, planner, robot, jax.devices()[:1])
    mu = np.asarray([r["mu"] for r in rows], np.float32)
    push = np.stack([sw_mod._push_forces(cfg, t, r) for r in rows]).astype(np.float32)
    t0 = time.perf_counter()
    out = fn(mu, mu.copy(), push, sched)
    wall = time.perf_counter() - t0
    res = {
        "rows": [
            {"mu": float(r["mu"]), "push_amplitude": float(r["push_amplitude"])} for r in rows
        ],  # fmt: skip
        "iterations": np.asarray(out["iterations"]).tolist(),  # (walks, periods)
        "fallen": np.asarray(out["fallen"])[:, -1].tolist(),
        # the first planner period that starts with the robot fallen, per walk (J if none)
        "first_fallen_period": _first_fallen_period(np.asarray(out["fallen"]), base.sim),
        "wall_s": wall,
        "date": time.strftime("%Y-%m-%d"),
    }
    return report(res, args)


def _first_fallen_period(fallen: np.ndarray, sim) -> list[int]:
    n_sub = sim.substeps
    J = fallen.shape[1] // n_sub
    k = np.where(fallen.any(1), np.argmax(fallen, 1), fallen.shape[1])
    return np.minimum(k // n_sub + 1, J).tolist()


def report(res: dict, args) -> dict:
    iters = np.asarray(res["iterations"])
    fallen = np.asarray(res["fallen"])
    dm = config.load_config().dmpc
    bounds = many.default_passes(dm)
    # with the planner skipped from the first period that starts fallen (no iterations)
    J = iters.shape[1]
    first = np.asarray(res.get("first_fallen_period", [J] * iters.shape[0]))
    skipped = np.where(np.arange(J)[None] >= first[:, None], 0, iters)
    capacity = getattr(many, "compact_capacity", lambda B: max(8, B // 8))
    rng = np.random.default_rng(0)
    table = []
    for B in args.batch_sizes:
        acc = {}
        for _ in range(args.draws):
            pick = rng.integers(0, iters.shape[0], B)
            for j in range(J):
                for tag, its in (("", iters), ("skip_", skipped)):
                    e = executed(its[pick, j], dm, bounds, capacity)
                    for k, v in e.items():
                        acc.setdefault(tag + k, []).append(v)
        row = {"batch": B, **{k: float(np.mean(v)) for k, v in acc.items()}}
        table.append(row)
    print(f"# {iters.shape[0]} walks ({int(fallen.sum())} fell), {iters.shape[1]} periods, "
          f"{res['wall_s']:.0f} s; mean iterations a call {iters[iters > 0].mean():.2f}, "
          f"max {iters.max()}; passes {bounds}")  # fmt: skip
    print("| batch | planner after a fall | one vmap | compact passes | the walks' own |")
    print("|---|---|---|---|---|")
    for r in table:
        for tag, what in (("", "runs"), ("skip_", "skipped")):
            print(f"| {r['batch']} | {what} | {r[tag + 'vmap']:.2f} | {r[tag + 'compact']:.2f} "
                  f"| {r[tag + 'need']:.2f} |")  # fmt: skip
    hist = np.bincount(iters.ravel(), minlength=dm.max_iter + 1)
    res = {**res, "histogram": hist.tolist(), "passes": list(bounds), "table": table}
    with open(args.out, "w") as f:
        json.dump(res, f)
    return res


if __name__ == "__main__":
    main()
