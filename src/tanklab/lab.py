"""``tanklab lab``: the PLC emulator, the HMI (training schedule), the dashboard and the agent,
each its own process on 127.0.0.1, then an evaluation of the start and the tuned gains against
SIMC Tc = 20, summarised in ``OUT/summary.json``."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from hc900 import Tuning, paper_start
from hmi_client.analysis.evaluation import Evaluation
from hmi_client.config import PlcConnection
from hmi_client.dashboard.access import new_token
from hmi_client.experiments import evaluate
from labcore import logs, speed
from labcore.speed import Speed
from rl_agent.history import HISTORY_FILE, EpisodeLog, read_history
from tanklab.paper import SIMC_TC20
from tanklab.parts import (
    MAX_RESTARTS,
    Part,
    died,
    free_port,
    plc_core,
    realtime_allowed,
    stop_all,
    wait_for_port,
)
from tanklab.results import HistoryPoint, TrainingRun


class LabConfig(BaseModel):
    """The ``[lab]`` section of lab.toml (env ``TANKLAB_LAB_*``), overridden by flags."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    speed: Speed = Field(default=50.0, description="plant seconds per wall second, or max")
    episodes: int = Field(default=12, ge=1, le=1000, description="training episodes")
    out: Path = Field(default=Path("out/lab"), description="directory for data, logs, summary")
    overwrite: bool = Field(
        default=False, description="replace what a previous lab run left in out (else refused)"
    )
    http_port: int = Field(
        default=8080, ge=0, le=65535, description="dashboard port (0 = any free port)"
    )
    plc_port: int = Field(
        default=0, ge=0, le=65535, description="Modbus port of the emulator (0 = any free port)"
    )
    init_kp: float = Field(
        default=4.0, gt=0, description="agent's initial kp (ki = kp/60, kd = 0.01 kp)"
    )
    pretrained: str | None = Field(
        default=None,
        description="the agent starts from this pretrained context tuner ('shipped': the one "
        "in the package; rl-agent train --pretrained); none: the paper's agent from scratch",
    )
    hold_s: float = Field(default=240.0, gt=0, description="plant seconds per training episode")
    eval_hold_s: float = Field(
        default=240.0, gt=0, description="plant seconds per evaluation step (the paper: 240)"
    )
    seed: int = Field(default=0, ge=0, description="seed of the emulator's noise and the agent")
    evaluate: bool = Field(
        default=True, description="evaluate start, tuned and SIMC gains at the end"
    )
    plc_core: bool = Field(
        default=True,
        description="give the soft-PLC a CPU of its own, the other parts the rest (Linux, 2+ CPUs)",
    )
    plc_realtime: int = Field(
        default=50,
        ge=0,
        le=99,
        description="SCHED_FIFO priority of the soft-PLC's paced scan, where the OS allows it "
        "(root or CAP_SYS_NICE; not at speed max); 0 = the normal scheduler",
    )


class Lab:
    def __init__(self, cfg: LabConfig, *, config_file: Path | None = None) -> None:
        self.cfg = cfg
        self.out = cfg.out
        self.data = self.out / "data"
        self.logs = self.out / "logs"
        self.port = cfg.plc_port or free_port()
        self.http_port = cfg.http_port if cfg.http_port else free_port()
        self.token = os.environ.get("TANKLAB_DASHBOARD_TOKEN") or new_token()
        self.config_file = config_file
        self.parts: list[Part] = []
        self._stop = False
        # A paced scan waits out its last ms awake (plc_emulator.scan); on a core of its own no
        # other part preempts it (bench.soak: overruns at speed 50, see docs/design-notes.md)
        self.cpus = plc_core() if cfg.plc_core else None
        # and under SCHED_FIFO not even the kernel's own threads do (docs/design-notes.md)
        self.realtime = (
            cfg.plc_realtime if cfg.speed != "max" and realtime_allowed(cfg.plc_realtime) else 0
        )

    def _part(
        self,
        name: str,
        *args: str,
        expected_exit: bool = False,
        env: dict[str, str] | None = None,
        restart_args: tuple[str, ...] = (),
    ) -> Part:
        conf = ["--config", str(self.config_file)] if self.config_file else []
        cpus = None if self.cpus is None else self.cpus[0 if name == "plc" else 1]
        part = Part(
            name, [*args, *conf], self.logs / f"{name}.log", expected_exit=expected_exit,
            env=env or {}, restart_args=list(restart_args), cpus=cpus,
        )  # fmt: skip
        self.parts.append(part)
        return part

    def _say(self, text: str) -> None:
        print(text, file=sys.stderr, flush=True)

    def run(self) -> int:
        cfg = self.cfg
        self.out.mkdir(parents=True, exist_ok=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, self._on_signal)
        if self.cpus is not None:  # the lab itself (watching, then evaluating) keeps off it too
            os.sched_setaffinity(0, self.cpus[1])
        port = str(self.port)
        plc = self._part(
            "plc",
            "plc_emulator.cli",
            "serve",
            "--port",
            port,
            "--speed",
            speed.text(cfg.speed),
            "--seed",
            str(cfg.seed),
            "--log-json",
            "--log-level",
            "warning",
            *(["--realtime", str(self.realtime)] if self.realtime else []),
        )
        dash = self._part(
            "dashboard",
            "hmi_client.cli",
            "dashboard",
            "--port",
            port,
            "--http-port",
            str(self.http_port),
            "--audit-log",
            str(self.logs / "dashboard-audit.jsonl"),
            "--log-level",
            "warning",
            env={"TANKLAB_DASHBOARD_TOKEN": self.token},  # not in argv, where ps shows it
        )
        agent = self._part(
            "agent",
            "rl_agent.cli",
            "train",
            "--port",
            port,
            "--data",
            str(self.data),
            "--episodes",
            str(cfg.episodes),
            "--init-kp",
            f"{cfg.init_kp:g}",
            "--seed",
            str(cfg.seed),
            *(("--pretrained", cfg.pretrained) if cfg.pretrained else ()),
            "--json",
            expected_exit=True,
            restart_args=("--resume",),  # from its checkpoint
        )
        hmi = self._part(
            "hmi",
            "hmi_client.cli",
            "run",
            "train",
            "--episodes",
            str(cfg.episodes),
            "--hold-s",
            f"{cfg.hold_s:g}",
            "--wait-for-gains",
            "--out",
            str(self.data),
            "--port",
            port,
            "--json",
            expected_exit=True,
            restart_args=("--resume",),  # the schedule from events.jsonl
        )
        t0 = time.monotonic()
        try:
            plc.start()
            wait_for_port(self.port, plc)
            dash.start()
            wait_for_port(self.http_port, dash)
            self._say(
                f"tanklab: PLC on 127.0.0.1:{self.port} (speed {speed.text(cfg.speed)}"
                + (f", SCHED_FIFO {self.realtime}" if self.realtime else "")
                + "); "
                f"dashboard {self.dashboard_url}; data in {self.data}"
            )
            # no start-up order to keep: the HMI's schedule waits for the agent's hello answer
            # (hmi_client.episodes), so episode 1 runs on the agent's starting gains
            agent.start()
            hmi.start()
            self._write_parts()
            seen = 0
            while not self._stop:
                bad = died(self.parts)
                if bad is not None:
                    if bad.restarts >= MAX_RESTARTS:
                        return self._fail(bad)
                    self._restart(bad, plc)
                    continue
                seen = self._progress(seen)
                if agent.returncode == 0:
                    break
                time.sleep(0.2)
            if self._stop:
                self._say("tanklab: stopping (signal)")
                return 130
            hmi.stop()
            result = self._finish(time.monotonic() - t0)
            self._say(self._table(result))
            return 0
        except RuntimeError as exc:
            self._say(f"tanklab: {exc}")
            return 1
        finally:
            stop_all(self.parts)

    def _on_signal(self, signum: int, frame: Any) -> None:
        self._stop = True

    def _restart(self, part: Part, plc: Part) -> None:
        """Start a part that died again, as compose's ``restart: on-failure`` would: the PLC
        first (a new plc_run), the others once the PLC listens (the HMI and the agent with
        ``--resume``)."""
        last = part.tail(1)
        self._say(
            f"tanklab: {part.name} {part.why()}; restarting it "
            f"({part.restarts + 1} of {MAX_RESTARTS})"
            + (f"\n  its last line: {last}" if last else "")
        )
        if part is not plc and plc.returncode is None:
            wait_for_port(self.port, plc)  # it may itself have just come back
        part.restart()
        if part is plc:
            wait_for_port(self.port, plc)
        self._write_parts()

    def _write_parts(self) -> None:
        """OUT/parts.json: each part's pid, restarts and log (for an operator, and tests)."""
        parts = {p.name: {"pid": p.pid, "restarts": p.restarts, "log": str(p.log_path)}
                 for p in self.parts}  # fmt: skip
        tmp = self.out / "parts.json.tmp"
        tmp.write_text(json.dumps(parts, indent=2), encoding="utf-8")
        tmp.replace(self.out / "parts.json")

    def _fail(self, part: Part) -> int:
        self._say(
            f"tanklab: {part.name} {part.why()} after {part.restarts} restarts; stopping the others.\n"
            f"--- last lines of {part.log_path} ---\n{part.tail()}"
        )
        return 1

    def _progress(self, seen: int) -> int:
        rows = read_history(self.history_path)
        for i, r in enumerate(rows[seen:], start=seen + 1):
            ident = "" if r.episode == i else f" (episode id {r.episode})"
            self._say(
                f"  episode {i:3d}/{self.cfg.episodes}{ident}: kp {r.kp:.3f} "
                f"ki {r.ki:.5f} kd {r.kd:.4f}  training IAE {r.iae:7.1f} cm*s"
            )
        return len(rows)

    @property
    def dashboard_url(self) -> str:
        return f"http://127.0.0.1:{self.http_port}/?token={self.token}"

    @property
    def history_path(self) -> Path:
        return self.data / "agent" / HISTORY_FILE

    def _finish(self, wall_s: float) -> dict[str, Any]:
        cfg = self.cfg
        hist = read_history(self.history_path)
        last = hist[-1]
        start = self._start()
        tuned = {"kp": last.kp, "ki": last.ki, "kd": last.kd, "ktau": last.ktau}
        result: dict[str, Any] = {
            "initial": start, "tuned": tuned, "episodes": len(hist), "wall_s": round(wall_s, 1),
            "paths": {"data": str(self.data), "logs": str(self.logs), "gains_history": str(self.history_path),
                      "checkpoint": str(self.data / "agent" / "checkpoint.pt"), "summary": str(self.out / "summary.json")},
            "dashboard": f"http://127.0.0.1:{self.http_port}/",  # no token: a file may be shared
            "restarts": {p.name: p.restarts for p in self.parts},
        }  # fmt: skip
        evals: dict[str, Evaluation] = {}
        if cfg.evaluate:
            conn = PlcConnection(port=self.port, timeout_s=5)

            async def evaluations() -> dict[str, Evaluation]:
                return {
                    name: await evaluate(conn, g, self.out / "evaluation" / name, hold_s=cfg.eval_hold_s)
                    for name, g in (("initial", Tuning(kp=start["kp"], ki=start["ki"], kd=start["kd"])),
                                    ("tuned", Tuning(kp=tuned["kp"], ki=tuned["ki"], kd=tuned["kd"])),
                                    ("simc_tc20", SIMC_TC20))
                }  # fmt: skip

            self._say(
                "tanklab: evaluating the start, the tuned gains and SIMC Tc=20 on 60, 65, 60, 63 cm ..."
            )
            evals = asyncio.run(evaluations())
            result["metrics"] = {name: r.average.as_dict() for name, r in evals.items()}
            result["paths"]["evaluation"] = str(self.out / "evaluation")
        result["paths"]["figures"] = self._figures(hist, evals)
        (self.out / "summary.json").write_text(json.dumps(result, indent=2), encoding="utf-8")
        return result

    def _figures(self, hist: list[EpisodeLog], evals: dict[str, Evaluation]) -> dict[str, str]:
        """The study's figures for this run: training heatmap, gains, learning curve (training
        IAE) and, after an evaluation, the three evaluations on one page."""
        from tanklab import figures

        s = self._start()
        start = HistoryPoint(episode=0, kp=s["kp"], ki=s["ki"], kd=s["kd"], ktau=s["ktau"])
        run = TrainingRun(
            experiment="lab", label=f"RL kp={self.cfg.init_kp:g}", seed=self.cfg.seed,
            history=[start, *(HistoryPoint(episode=h.episode, kp=h.kp, ki=h.ki, kd=h.kd,
                                           ktau=h.ktau, ret=h.ret, iae=h.iae) for h in hist)],
            curve=[], data_dir=str(self.data),
        )  # fmt: skip
        training = {"lab": run}
        d = self.out / "figures"
        out = {
            "training_heatmap": figures.training_heatmap(training, d / "training_heatmap.png"),
            "gains": figures.gains(training, d / "gains.png"),
            "learning_curve": figures.learning_curve(training, None, d / "learning_curve.png"),
        }
        if evals:
            labels = {"initial": "initial gains", "tuned": "tuned gains", "simc_tc20": "SIMC Tc=20"}
            panels = {labels[name]: r for name, r in evals.items()}
            out["evaluation"] = figures.evaluation(panels, d / "evaluation.png")
        return out

    def _start(self) -> dict[str, float]:
        g = paper_start(self.cfg.init_kp)
        return {"kp": g.kp, "ki": g.ki, "kd": g.kd, "ktau": 0.1}

    @staticmethod
    def _table(r: dict[str, Any]) -> str:
        i, t = r["initial"], r["tuned"]
        lines = [
            f"tanklab: {r['episodes']} episodes in {r['wall_s']:.0f} s",
            f"  initial gains  kp {i['kp']:.4f}  ki {i['ki']:.5f} 1/s  kd {i['kd']:.4f} s  ktau {i['ktau']:.3f}",
            f"  tuned gains    kp {t['kp']:.4f}  ki {t['ki']:.5f} 1/s  kd {t['kd']:.4f} s  ktau {t['ktau']:.3f}",
        ]
        if "metrics" in r:
            lines.append(
                f"  {'evaluation':<12} {'IAE':>7} {'ISE':>7} {'TV':>6} {'TV_u':>6} {'%OS':>6} {'ST [s]':>7}"
                "   (IAE, ISE: of the error normalised by each step, s)"
            )
            for name, m in r["metrics"].items():
                lines.append(
                    f"  {name:<12} {m['iae']:7.2f} {m['ise']:7.2f} {m['tv']:6.2f} {m['tv_u']:6.2f} "
                    f"{m['os_pct']:6.2f} {m['st_s']:7.1f}"
                )
        if any(r.get("restarts", {}).values()):
            lines.append(
                "  restarts " + ", ".join(f"{k} {n}" for k, n in r["restarts"].items() if n)
            )
        lines.append(f"  data {r['paths']['data']}; summary {r['paths']['summary']}")
        figs = r["paths"].get("figures", {})
        if figs:
            lines.append(f"  figures {Path(next(iter(figs.values()))).parent}: {', '.join(figs)}")
        return "\n".join(lines)


def run_lab(cfg: LabConfig, *, config_file: Path | None = None) -> int:
    logs.configure(level="error", json=False)
    return Lab(cfg, config_file=config_file).run()
