"""The paper's force-profile figure (Sec. III-B, Fig. "force profiles"): f_E, f_E^Z and T_sum
over phi0 in [0, beta0) for beta0 = 10, 30, 60, 80, 90 deg. Needs matplotlib (the dev extra)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from udt_sitl.companion import model

BETAS_DEG = (10.0, 30.0, 60.0, 80.0, 90.0)


def profile(
    beta0_deg: float, g_t: float, n: int = 400, stop_deg: float = 1.0
) -> dict[str, np.ndarray]:
    """phi0 from 0 to beta0 - stop_deg (the singularity is at beta0) and the three forces."""
    beta = np.radians(beta0_deg)
    phi = np.linspace(0.0, beta - np.radians(stop_deg), n)
    f, fz, t = model.forward(np.full_like(phi, beta), phi, g_t)
    return {
        "phi0_deg": np.degrees(phi),
        "f_e": np.asarray(f),
        "f_e_z": np.asarray(fz),
        "t_sum": np.asarray(t),
    }


def draw_profiles(
    out: str | Path, g_t: float, thrust_max_n: float | None = None, ylim_n: float = 40.0
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 4.2), sharey=True)
    titles = (r"$f_E$ (eq. zforce)", r"$f_E^Z$ (eq. f_E_Z)", r"$T_{sum}$ (eq. tsum)")
    keys = ("f_e", "f_e_z", "t_sum")
    for beta0 in BETAS_DEG:
        pr = profile(beta0, g_t)
        for ax, key in zip(axes, keys, strict=True):
            ax.plot(pr["phi0_deg"], pr[key], label=rf"$\beta_0$ = {beta0:.0f}°")
    for ax, title in zip(axes, titles, strict=True):
        ax.set_title(title)
        ax.set_xlabel(r"roll magnitude $\varphi_0$ (deg)")
        ax.set_xlim(0, 90)
        ax.set_ylim(0, ylim_n)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("force (N)")
    axes[2].axhline(g_t, color="k", lw=0.8, ls=":", label=r"$G_t$")
    if thrust_max_n is not None:
        axes[2].axhline(thrust_max_n, color="r", lw=1.0, ls="--", label="thrust saturation")
    axes[2].legend(loc="upper left", fontsize=8)
    fig.suptitle(
        rf"Static-equilibrium force profiles, $G_t$ = {g_t:.3f} N; curves stop 1° before the singularity "
        r"$\varphi_0 = \beta_0$"
    )
    fig.tight_layout()
    fig.savefig(out, dpi=120)
    plt.close(fig)
