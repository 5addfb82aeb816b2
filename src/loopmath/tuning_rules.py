"""Tuning rules from models: SIMC PI (Skogestad 2003)."""

from __future__ import annotations

from dataclasses import dataclass

from hc900 import HC900Tuning, Tuning


@dataclass(frozen=True)
class SimcResult:
    tc: float  # s, the closed-loop time constant asked for
    kc: float  # controller gain
    tau_i: float  # s, integral time
    gains: Tuning
    hc900: HC900Tuning


def simc_pi(k: float, tau: float, theta: float, tc: float) -> SimcResult:
    """Kc = tau / (K (Tc + theta)), tau_I = min(tau, 4 (Tc + theta)); ki = Kc / tau_I."""
    if k <= 0 or tau <= 0 or theta < 0 or tc <= 0:
        raise ValueError("SIMC needs K > 0, tau > 0, theta >= 0 and Tc > 0")
    kc = tau / (k * (tc + theta))
    tau_i = min(tau, 4.0 * (tc + theta))
    gains = Tuning(kp=kc, ki=kc / tau_i, kd=0.0)
    return SimcResult(tc, kc, tau_i, gains, gains.to_hc900())


def amigo_pid(k: float, tau: float, theta: float) -> Tuning:
    """AMIGO PID from a FOPDT model (Åström and Hägglund, J. Process Control 14 (2004) 635-650):

        kp = (0.2 + 0.45 tau / theta) / K
        Ti = theta (0.4 theta + 0.8 tau) / (theta + 0.1 tau)
        Td = 0.5 theta tau / (0.3 theta + tau)

    and ki = kp / Ti, kd = kp Td. ``k`` in the PID's units (% PV per % output), ``tau`` and
    ``theta`` in s. The rule aims at Ms about 1.4 and load rejection (the largest ki at that
    margin, as MIGO's optimisation finds it); it needs a dead time (theta > 0)."""
    if k <= 0 or tau <= 0 or theta <= 0:
        raise ValueError("AMIGO needs K > 0, tau > 0 and theta > 0")
    kp = (0.2 + 0.45 * tau / theta) / k
    ti = theta * (0.4 * theta + 0.8 * tau) / (theta + 0.1 * tau)
    td = 0.5 * theta * tau / (0.3 * theta + tau)
    return Tuning(kp=kp, ki=kp / ti, kd=kp * td)
