"""The paper's published numbers, for the report to set beside ours.

Source: ../shared/seed (the paper's LaTeX): the nominal table
(``table:table_subsetExperiments_nominal``), the robustness table of the appendix
(``table:table_Robustness_allExperiments``: mean and std over the nominal evaluation and the two
robustness conditions) and the FOPDT model of the SIMC section. Metrics are normalised as in
``loopmath.metrics``; ST in seconds.
"""

from __future__ import annotations

from hc900 import Tuning

METRICS = ("iae", "ise", "tv", "tv_u", "os_pct", "st_s", "ms")

MODEL = {"K": 3.44, "tau": 301.19, "theta": 9.21}
# SIMC Tc = 20 s on that model, as the issues state it: Kc = 2.997, tau_I = 116.8 s (PI).
SIMC_TC20 = Tuning(kp=2.997, ki=2.997 / 116.8, kd=0.0)

# (mean, std) per metric; Ms has no spread in the paper's single-run rows.
Cell = tuple[float, float]

NOMINAL: dict[str, dict[str, Cell]] = {
    "RL (3 runs)": {
        "iae": (39.34, 3.44), "ise": (27.56, 2.25), "tv": (1.49, 0.08), "tv_u": (9.37, 0.42),
        "os_pct": (6.39, 1.21), "st_s": (127.00, 38.80), "ms": (1.32, 0.06),
    },
    "SIMC Tc=20": {
        "iae": (47.74, 0.0), "ise": (32.31, 0.0), "tv": (1.50, 0.0), "tv_u": (9.14, 0.0),
        "os_pct": (7.81, 0.0), "st_s": (215.25, 0.0), "ms": (1.25, 0.0),
    },
    "Accutune III slow": {
        "iae": (54.06, 0.0), "ise": (34.06, 0.0), "tv": (1.75, 0.0), "tv_u": (583.78, 0.0),
        "os_pct": (9.14, 0.0), "st_s": (159.75, 0.0), "ms": (1.41, 0.0),
    },
}  # fmt: skip


def _row(*v: float) -> dict[str, Cell]:
    """iae, ise, tv, tv_u, os_pct, st_s as (mean, std) pairs, then Ms."""
    pairs = [(v[i], v[i + 1]) for i in range(0, 12, 2)]
    return {**dict(zip(METRICS[:6], pairs, strict=True)), "ms": (v[12], 0.0)}


# The appendix's robustness table (every row; the study without --appendix runs RL-2, 3, 8).
ROBUSTNESS: dict[str, dict[str, Cell]] = {
    "RL-1 (kp=4, e^2+0.1du^2)": _row(44.41, 9.57, 28.33, 4.89, 1.88, 0.23, 11.14, 1.08, 22.94, 10.77, 134.67, 25.51, 1.55),
    "RL-2 (kp=4, |e|+0.1du^2)": _row(43.76, 7.59, 30.18, 3.85, 1.56, 0.12, 9.63, 0.50, 10.95, 8.26, 129.08, 34.22, 1.35),
    "RL-3 (kp=2, |e|+0.1du^2)": _row(48.75, 4.55, 34.00, 3.40, 1.42, 0.05, 8.90, 0.20, 7.46, 2.03, 153.17, 26.34, 1.25),
    "RL-4 (kp=2, e^2+0.1du^2)": _row(67.96, 15.42, 40.09, 10.96, 2.32, 0.40, 12.81, 1.92, 48.20, 14.38, 186.58, 28.46, 1.42),
    "RL-5 (kp=4, hybrid+0.1du^2)": _row(42.72, 8.03, 27.87, 4.16, 1.78, 0.21, 10.67, 0.91, 20.43, 9.74, 128.75, 15.36, 1.48),
    "RL-6 (kp=4, hybrid)": _row(40.85, 7.63, 27.00, 3.81, 1.69, 0.23, 10.32, 1.14, 17.33, 9.84, 145.42, 41.48, 1.50),
    "RL-7 (kp=2, hybrid)": _row(54.92, 6.65, 34.65, 2.94, 1.50, 0.09, 9.06, 0.47, 14.87, 4.67, 190.58, 34.84, 1.27),
    "RL-8 (kp=4, constrained)": _row(42.75, 5.87, 28.89, 3.75, 1.56, 0.09, 9.62, 0.41, 11.38, 6.48, 166.42, 20.03, 1.36),
    "RL-9 (kp=4, hybrid, constrained, 60<->65)": _row(56.47, 13.25, 33.90, 7.48, 2.06, 0.25, 11.45, 1.25, 37.84, 9.84, 163.08, 21.80, 1.51),
    "RL-10 (kp=4, hybrid, constrained)": _row(40.18, 6.59, 27.84, 3.61, 1.58, 0.13, 9.81, 0.52, 11.08, 7.57, 133.17, 5.63, 1.41),
    "SIMC Tc=9.21": _row(61.64, 17.36, 36.73, 10.19, 2.68, 0.72, 14.29, 3.40, 53.55, 14.48, 162.08, 52.19, 1.72),
    "SIMC Tc=15": _row(56.16, 10.89, 34.36, 6.05, 1.73, 0.11, 10.07, 0.49, 24.11, 7.83, 168.17, 29.17, 1.36),
    "SIMC Tc=20": _row(54.74, 6.49, 35.47, 3.20, 1.52, 0.02, 9.17, 0.05, 13.26, 4.97, 193.75, 19.16, 1.25),
    "SIMC Tc=25": _row(57.61, 5.08, 39.12, 3.50, 1.38, 0.02, 8.49, 0.11, 8.38, 2.57, 167.17, 47.65, 1.19),
    "SIMC Tc=30": _row(57.33, 12.18, 38.77, 9.85, 1.33, 0.06, 8.31, 0.34, 4.86, 1.79, 141.67, 13.73, 1.16),
    "Accutune III slow": _row(70.09, 24.46, 46.33, 16.94, 1.59, 0.24, 351.62, 201.09, 8.98, 0.46, 139.33, 65.07, 1.41),
}  # fmt: skip
