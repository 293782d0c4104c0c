"""The fit report of ``twotank identify``: the figures' data as CSV, and the figure as PNG.

Files, in the report directory, named after the model file's stem (``model`` → ``model-fit.*``):

- ``<stem>-fit.csv``: per recording and sample: recording index, t (s), u (V), measured h1, h2,
  simulated h1, h2 with the identified and with the prior parameters (cm), and ``heldout`` (1 for
  the held-out part);
- ``<stem>-params.csv``: per fitted parameter: name, unit, prior, identified, 95 % half-width,
  identified (yes/no, and why not);
- ``<stem>-fit.png`` (matplotlib, the ``report`` extra; skipped without it): per recording the
  measured vs simulated levels (identified and prior) with the held-out part shaded, the residuals,
  the input; and the parameters as identified/prior with their 95 % intervals.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from agents.kernels.identify import PARAMS


def write(res, out_dir: str | Path, stem: str = "model") -> list[Path]:
    """Write the report files; return their paths."""
    d = Path(out_dir)
    d.mkdir(parents=True, exist_ok=True)
    data, params = d / f"{stem}-fit.csv", d / f"{stem}-params.csv"
    with open(data, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["recording", "t_s", "u_applied_v", "h1_cm", "h2_cm", "h1_sim_cm", "h2_sim_cm",
                    "h1_prior_cm", "h2_prior_cm", "heldout"])
        for i, fr in enumerate(res.fits):
            r = fr.recording
            u = np.append(fr.u, np.nan)
            for k in range(r.n_samples + 1):
                w.writerow([i, f"{r.t_s[k]:.6g}", f"{u[k]:.6g}", f"{r.h1_cm[k]:.6g}", f"{r.h2_cm[k]:.6g}",
                            f"{fr.y1[k]:.6g}", f"{fr.y2[k]:.6g}", f"{fr.y1_prior[k]:.6g}", f"{fr.y2_prior[k]:.6g}",
                            int(k >= fr.k_holdout)])
    with open(params, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(["parameter", "unit", "prior", "identified", "ci95_half_width", "identified_ok", "why_not"])
        for nm in res.names:
            w.writerow([nm, PARAMS[nm].unit, repr(float(getattr(res.prior, nm))), repr(float(res.value(nm))),
                        repr(float(res.ci95[nm])), "no" if nm in res.not_identified else "yes",
                        res.not_identified.get(nm, "")])
    out = [data, params]
    png = _figure(res, d / f"{stem}-fit.png")
    if png is not None:
        out.append(png)
    return out


def _figure(res, path: Path) -> Path | None:
    try:  # lazy: matplotlib is the optional extra [report] (and ~0.1 s of import): no PNG without it
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # (after use("Agg"): the same optional extra)
    except ImportError:
        return None
    n = len(res.fits)
    fig, axes = plt.subplots(3 * n + 1, 1, figsize=(11, 2.6 * (3 * n + 1)), squeeze=False)
    axes = axes[:, 0]
    for i, fr in enumerate(res.fits):
        r = fr.recording
        ax_l, ax_r, ax_u = axes[3 * i], axes[3 * i + 1], axes[3 * i + 2]
        t, n = r.t_s, r.n_samples
        t_h = t[min(fr.k_holdout, n)]
        for ax in (ax_l, ax_r, ax_u):
            if fr.k_holdout <= n:
                ax.axvspan(t_h, t[-1], color="0.92", zorder=0)
            ax.grid(alpha=0.3)
        ax_l.plot(t, r.h1_cm, ".", ms=1, color="C0", alpha=0.4, label="h1 measured")
        ax_l.plot(t, r.h2_cm, ".", ms=1, color="C1", alpha=0.4, label="h2 measured")
        ax_l.plot(t, fr.y1, color="C0", lw=1.2, label="h1 identified model")
        ax_l.plot(t, fr.y2, color="C1", lw=1.2, label="h2 identified model")
        ax_l.plot(t, fr.y1_prior, "--", color="C0", lw=0.8, label="h1 prior model")
        ax_l.plot(t, fr.y2_prior, "--", color="C1", lw=0.8, label="h2 prior model")
        ax_l.set_ylabel("level (cm)")
        ax_l.set_title(f"{r.label()}: measured vs simulated (shaded: held out, not fitted)", fontsize=9)
        ax_l.legend(fontsize=7, ncol=3, loc="upper left")
        ax_r.plot(t, r.h1_cm - fr.y1, lw=0.5, color="C0", label="h1 measured − identified")
        ax_r.plot(t, r.h2_cm - fr.y2, lw=0.5, color="C1", label="h2 measured − identified")
        ax_r.set_ylabel("residual (cm)")
        held = (f"; held out h1 {fr.rms_holdout_cm[0]:.3f}, h2 {fr.rms_holdout_cm[1]:.3f} cm"
                if fr.rms_holdout_cm else "")
        ax_r.set_title(f"residuals: RMS fitted h1 {fr.rms_fit_cm[0]:.3f}, h2 {fr.rms_fit_cm[1]:.3f} cm{held}", fontsize=9)
        ax_r.legend(fontsize=7, loc="upper left")
        ax_u.step(t[:-1], fr.u, where="post", lw=0.8, color="C2")
        ax_u.set_ylabel("u applied (V)")
        ax_u.set_xlabel("t (s)")
    ax = axes[-1]
    names = list(res.names)
    rel = []
    for nm in names:
        prior = getattr(res.prior, nm)
        if PARAMS[nm].relative and prior:
            rel.append((100.0 * (res.value(nm) / prior - 1.0), 100.0 * res.ci95[nm] / prior, "% of the prior"))
        else:
            rel.append((res.value(nm), res.ci95[nm], PARAMS[nm].unit))
    ys = np.arange(len(names))
    for y, (v, half, unit), nm in zip(ys, rel, names):
        finite = np.isfinite(half)
        ax.errorbar([v], [y], xerr=[[half if finite else 0.0]], fmt="o", color="C3" if nm in res.not_identified else "C0",
                    capsize=4)
        ax.annotate(f"{nm}: {v:+.3g} ± {half:.2g} {unit}" if finite else f"{nm}: {v:+.3g}, interval ∞ (not identified)",
                    (v, y), textcoords="offset points", xytext=(8, 6), fontsize=8)
    ax.axvline(0.0, color="0.5", lw=0.8)
    ax.set_yticks(ys, names)
    ax.set_ylim(-0.7, len(names) - 0.3)
    ax.set_xlabel("identified − prior (Kp, s1, s2 in % of the prior; others in their unit), with 95 % intervals")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
