"""Figures in the spirit of the paper's Fig. 5-6 (convergence) and Fig. 10-13 (rollouts)."""

from __future__ import annotations

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STYLE = {
    "dmpc": ("tab:blue", "DMPC"),
    "zmp_preview": ("black", "ZMP Preview Control"),
    "linear_mpc": ("tab:green", "linear MPC (Wieber 2006)"),
    "constrained_mpc": ("tab:purple", "constrained linear MPC (Wieber 2006)"),
}


def planner_label(name: str) -> str:
    """A legend label: the built-ins' from :data:`STYLE`, a custom planner's
    ``Planner.label`` (or its name, also when it cannot be imported here)."""
    from .errors import ConfigError
    from .planners import label

    if name in STYLE:
        return STYLE[name][1]
    try:
        return label(name)
    except ConfigError:
        return name


def save(fig, path: str, dpi: int = 110) -> str:
    """Lay out, write and close ``fig``; return ``path``."""
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def convergence(log, path: str, iterations: int | None = None, title: str = "") -> str:
    """Fig. 5 (J^b, J^s per iteration) and Fig. 6 (consensus residuals), one PNG."""
    k = len(np.asarray(log.J_b)) if iterations is None else max(int(iterations), 1)
    it = np.arange(1, k + 1)
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(it, np.asarray(log.J_b)[:k], "x-", color="tab:blue", label="$J^b$")
    ax[0].set_xlabel("iteration")
    ax[0].set_ylabel("$J^b$", color="tab:blue")
    # J^s is one to two orders of magnitude smaller than J^b: its own axis.
    twin = ax[0].twinx()
    twin.plot(it, np.asarray(log.J_s)[:k], "o-", color="tab:red", mfc="none", label="$J^s$")
    twin.set_ylabel("$J^s$", color="tab:red")
    ax[0].set_title("Fig. 5: subproblem objectives")
    ax[1].semilogy(
        it,
        np.maximum(np.asarray(log.res_v)[:k], 1e-12),
        "x-",
        color="tab:blue",
        label=r"$\|\Theta-V\|/\|V\|$",
    )
    ax[1].semilogy(
        it,
        np.maximum(np.asarray(log.res_u)[:k], 1e-12),
        "o-",
        color="tab:red",
        mfc="none",
        label=r"$\|\Phi-U\|/\|U\|$",
    )
    ax[1].set_xlabel("iteration")
    ax[1].legend()
    ax[1].set_title("Fig. 6: consensus residuals")
    if title:
        fig.suptitle(title)
    return save(fig, path)


def _push_marks(ax, t, force):
    f = np.linalg.norm(np.asarray(force)[:, :2], axis=-1)
    on = f > 0
    if on.any():
        ax.fill_between(
            t,
            0,
            1,
            where=on,
            transform=ax.get_xaxis_transform(),
            color="red",
            alpha=0.15,
            label="push",
        )


def rollouts(records: dict, dt: float, out_dir: str) -> list[str]:
    """CoP x / y against the reference (Fig. 10-11), nu (Fig. 12), CoM height (Fig. 13)."""
    paths = []
    any_rec = next(iter(records.values()))
    T = np.asarray(any_rec.cop).shape[0]
    t = np.arange(T) * dt
    panels = [
        ("cop_x.png", "CoP x (m)", lambda r: np.asarray(r.cop)[:, 0], "Fig. 10: longitudinal"),
        ("cop_y.png", "CoP y (m)", lambda r: np.asarray(r.cop)[:, 1], "Fig. 11: lateral"),
        ("nu.png", r"required friction $\nu$", lambda r: np.asarray(r.nu), "Fig. 12"),
        ("com_height.png", "CoM height (m)", lambda r: np.asarray(r.z)[:, 0], "Fig. 13"),
    ]
    for name, ylabel, get, title in panels:
        fig, ax = plt.subplots(figsize=(9, 3.4))
        if name.startswith("cop"):
            axis = 0 if name == "cop_x.png" else 1
            ax.plot(t, np.asarray(any_rec.zmp_ref)[:, axis], ":", color="gray", label="reference")
        for planner, rec in records.items():
            color = STYLE.get(planner, (None, None))[0]
            label = planner_label(planner)
            ax.plot(t, get(rec), color=color, label=label, lw=1.2)
        _push_marks(ax, t, any_rec.force)
        ax.set_xlabel("t (s)")
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.legend(fontsize=8)
        paths.append(save(fig, os.path.join(out_dir, name)))
    return paths
