"""The study's report: tables and the paper's ordering (pure), then files and figures.

``tables(results)`` and ``ordering(tables)`` are pure functions of the study's results;
``write(results, out)`` writes ``results.json`` (results + tables + verdict), the CSVs,
the matplotlib figures and ``report.md``. Every number in the report comes from results.json.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hmi_client.analysis.evaluation import Evaluation
from loopmath.robust import CONDITIONS as ROBUST_CONDITIONS
from loopmath.robust import MEASURED_LOAD_RTOL, MEASURED_OS_TOL, Outcome, RobustScore
from rl_agent.config import GainBounds
from tanklab import paper
from tanklab.results import StudyResults, StudyTuning

METRICS = paper.METRICS  # iae, ise, tv, tv_u, os_pct, st_s, ms
EVAL_METRICS = METRICS[:6]
HEADERS = {"iae": "IAE", "ise": "ISE", "tv": "TV", "tv_u": "TV_u", "os_pct": "% OS",
           "st_s": "ST (s)", "ms": "Ms"}  # fmt: skip
# "Comparable" for the ordering check, as the paper uses the word ("similar TV, TV_u and OS"):
TV_RATIO = 1.25  # RL's TV at most 25 % above SIMC's
OS_POINTS = 5.0  # RL's % OS at most 5 percentage points above SIMC's


def mean_std(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (ddof = 1, as the paper's tables; 0 for one value)."""
    v = [x for x in values if not math.isnan(x)]
    if not v:
        return float("nan"), float("nan")
    m = float(np.mean(v))
    return m, float(np.std(v, ddof=1)) if len(v) > 1 else 0.0


Tunings = Mapping[str, StudyTuning]
Evaluations = Mapping[str, Mapping[str, Evaluation]]


def _metrics(tun: Tunings, evaluations: Evaluations, name: str, cond: str) -> dict[str, float]:
    avg = evaluations[name][cond].average.as_dict()
    return {**{k: float(avg[k]) for k in EVAL_METRICS}, "ms": float(tun[name].ms)}


def robust_rows(
    tun: Tunings,
    evaluations: Evaluations,
    load: Mapping[str, float],
    load_limit: float | None,
    tau_s: float | None,
) -> dict[str, dict[str, Any]]:
    """Each tuning's robust score (``loopmath.robust``): IAE and % OS under each condition
    (measured over Modbus), their mean (the merit), the load step's IAE (on the batch) against
    the reference's, the integral time over the identified time constant, and whether it
    meets the constraints (% OS <= 10/20, load no worse than the reference's within 1 %)."""
    out: dict[str, dict[str, Any]] = {}
    for n, t in tun.items():
        ev = evaluations[n]
        if not all(c in ev for c in ROBUST_CONDITIONS):
            continue
        outcomes = {c: Outcome(float(ev[c].average.iae), float(ev[c].average.os_pct))
                    for c in ROBUST_CONDITIONS}  # fmt: skip
        limit = math.inf if load_limit is None else load_limit
        score = RobustScore(outcomes, load.get(n, math.nan), limit, load_rtol=MEASURED_LOAD_RTOL,
                            os_tol=MEASURED_OS_TOL)  # fmt: skip
        row: dict[str, Any] = score.as_dict()
        row["load_ratio"] = score.load_ratio if n in load and load_limit else math.nan
        row["ti_over_tau"] = t.kp / t.ki / tau_s if tau_s and t.ki > 0 else math.nan
        row["feasible"] = score.feasible if n in load and load_limit else None
        out[t.label] = row
    return out


def tables(
    tun: Tunings,
    evaluations: Evaluations,
    load: Mapping[str, float] | None = None,
    load_limit: float | None = None,
    tau_s: float | None = None,
) -> dict[str, Any]:
    """The nominal table (RL mean +- std over its runs, the baselines), the robustness table
    (each tuning, mean +- std over nominal and the two robustness conditions) and the robust
    table (``robust_rows``). "IAE / best" is against the robust best where the study found
    one (else the nominal best); ``cost`` is the robust best's nominal IAE over the nominal
    best's (what robustness costs)."""
    conds = list(next(iter(evaluations.values())))
    per = {n: {c: _metrics(tun, evaluations, n, c) for c in conds} for n in tun}
    rl = [n for n, t in tun.items() if t.family == "rl"]
    nominal: dict[str, dict[str, tuple[float, float]]] = {}
    if rl:
        nominal[f"RL ({len(rl)} runs)"] = {
            k: mean_std([per[n]["nominal"][k] for n in rl]) for k in METRICS
        }
    metas = [n for n, t in tun.items() if t.family == "meta"]
    if metas:
        nominal[meta_row(tun, metas)] = {
            k: mean_std([per[n]["nominal"][k] for n in metas]) for k in METRICS
        }
    for n, t in tun.items():
        if t.family not in ("rl", "meta"):
            nominal[t.label] = {k: (per[n]["nominal"][k], 0.0) for k in METRICS}
    robustness = {
        t.label: {
            **{k: mean_std([per[n][c][k] for c in conds]) for k in EVAL_METRICS},
            "ms": (per[n]["nominal"]["ms"], 0.0),
        }
        for n, t in tun.items()
    }
    nominal_best = next((n for n, t in tun.items() if t.family == "best"), None)
    robust_best = next((n for n, t in tun.items() if t.family == "robust_best"), None)
    best = robust_best or nominal_best
    vs_best: dict[str, Any] = {"nominal": {}, "robustness": {}, "against": None}
    if best is not None:
        b_nom = per[best]["nominal"]["iae"]
        b_rob = robustness[tun[best].label]["iae"][0]
        vs_best["against"] = tun[best].label
        vs_best["nominal"] = {name: row["iae"][0] / b_nom for name, row in nominal.items()}
        vs_best["robustness"] = {name: row["iae"][0] / b_rob for name, row in robustness.items()}
    cost = None
    if robust_best is not None and nominal_best is not None:
        cost = per[robust_best]["nominal"]["iae"] / per[nominal_best]["nominal"]["iae"]
    # the load reference is SIMC Tc = 20 of this study's own model where the study has that row
    # (the robust search's, from the batch's step test, differs from it by about 1 %)
    simc20 = next((n for n, t in tun.items() if t.family == "simc" and t.tc == 20.0), None)
    if load and simc20 is not None and simc20 in load:
        load_limit = load[simc20]
    robust = robust_rows(tun, evaluations, load or {}, load_limit, tau_s)
    return {"conditions": conds, "per_tuning": per, "nominal": nominal, "robustness": robustness,
            "robust": robust, "iae_vs_best": vs_best, "robustness_cost": cost,
            "load_limit": load_limit}  # fmt: skip


def meta_row(tun: Tunings, metas: list[str]) -> str:
    """The nominal table's row of the pretrained agent's runs."""
    eps = sorted({e for n in metas if (e := tun[n].episodes) is not None})
    ep = "/".join(str(e) for e in eps) or "?"
    return f"meta-RL (pretrained), {ep} episodes ({len(metas)} runs)"


def meta_note(tab: dict[str, Any]) -> str | None:
    """What the verdict says of the pretrained agent's row: beside RL's (from scratch), SIMC
    Tc=20's and the best PID's; None without the row. A note, not one of the paper's checks."""
    nom = tab["nominal"]
    key = next((k for k in nom if k.startswith("meta-RL (")), None)
    if key is None:
        return None
    m = nom[key]["iae"]
    parts = [f"{key}: IAE {m[0]:.2f} ± {m[1]:.2f}"]
    rl_key = next((k for k in nom if k.startswith("RL (")), None)
    if rl_key is not None:
        parts.append(f"RL from scratch {nom[rl_key]['iae'][0]:.2f} ± {nom[rl_key]['iae'][1]:.2f}")
    if "SIMC Tc=20" in nom:
        parts.append(f"SIMC Tc=20 {nom['SIMC Tc=20']['iae'][0]:.2f}")
    r = tab.get("iae_vs_best", {}).get("nominal", {}).get(key)
    if r is not None:
        against = tab["iae_vs_best"].get("against") or "the best PID"
        parts.append(f"{r:.2f} times {against}'s nominal IAE")
    return "; ".join(parts)


def ordering(tab: dict[str, Any], tun: Tunings) -> dict[str, Any]:
    """The paper's ordering on our rig: RL beats SIMC Tc=20 and the relay's slow rule (the
    paper's Accutune III) on IAE and ISE at comparable TV and % OS to SIMC's, and the relay
    tuner has the worst TV_u of the nominal table's rows (RL's row the mean of its runs). Each
    check says what it compared and by how much."""
    nom = tab["nominal"]
    rl_key = next((k for k in nom if k.startswith("RL (")), None)
    simc_key = "SIMC Tc=20"
    checks: list[dict[str, Any]] = []
    if rl_key is None or simc_key not in nom:
        return {"reproduced": False, "checks": [], "missing": "RL runs or SIMC Tc=20"}
    rl, simc = nom[rl_key], nom[simc_key]

    def check(name: str, holds: bool, text: str) -> None:
        checks.append({"check": name, "holds": bool(holds), "detail": text})

    def vs(a: float, b: float) -> str:
        return f"{a:.2f} vs {b:.2f}, {100 * (a - b) / b:+.1f} %"

    for k in ("iae", "ise"):
        check(f"RL beats SIMC Tc=20 on {HEADERS[k]}", rl[k][0] < simc[k][0],
              f"RL vs SIMC: {vs(rl[k][0], simc[k][0])}")  # fmt: skip
    slow = next((t.label for t in tun.values() if t.mode == "slow"), None)
    if slow is not None and slow in nom:
        for k in ("iae", "ise"):
            check(f"RL beats {slow} (the paper's Accutune III) on {HEADERS[k]}",
                  rl[k][0] < nom[slow][k][0],
                  f"RL vs {slow}: {vs(rl[k][0], nom[slow][k][0])}")  # fmt: skip
    check("RL's TV comparable to SIMC's", rl["tv"][0] <= TV_RATIO * simc["tv"][0],
          f"RL {rl['tv'][0]:.2f} vs SIMC {simc['tv'][0]:.2f}, {rl['tv'][0] / simc['tv'][0]:.2f}x "
          f"(comparable: at most {TV_RATIO:g}x)")  # fmt: skip
    check("RL's % OS comparable to SIMC's", rl["os_pct"][0] <= simc["os_pct"][0] + OS_POINTS,
          f"RL {rl['os_pct'][0]:.2f} vs SIMC {simc['os_pct'][0]:.2f}, "
          f"{rl['os_pct'][0] - simc['os_pct'][0]:+.2f} points (comparable: at most {OS_POINTS:g} above)")  # fmt: skip
    # the rows of the nominal table, as the paper's table compares them: RL as the mean of its
    # runs (as the IAE and ISE checks take it), not each run against the relay
    relay = {t.label for t in tun.values() if t.family == "relay"}
    # the paper's rows only: the pretrained agent's is a note beside the ordering, not in it
    peers = {t.label for t in tun.values() if t.family == "robust_best"}
    others = {label: row["tv_u"][0] for label, row in nom.items()
              if label not in relay | peers and not label.startswith("meta-RL (")}  # fmt: skip
    top = max(others, key=lambda k: others[k]) if others else "none"
    worst_other = others.get(top, float("nan"))
    for t in tun.values():
        if t.family == "relay" and t.label in nom:
            tvu = nom[t.label]["tv_u"][0]
            role = " (the paper's Accutune III mode)" if t.mode == "slow" else ""
            check(f"{t.label}{role} has the worst TV_u", tvu > worst_other,
                  f"{t.label} vs the highest other row ({top}): {vs(tvu, worst_other)}")  # fmt: skip
    relay_checks = [c for c in checks if "worst TV_u" in c["check"]]
    core = [c for c in checks if c not in relay_checks]
    reproduced = all(c["holds"] for c in core) and any(c["holds"] for c in relay_checks)
    note = meta_note(tab)
    return {"reproduced": reproduced, "checks": checks, **({"meta": note} if note else {})}


# ----- files ------------------------------------------------------------------------------
def _fmt(v: float, k: str) -> str:
    if math.isnan(v):
        return "n/a"
    return f"{v:.1f}" if k == "st_s" else f"{v:.2f}"


def _cell(c: Sequence[float], k: str) -> str:
    m, s = c
    return _fmt(m, k) if s == 0 or math.isnan(s) else f"{_fmt(m, k)} ± {_fmt(s, k)}"


def _md_table(head: Sequence[str], rows: Iterable[Sequence[str]]) -> list[str]:
    def line(cells: Sequence[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    return [line(head), "|" + "---|" * len(head), *(line(r) for r in rows)]


def _write_csv(path: Path, head: Sequence[str], rows: Iterable[Sequence[Any]]) -> None:
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(head)
        w.writerows(rows)


def _blank(v: object) -> object:
    return "" if v is None else v


def write_csvs(results: StudyResults, tab: dict[str, Any], out: Path) -> dict[str, str]:
    files = {}
    tun = results.tunings
    p = out / "tunings.csv"
    cols = ("kp", "ki", "kd", "ktau", "gain", "reset", "rate", "ms", "ms_check")
    _write_csv(p, ("tuning", "label", "family", *cols),
               [(n, t.label, t.family, *(_blank(getattr(t, c)) for c in cols)) for n, t in tun.items()])  # fmt: skip
    files["tunings"] = str(p)
    p = out / "metrics.csv"
    _write_csv(p, ("tuning", "label", "family", "condition", *METRICS),
               [(n, tun[n].label, tun[n].family, c, *(m[k] for k in METRICS))
                for n, cs in tab["per_tuning"].items() for c, m in cs.items()])  # fmt: skip
    files["metrics"] = str(p)
    for key in ("nominal", "robustness"):
        p = out / f"{key}.csv"
        head = ["method", *(f"{k}_{s}" for k in METRICS for s in ("mean", "std")), "iae_vs_best"]
        vb = tab.get("iae_vs_best", {}).get(key, {})
        _write_csv(p, head, [(name, *(v for k in METRICS for v in row[k]), vb.get(name, ""))
                             for name, row in tab[key].items()])  # fmt: skip
        files[key] = str(p)
    if tab.get("robust"):
        p = out / "robust.csv"
        keys = list(next(iter(tab["robust"].values())))
        _write_csv(p, ("method", *keys),
                   [(name, *(_blank(r[k]) for k in keys)) for name, r in tab["robust"].items()])  # fmt: skip
        files["robust"] = str(p)
    p = out / "learning_curve.csv"
    rows = []
    for run, tr in results.training.items():
        curve = {c.episode: c.as_dict() for c in tr.curve}
        for h in tr.history:
            c = curve.get(h.episode, {})
            rows.append((run, h.episode, h.kp, h.ki, h.kd, h.ktau, _blank(h.iae), _blank(h.ret),
                         *(c.get(k, "") for k in EVAL_METRICS)))  # fmt: skip
    _write_csv(p, ("run", "episode", "kp", "ki", "kd", "ktau", "train_iae", "train_return",
                   *(f"eval_{k}" for k in EVAL_METRICS)), rows)  # fmt: skip
    files["learning_curve"] = str(p)
    return files


def report_md(results: StudyResults, out: Path, tab: dict[str, Any], verdict: dict[str, Any],
              figures: dict[str, str]) -> str:  # fmt: skip
    cfg, model, tun = results.config, results.model, results.tunings
    lines = [
        "# tanklab reproduce: the paper's study on the virtual rig",
        "",
        f"Started {results.started}; the whole study took **{results.wall_s / 60:.1f} min** "
        f"of wall time on this machine ({os.cpu_count()} CPUs), the emulator at speed "
        f"`{cfg['speed']}` in lockstep with the HMI. {cfg['episodes']} training episodes of "
        f"{cfg['hold_s']:g} s per RL run, {cfg['seeds']} seed(s) per RL experiment, evaluation "
        f"steps of {cfg['eval_hold_s']:g} s (60, 65, 60, 63 cm), measurement noise "
        f"{cfg['noise_cm']:g} cm. Everything ran through Modbus/TCP against the soft-PLC.",
        "",
        "## Verdict: the paper's ordering",
        "",
    ]
    if verdict["reproduced"]:
        lines.append(
            "**Reproduced**: every check below holds (the TV_u check needs one relay mode)."
        )
    else:
        lines.append("**Not reproduced on this rig**: the checks marked ✗ below fail; "
                     "the numbers are as measured.")  # fmt: skip
    lines.append("")
    lines += [
        f"- {'✓' if c['holds'] else '✗'} {c['check']}: {c['detail']}" for c in verdict["checks"]
    ]
    if verdict.get("meta"):
        lines += ["", "Beside the paper's agent, the pretrained one (`rl-agent train --pretrained`, "
                  "not part of the paper's ordering): " + verdict["meta"] + "."]  # fmt: skip
    lines += ["", "## The fitted models (step test, flow setpoint -> level)", ""]
    fits: list[tuple[str, ...]] = [("ours (fitted)", f"{model.k:.3f}", f"{model.tau:.2f}", "", f"{model.theta:.2f}",
             f"{model.rms:.4f}", f"{model.r2:.5f}")]  # fmt: skip
    lag = results.check_model
    if lag is not None:
        fits.append((
            "ours, second lag (the agent's stability check)", f"{lag.k:.3f}", f"{lag.tau:.2f}",
            f"{lag.tau2:.2f}", f"{lag.theta:.2f}", f"{lag.rms:.4f}", f"{lag.r2:.5f}",
        ))  # fmt: skip
    fits.append(("paper", f"{paper.MODEL['K']:.2f}", f"{paper.MODEL['tau']:.2f}", "",
                 f"{paper.MODEL['theta']:.2f}", "", ""))  # fmt: skip
    lines += _md_table(
        ("", "K (cm/%)", "tau (s)", "tau2 (s)", "theta (s)", "rms (cm)", "R^2"), fits
    )
    relay = results.relay
    if relay.error is not None or relay.ku is None:
        lines += ["", f"Relay test: **aborted** ({relay.error})."]
    else:
        lines += ["", f"Relay test: Ku {relay.ku:.3f}, Pu {relay.pu_s:.1f} s "
                      f"(relay ±{relay.d:g} %, limit cycle amplitude {relay.amplitude:.3f} cm)."]  # fmt: skip
    lines += ["", "## Tunings", "", "SIMC from the fitted FOPDT model. Ms for the incremental "
              "PID with its filter as the PLC runs it: against the FOPDT model (as the paper's), "
              "and against the second-lag model, the one the agent's stability check holds "
              "at or below its limit (it follows the rig's frequency response more closely).", ""]  # fmt: skip
    lines += _md_table(
        ("tuning", "kp", "ki (1/s)", "kd (s)", "Gain", "Reset (1/min)", "Rate (min)", "Ms",
         "Ms (second lag)"),
        [(t.label, f"{t.kp:.4f}", f"{t.ki:.5f}", f"{t.kd:.4f}", f"{t.gain:.4f}",
          f"{t.reset:.4f}", f"{t.rate:.5f}", f"{t.ms:.3f}",
          "" if t.ms_check is None else f"{t.ms_check:.3f}") for t in tun.values()],
    )  # fmt: skip
    lines += ["", "## Nominal performance (the paper's nominal table beside ours)", "",
              "Normalised metrics averaged over the evaluation's step changes; RL is the mean ± "
              "std over its runs.", ""]  # fmt: skip
    ratio = tab.get("iae_vs_best", {})

    def vs_best(table: str, name: str, src: str) -> str:
        r = ratio.get(table, {}).get(name) if src == "ours" else None
        return "" if r is None else f"{r:.2f}"

    pairs = [(k, v, "ours") for k, v in tab["nominal"].items()]
    pairs += [(k, v, "paper") for k, v in paper.NOMINAL.items()]
    lines += _md_table(
        ("method", "source", *(HEADERS[k] for k in METRICS), "IAE / best"),
        [(name, src, *(_cell(row[k], k) for k in METRICS), vs_best("nominal", name, src))
         for name, row, src in pairs],
    )  # fmt: skip
    best = next((t for t in tun.values() if t.family == "best"), None)
    if best is not None:
        kd_hi = GainBounds().kd[1]
        bound = (
            f"It lies within the agent's bounds ([agent.bounds], kd <= {kd_hi:g} s)."
            if best.kd <= kd_hi
            else f"Its kd ({best.kd:.1f} s) is above the agent's bound of {kd_hi:g} s. The "
            "bound stays: a bound of 60 s let the agent climb to kd 36-56 s, where the sensor "
            "noise costs more than the derivative gains, and end 1.20 times the best PID in "
            "median over ten seeds (docs/design-notes.md, variant kd60)."
        )
        lines += ["", f"The nominal best PID was found by the oracle "
                      f"(`loopmath.oracle`: a direct search from the step test's models, "
                      f"{results.searches['best'].budget if 'best' in results.searches else 0} "
                      f"evaluations at most, each the paper's sequence on the batched rig, "
                      f"noise-free; its row is measured over Modbus): {best.label}, "
                      f"kp {best.kp:.3f}, ki {best.ki:.5f}, kd {best.kd:.2f} s. {bound}"]  # fmt: skip
    rbest = next((t for t in tun.values() if t.family == "robust_best"), None)
    if rbest is not None:
        n = results.searches["robust_best"].budget if "robust_best" in results.searches else 0
        lines += ["", f"IAE / best is against the robust best PID: the oracle on the robust "
                      f"merit (`hmi-client tune best --robust`, here on the batched rig without "
                      f"noise, {n} evaluations at most): kp {rbest.kp:.3f}, ki {rbest.ki:.5f}, "
                      f"kd {rbest.kd:.2f} s. See \"Robust performance\" below."]  # fmt: skip
    elif best is not None:
        lines += ["", "IAE / best is against the nominal best PID."]
    lines += ["", "TV and TV_u beside the paper's: see docs/design-notes.md (\"Sensor noise\") for "
              "why a PI on this loop cannot show both the paper's TV (about 1.5) and its TV_u "
              "(about 9) under the paper's normalisation.", ""]  # fmt: skip
    lines += ["", "## Robustness (mean ± std over nominal, top valve at 50 %, flow kp halved)", ""]
    by_row = {t.label: t.paper_row for t in tun.values()}
    rows = []
    for name, row in tab["robustness"].items():
        rows.append((name, "ours", *(_cell(row[k], k) for k in METRICS),
                     vs_best("robustness", name, "ours")))  # fmt: skip
        pr = by_row.get(name)
        if pr and pr in paper.ROBUSTNESS:
            rows.append((pr, "paper", *(_cell(paper.ROBUSTNESS[pr][k], k) for k in METRICS), ""))
    lines += _md_table(("method", "source", *(HEADERS[k] for k in METRICS), "IAE / best"), rows)
    lines += robust_md(results, tab)
    lines += ["", "## Figures", ""]
    lines += [f"![{k}]({Path(v).relative_to(out)})" for k, v in figures.items()]
    lines += ["", "## Files", "",
              "- `results.json`: every number above, the tables and the verdict",
              "- `tunings.csv`, `metrics.csv` (every tuning × condition), `nominal.csv`, `robust.csv`, "
              "`robustness.csv`, `learning_curve.csv`",
              f"- raw process data of every run (HMI recorder CSV + events): `{results.data}`",
              "- logs of the emulator: `logs/plc.log`", ""]  # fmt: skip
    return "\n".join(lines)


def robust_md(results: StudyResults, tab: dict[str, Any]) -> list[str]:
    """The robust-performance section: each tuning's IAE (% OS) under each condition, the
    merit, the load step, Ti/tau and the constraints, and what robustness costs."""
    rob = tab.get("robust") or {}
    if not rob:
        return []
    limit = tab.get("load_limit")
    lines = ["", "## Robust performance (the merit the tuners aim at: `loopmath.robust`)", "",
             "IAE (% OS) under each condition, over Modbus as above; the merit is their mean. "
             "The load step (outflow valve 100 -> 70 % and back at 63 cm, 1,200 s each) is "
             "run on the batched rig without noise"
             + (f", against SIMC Tc = 20's {limit:.0f} cm s" if limit else "")
             + f". Ti / tau is kp/ki over the step test's tau ({results.model.tau:.1f} s). A "
             "tuning meets the constraints with % OS <= 10 nominal and <= 20 perturbed and a "
             "load IAE no worse than the reference's, as measured: within half a point of % OS "
             "and 1 % of load IAE.", ""]  # fmt: skip
    vb = tab.get("iae_vs_best", {}).get("robustness", {})

    def cell(r: dict[str, Any], c: str) -> str:
        return f"{_fmt(r[f'iae_{c}'], 'iae')} ({_fmt(r[f'os_{c}'], 'os_pct')})"

    by_label = {t.label: (n, t) for n, t in results.tunings.items()}

    def ms_cells(name: str) -> tuple[str, str]:
        n, t = by_label[name]
        rig = results.rig_ms.get(n, {})
        on_rig = "/".join(f"{rig[c]:.2f}" for c in ("nominal", "valve50", "flowkp50") if c in rig)
        lag = "n/a" if t.ms_check is None else f"{t.ms_check:.2f}"
        return on_rig or "n/a", f"{t.ms:.2f} / {lag}"

    rows = []
    for name, r in rob.items():
        ok = r["feasible"]
        rows.append((
            name, cell(r, "nominal"), cell(r, "valve50"), cell(r, "flowkp50"),
            _fmt(r["merit"], "iae"), "n/a" if math.isnan(r["load_iae"]) else f"{r['load_iae']:.0f}",
            _fmt(r["load_ratio"], "iae"), _fmt(r["ti_over_tau"], "iae"), *ms_cells(name),
            "n/a" if ok is None else "yes" if ok else "no",
            "" if name not in vb else f"{vb[name]:.2f}",
        ))  # fmt: skip
    lines += _md_table(
        ("tuning", "nominal", "valve 50 %", "flow Gain / 2", "merit", "load IAE (cm s)",
         "load / SIMC Tc=20", "Ti / tau", "Ms rig: nominal/valve/flow", "Ms FOPDT / 2nd lag",
         "meets", "IAE / best"), rows,
    )  # fmt: skip
    lines += ["", "Ms on the rig is each tuning's on the rig's own sampled frequency response "
                  "under each condition (sine tests on the soft-PLC's scan, noise-free: "
                  "`plc_emulator.frequency`); beside it, its Ms on the step test's two models."]  # fmt: skip
    cost = tab.get("robustness_cost")
    if cost is not None:
        lines += ["", f"What robustness costs: the robust best's nominal IAE is {cost:.2f} times "
                      "the nominal best's."]  # fmt: skip
    return lines


def write(results: StudyResults, out: Path) -> dict[str, Any]:
    """Every file of the report; returns results.json's content: the results with the tables,
    verdict and paths added."""
    from tanklab import figures as figs

    out.mkdir(parents=True, exist_ok=True)
    tab = tables(results.tunings, results.evaluations, results.load, results.load_limit,
                 results.model.tau)  # fmt: skip
    verdict = ordering(tab, results.tunings)
    files = write_csvs(results, tab, out)
    fig_paths = figs.all_figures(results, out / "figures")
    full = {
        **results.as_json(),
        "out": str(out),
        "tables": {
            k: tab[k]
            for k in ("conditions", "per_tuning", "nominal", "robustness", "robust",
                      "iae_vs_best", "robustness_cost", "load_limit")
        },
        "verdict": verdict,
        "paper": {"model": paper.MODEL, "nominal": paper.NOMINAL, "robustness": paper.ROBUSTNESS},
        "files": {**files, "figures": fig_paths, "report": str(out / "report.md")},
    }
    (out / "report.md").write_text(
        report_md(results, out, tab, verdict, fig_paths), encoding="utf-8"
    )
    tmp = out / "results.json.tmp"
    tmp.write_text(json.dumps(_json_safe(full), indent=2, allow_nan=False), encoding="utf-8")
    os.replace(tmp, out / "results.json")
    return full


def _json_safe(x: Any) -> Any:
    """NaN (a metric that does not exist, e.g. no overshoot crossing) as null: strict JSON."""
    if isinstance(x, float):
        return None if math.isnan(x) or math.isinf(x) else x
    if isinstance(x, dict):
        return {str(k): _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    return x
