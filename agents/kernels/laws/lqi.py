"""``lqi``: linear-quadratic state feedback with integral action on the model linearised at the
reference, gain-scheduled along r — the linear baseline.

Linearisation (levels cm, time s, u V). At rest at h1 = r the model (docs/laws.md) has
h2s(r) = (c2/a)²·r and us(r) = c·√h2s/c1 = c·c2·√r/(a·c1). With δ1 = h1 - r, δ2 = h2 - h2s,
δu = u - us and the integrator ζ̇ = δ1·√(r_d/r) (cm·s; r_d the design level, see below):

    d/dt (δ1, δ2, ζ) = A(r)·(δ1, δ2, ζ) + B·δu
    A(r) = [[-c2/(2√r),  a/(2√h2s), 0],        B = (0, c1, 0)ᵀ
            [ 0,        -c/(2√h2s), 0],
            [ √(r_d/r),   0,        0]]

Every entry of A(r) is ∝ 1/√r (√h2s = (c2/a)·√r), so A(r) = A(r_d)·√(r_d/r) — the scaled
integrator input δ1·√(r_d/r) keeps the third row in line. Gain schedule. The LQ problem at level r
with weights Q(r) = Q·r_d/r and R: minimise ∫ xᵀQ(r)x + R·δu² dt. Its Riccati equation
A(r)ᵀP + P·A(r) - P·B·R⁻¹·Bᵀ·P + Q(r) = 0 is solved by P(r) = P_d·√(r_d/r), where P_d solves it at
r_d (substitute: every term scales by r_d/r), so

    K(r) = R⁻¹·Bᵀ·P(r) = K_d·√(r_d/r),     u = us(r) - K(r)·(δ1, δ2, ζ)

one continuous algebraic Riccati equation (CARE), solved once in ``prepare`` by the stable
invariant subspace of the Hamiltonian (numpy only, :func:`care`), gives the LQ gain at every level
exactly. The closed loop at every r is stable (A - B·K is Hurwitz at r_d and the scaling keeps
its eigenvalues ∝ 1/√r): poles at 10 cm with the defaults ≈ -0.036 ± 0.036j, -0.025 1/s.

Weights (Bryson's rule, sized to this pump): q_h1 = 1/(0.5 cm)², q_h2 = 1/(5 cm)², q_int =
1/(20 cm·s)², R = 1/(3 V)² — an error of 0.5 cm is worth 3 V of pump, so the loop stays inside
the pump's authority near the reference (the plant cannot follow faster: see bc-std).

Ramps. The linear law regulates about the rest point at r(t): ṙ is not fed forward, so it lags a
ramp (and the integrator, held while |δ1| ≥ int_band_cm, then removes the rest). With
``ramp_feedforward = true`` the exact flat trajectory replaces the rest point: √h2* = (ṙ +
c2·√r)/a, ḣ2* = 2√h2*·(r̈ + c2·ṙ/(2√r))/a, u* = (c·√h2* + ḣ2*)/c1 (not a linear law any more).

Model mismatch: the integrator removes it (the rest point's us(r) is wrong, the integral takes
the difference). Anti-windup: conditional integration as ibc (ζ held while the unclamped u is
beyond a limit and the error pushes further out, and while |δ1| ≥ int_band_cm). Discrete:
ζ[k+1] = ζ[k] + Ts·δ1·√(r_d/r).

√r and √h2 are floored at h_floor_cm. Pure kernel; floats (fast path) or numpy arrays (a batch).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from agents.kernels.laws.base import ModelGains, check_context, positive, require_h2_from
from agents.core.numeric import clip, maximum, sqrt_floor, where


class LQIGains(ModelGains, tag="lqi", tag_field="law"):
    """LQ with integral action: weights q_h1_per_cm2 (1/cm²), q_h2_per_cm2 (1/cm²),
    q_int_per_cm2_s2 (1/(cm·s)²), r_u_per_v2 (1/V²) at the design level r_design_cm (cm; scaled
    along r, see the module docstring); int_band_cm (cm); ramp_feedforward: the flat trajectory
    instead of the rest point at r."""

    q_h1_per_cm2: float = 4.0
    q_h2_per_cm2: float = 0.04
    q_int_per_cm2_s2: float = 0.0025
    r_u_per_v2: float = 1.0 / 9.0
    r_design_cm: float = 10.0
    int_band_cm: float = 1.0
    ramp_feedforward: bool = False

    def check(self) -> None:
        super().check()
        positive(self, "q_h1_per_cm2", "q_int_per_cm2_s2", "r_u_per_v2", "r_design_cm", "int_band_cm")
        if not (isinstance(self.q_h2_per_cm2, (int, float)) and self.q_h2_per_cm2 >= 0.0):
            raise ValueError(f"lqi gains: q_h2_per_cm2 must be >= 0, got {self.q_h2_per_cm2!r}")
        if not isinstance(self.ramp_feedforward, bool):
            raise ValueError(f"lqi gains: ramp_feedforward must be true or false, got {self.ramp_feedforward!r}")


class LQIP(NamedTuple):
    """Precomputed constants of lqi (cm, s, V); K_d at r_design."""

    c2: float
    a: float
    c_over_c1: float     # c/c1, V·s/cm^½
    inv_c1: float        # 1/c1, V·s/cm
    kd1: float           # V/cm
    kd2: float           # V/cm
    kd3: float           # V/(cm·s)
    sqrt_rd: float       # √r_design, cm^½
    ff: float            # 1.0: ramp feed-forward, 0.0: rest point
    band: float
    ts: float
    u_min: float
    u_max: float
    h_floor: float


INTERNALS = ("e1", "zeta", "u_ff", "k_scale", "u_raw")
GAINS = LQIGains  # the law's gains (agents.kernels.laws: this module is the law)


def care(A, B, Q, R):
    """The stabilising solution P of AᵀP + PA - PBR⁻¹BᵀP + Q = 0 (numpy arrays, n×n, n×m, n×n,
    m×m), from the stable invariant subspace of the Hamiltonian [[A, -BR⁻¹Bᵀ], [-Q, -Aᵀ]].
    ValueError if there is none (the pair is not stabilisable / detectable)."""
    A, B, Q, R = (np.atleast_2d(np.asarray(x, dtype=np.float64)) for x in (A, B, Q, R))
    n = A.shape[0]
    G = B @ np.linalg.solve(R, B.T)
    H = np.block([[A, -G], [-Q, -A.T]])
    w, V = np.linalg.eig(H)
    stable = np.argsort(w.real)[:n]
    if not np.all(w.real[stable] < 0.0) or np.any(np.abs(w.real) < 1e-12 * max(1.0, np.abs(w).max())):
        raise ValueError(f"care: the Hamiltonian has eigenvalues on the imaginary axis ({w}); "
                         "the system is not stabilisable/detectable with these weights")
    U1, U2 = V[:n, stable], V[n:, stable]
    P = np.real(U2 @ np.linalg.inv(U1))
    return 0.5 * (P + P.T)


def linearised(model, r_cm: float, r_design_cm: float):
    """(A, B) of the augmented linearisation at level r_cm (cm), the integrator input scaled
    by √(r_design/r) (module docstring)."""
    sr = r_cm ** 0.5
    sh2 = model.c2 / model.a * sr
    sc = (r_design_cm / r_cm) ** 0.5
    A = np.array([[-model.c2 / (2 * sr), model.a / (2 * sh2), 0.0],
                  [0.0, -model.c / (2 * sh2), 0.0],
                  [sc, 0.0, 0.0]])
    return A, np.array([[0.0], [model.c1], [0.0]])


def design(gains: LQIGains, model, r_cm: float | None = None):
    """The LQ gain K (1×3: V/cm, V/cm, V/(cm·s)) at level r_cm (default r_design), by the CARE at
    r_cm with the weights Q·r_design/r_cm, R (the gain schedule's definition, solved directly)."""
    rd = gains.r_design_cm
    r = rd if r_cm is None else r_cm
    A, B = linearised(model, r, rd)
    Q = np.diag([gains.q_h1_per_cm2, gains.q_h2_per_cm2, gains.q_int_per_cm2_s2]) * (rd / r)
    R = np.array([[gains.r_u_per_v2]])
    P = care(A, B, Q, R)
    return (np.linalg.solve(R, B.T @ P)).ravel()


def prepare(gains: LQIGains, model, ts_s: float) -> LQIP:
    """Constants of lqi: the CARE at r_design on the controller's model, solved once."""
    gains.check()
    require_h2_from(gains, "sensor")
    check_context(model, ts_s)
    k = design(gains, model)
    if not k[2] > 0.0:  # the conditional integration below assumes u falls as ζ grows
        raise ValueError(f"lqi gains: the LQ design gives a non-positive integral gain {k[2]!r}")
    return LQIP(c2=model.c2, a=model.a, c_over_c1=model.c / model.c1, inv_c1=1.0 / model.c1,
                kd1=float(k[0]), kd2=float(k[1]), kd3=float(k[2]), sqrt_rd=gains.r_design_cm ** 0.5,
                ff=1.0 if gains.ramp_feedforward else 0.0, band=gains.int_band_cm, ts=float(ts_s),
                u_min=gains.u_min_v, u_max=gains.u_max_v, h_floor=gains.h_floor_cm)


def init(P: LQIP, sample) -> tuple:
    """(ζ,) the scaled error integral, cm·s, starting at 0."""
    return (0.0 * sample.h1,)


def _rest(sample, reference, P: LQIP):
    """(δ1 cm, δ2 cm, u_ff V, √(r_d/r), ḣ2* cm/s) at this sample: the rest point (or flat trajectory) at r."""
    hf = P.h_floor
    sr = sqrt_floor(reference.r, hf)
    sc = P.sqrt_rd / sr
    # √h2* = (ff·ṙ + c2·√r)/a (rest point: ff = 0); ḣ2* = ff·2√h2*·(r̈ + c2·ṙ/(2√r))/a
    sh2 = maximum((P.ff * reference.r_dot + P.c2 * sr) / P.a, 0.0)
    h2_dot = P.ff * 2.0 * sh2 * (reference.r_ddot + 0.5 * P.c2 * reference.r_dot / sr) / P.a
    u_ff = P.c_over_c1 * sh2 + P.inv_c1 * h2_dot
    return sample.h1 - reference.r, sample.h2 - sh2 * sh2, u_ff, sc, h2_dot


def bumpless(P: LQIP, sample, reference, u_target) -> tuple:
    """(ζ,) such that the first step outputs u_target (V), cm·s: ζ = (u_ff - K·(δ1, δ2) - u*)/(K3·sc)."""
    d1, d2, u_ff, sc, _ = _rest(sample, reference, P)
    u_t = clip(u_target, P.u_min, P.u_max)
    return ((u_ff - sc * (P.kd1 * d1 + P.kd2 * d2) - u_t) / (P.kd3 * sc),)


def step(sample, reference, state, P: LQIP):
    """LQI: (u V, (ζ',), internals {e1 cm, zeta cm·s, u_ff V, k_scale = √(r_d/r), u_raw V})."""
    (zeta,) = state
    d1, d2, u_ff, sc, _ = _rest(sample, reference, P)
    u_raw = u_ff - sc * (P.kd1 * d1 + P.kd2 * d2 + P.kd3 * zeta)
    u = clip(u_raw, P.u_min, P.u_max)
    hold = ((u_raw > P.u_max) & (d1 < 0.0)) | ((u_raw < P.u_min) & (d1 > 0.0)) | (abs(d1) >= P.band)
    zeta_new = zeta + where(hold, 0.0, P.ts * sc * d1)
    return u, (zeta_new,), {"e1": d1, "zeta": zeta, "u_ff": u_ff, "k_scale": sc, "u_raw": u_raw}
