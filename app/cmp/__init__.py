"""Compliant Movement Primitives (Denisa et al. 2016; Batinica et al., bimanual).

A CMP is h(t) = [q_d(t), tau_f(t)]: the desired joint positions q_d as discrete DMPs
(Ijspeert et al. 2013) and the task torque tau_f as a normalised Gaussian RBF model, both
driven by the same phase x.

Notation:
    t        time since the start of the movement [s]
    tau_s    time scale [s] (the demonstration's duration; larger = slower)
    x        phase of the canonical system, tau_s x' = -alpha_x x, x(0) = 1
    alpha_x  decay of the canonical system [-]
    y, z     DMP position [rad] and scaled velocity z = tau_s y' [rad]
    alpha_z  spring gain of the transformation system [-]
    beta_z   its second gain [-] (alpha_z / 4 = critical damping)
             transformation system: tau_s z' = alpha_z (beta_z (g - y) - z) + f(x), tau_s y' = z
    y0, g    start and goal positions [rad], shape (D,)
    psi      Gaussian kernels psi_i(x) = exp(-h_i (x - c_i)^2), centres c, widths h
    w        kernel weights, shape (D, K); forcing term f(x) = (sum psi w / sum psi) x
             (scaling-free: no (g - y0) factor, so joints may return to their start),
             task torque tau_f(x) = sum psi w / sum psi

Modules:
    app.cmp.dmp         pure functions: phase, kernels, DMP fit/rollout, RBF fit/eval
    app.cmp.primitive   the immutable CMP (fit, tabulate, 1 kHz sample, save/load)
    app.cmp.generalize  Gaussian-process generalisation of CMPs over the load
"""

from app.cmp.dmp import (
    DMPParams,
    eval_rbf,
    fit_dmp,
    fit_rbf,
    gaussian_basis,
    kernel_centers_widths,
    phase,
    rollout_dmp,
)
from app.cmp.generalize import CMPGeneralizer
from app.cmp.primitive import CMP, SAMPLE_DT_S, SCHEMA_VERSION, CMPTable

__all__ = [
    "CMP",
    "SAMPLE_DT_S",
    "SCHEMA_VERSION",
    "CMPGeneralizer",
    "CMPTable",
    "DMPParams",
    "eval_rbf",
    "fit_dmp",
    "fit_rbf",
    "gaussian_basis",
    "kernel_centers_widths",
    "phase",
    "rollout_dmp",
]
