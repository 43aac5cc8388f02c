"""omega_u / omega_b: the literal 1e-6 against 1e-6 g^2, in the reduced-model closed loop.

Runs the unpushed default walk with the linear MPC at r = 1e-6 / g^2 (the literal reading in
ZMP units) and r = 1e-6 (Kajita's), and the DMPC at omega_u = 1e-6 and 1e-6 g^2, and prints
the CoP tracking error: a diverging loop shows errors of metres.
"""

import numpy as np

from jaxdmpc import comparison, config

G2 = 9.81**2


def cop_rms(cfg, planner, lmpc_r=None):
    ref, t, forces, c0 = comparison.prepare(cfg)
    if lmpc_r is not None:
        cfg = config.load_config(None, [f"zmp_preview.r={lmpc_r}"])
    rec = comparison.run_planner(cfg, planner, ref, forces, c0, keep_log=False)
    err = np.linalg.norm(rec.cop - rec.zmp_ref, axis=-1)
    return float(np.sqrt(np.mean(err**2))), float(np.max(err))


def main():
    base = ["scenario.push_amplitude=0.0"]
    for label, over, planner in [
        ("linear MPC, r = 1e-6 / g^2 (literal)", [f"zmp_preview.r={1e-6 / G2}"], "linear_mpc"),
        ("linear MPC, r = 1e-6 (Kajita)", [], "linear_mpc"),
        ("DMPC, omega_u = 1e-6 (literal)", ["weights.omega_u=1e-6"], "dmpc"),
        ("DMPC, omega_u = 1e-6 g^2 (default)", [], "dmpc"),
    ]:
        cfg = config.load_config(None, base + over)
        rms, mx = cop_rms(cfg, planner)
        print(f"{label:40s} CoP error RMS {rms:10.4g} m, max {mx:10.4g} m")


if __name__ == "__main__":
    main()
