"""The HMI's recorded episodes as a Minari dataset, and back: data others' offline RL can use.

``tanklab dataset export DIR --minari NAME`` writes one Minari episode per recorded episode
(``hmi_client.data``: a run of rows of one episode id; the stretches between the HMI's
episodes, id 0, are episodes too, so that the dataset holds the whole record), every
level-loop sample a step:

- observation (5, float64): PV and SP in % of the span, the error SP - PV in %, the output
  held from the sample before (%), the loop's mode (1 automatic);
- action (4, float64): the gains in force (kp %/%, ki 1/s, kd s) and the output the PID wrote
  at this sample (%): the PID is the policy, its gains its parameters;
- reward: minus the paper's cost (``rl_agent.rewards``, ``abs_du2``) of the step, |e| at the
  next sample (% of span) plus ``DU2_WEIGHT`` times the output's move squared;
- infos: ``plant_time_s`` and ``cut`` (the record broke before this sample), per observation.

Observations hold one sample more than actions (Minari's convention: the last is the state
after the last step). :func:`load_history` reads such a dataset back as a
:class:`hmi_client.historian.History`, which is what ``rl-agent offline --minari NAME`` learns
from: the project's own offline training reads the same dataset it shares.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import numpy as np

from hmi_client import historian
from hmi_client.historian import History
from rl_agent.rewards import COSTS, DU2_WEIGHT

OBS = ("pv_pct", "sp_pct", "error_pct", "out_before_pct", "auto")
ACT = ("kp", "ki", "kd", "out_pct")
MIN_STEPS = 2


def _spaces() -> tuple[Any, Any]:
    from gymnasium import spaces

    # float64, as recorded: in float32 the level loses its last digits, and a model identified
    # from them, with the proposal searched on it, moved kd by 10 % (a flat optimum)
    obs = spaces.Box(low=np.array([-50, -50, -200, 0, 0], dtype=np.float64),
                     high=np.array([150, 150, 200, 100, 1], dtype=np.float64), dtype=np.float64)  # fmt: skip
    act = spaces.Box(low=np.array([0, 0, 0, 0], dtype=np.float64),
                     high=np.array([1000, 100, 600, 100], dtype=np.float64), dtype=np.float64)  # fmt: skip
    return obs, act


def episodes_of(h: History, episode_ids: np.ndarray) -> list[dict[str, Any]]:
    """The Minari episode buffers of ``h``: one per run of rows of one episode id, in order
    (the HMI's episodes, and the stretches between them, id 0: settling, waiting), so that
    the dataset holds the whole record."""
    pv, sp = h.pct(h.pv), h.pct(h.sp)
    out: list[dict[str, Any]] = []
    change = np.flatnonzero(np.diff(episode_ids) != 0) + 1
    for a, b in zip([0, *change.tolist()], [*change.tolist(), len(episode_ids)], strict=True):
        idx = np.arange(a, b)
        ep = int(episode_ids[a])
        if len(idx) < MIN_STEPS + 1:
            continue
        before = np.concatenate([[h.out[idx[0] - 1] if idx[0] > 0 else h.out[idx[0]]], h.out[idx[:-1]]])
        obs = np.column_stack([pv[idx], sp[idx], sp[idx] - pv[idx], before, h.auto[idx]]).astype(np.float64)
        act = np.column_stack([h.kp[idx], h.ki[idx], h.kd[idx], h.out[idx]])[:-1].astype(np.float64)
        e_next = (sp[idx] - pv[idx])[1:]
        du = h.out[idx][:-1] - before[:-1]
        rew = -COSTS["abs_du2"](e_next, du, DU2_WEIGHT)
        n = len(act)
        out.append({
            "id": len(out), "observations": obs, "actions": act,
            "rewards": rew.astype(np.float64), "terminations": np.zeros(n, dtype=bool),
            "truncations": np.concatenate([np.zeros(n - 1, dtype=bool), [True]]),
            "infos": {"plant_time_s": h.t_s[idx].astype(np.float64), "cut": h.cut[idx],
                      "hmi_episode": np.full(len(idx), ep, dtype=np.int64)},
        })  # fmt: skip
    return out


def export(directory: Path, name: str, *, description: str | None = None) -> Any:
    """Write the episodes recorded in ``directory`` as the Minari dataset ``name``
    (``namespace/name-v0``, under MINARI_DATASETS_PATH or ~/.minari/datasets); the dataset.
    HistoryError for a directory without recorded episodes or a name Minari refuses."""
    import minari
    from minari.data_collector import EpisodeBuffer

    h = historian.read_recorded(directory)
    assert h.episode is not None  # the HMI's own recording carries its episode ids
    buffers = [EpisodeBuffer(**b) for b in episodes_of(h, h.episode)]
    if not buffers:
        raise historian.HistoryError(f"{directory}: no recorded episodes of {MIN_STEPS + 1} samples or more")
    obs, act = _spaces()
    from minari.storage import get_dataset_path

    where = get_dataset_path(name)
    existed = where.exists()
    try:
        with warnings.catch_warnings():
            # no environment made these data (a plant did), and the author is the project
            warnings.filterwarnings("ignore", message=".*(env_spec|eval_env|author_email).*")
            return minari.create_dataset_from_buffers(
                dataset_id=name, buffer=buffers, observation_space=obs, action_space=act,
                algorithm_name="the level loop's PID (the gains in force)", author="tanklab",
                code_permalink=f"tanklab {_version()}: rl_agent/dataset.py",
                description=description or f"{len(buffers)} episodes recorded by the tanklab "
                f"HMI ({h.source}; sample {h.dt_s:g} s; PV span {h.span[0]:g}..{h.span[1]:g})",
            data_format="hdf5",
            )  # fmt: skip
    except ValueError as e:  # a name Minari refuses, or one that exists
        raise historian.HistoryError(f"--minari {name}: {e}") from e
    except BaseException:
        if not existed:  # no half-written dataset left behind
            import shutil

            shutil.rmtree(where, ignore_errors=True)
        raise


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("tanklab")
    except metadata.PackageNotFoundError:  # pragma: no cover - run from a source tree
        return "(source tree)"


def load_history(name: str) -> History:
    """A dataset ``export`` wrote, as the history ``rl-agent offline`` reads (PV in % of the
    span, 0..100). HistoryError if Minari has no such dataset or it is not one of ours."""
    import minari

    try:
        ds = minari.load_dataset(name)
    except (FileNotFoundError, ValueError) as e:
        raise historian.HistoryError(f"--minari {name}: {e}") from e
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("t", "pv", "sp", "out", "auto", "kp", "ki", "kd", "cut")}
    for ep in ds.iterate_episodes():
        obs, act = np.asarray(ep.observations), np.asarray(ep.actions)
        if obs.ndim != 2 or obs.shape[1] != len(OBS) or act.shape[1:] != (len(ACT),):
            raise historian.HistoryError(f"--minari {name}: not a tanklab dataset "
                                         f"(observations {obs.shape}, actions {act.shape})")  # fmt: skip
        # the last observation has no action: its gains are the episode's last, its output
        # the next observation's "output before"
        act = np.vstack([act, act[-1:]]) if len(act) else act
        info = ep.infos
        parts["t"].append(np.asarray(info["plant_time_s"]))
        parts["pv"].append(obs[:, 0])
        parts["sp"].append(obs[:, 1])
        parts["auto"].append(obs[:, 4])
        parts["out"].append(obs[:, 3])  # the output before: shifted back below
        parts["kp"].append(act[:, 0])
        parts["ki"].append(act[:, 1])
        parts["kd"].append(act[:, 2])
        parts["cut"].append(np.asarray(info["cut"]).astype(bool))
    if not parts["t"]:
        raise historian.HistoryError(f"--minari {name}: no episodes")
    cat = {k: np.concatenate(v).astype(np.float64) for k, v in parts.items()}
    cat["out"] = np.roll(cat["out"], -1)  # out_k is sample k+1's "output before"
    cat = {k: v[:-1] for k, v in cat.items()}  # the very last sample's output is not known
    t = cat["t"]
    dts = np.diff(t)
    dt = float(np.median(dts[dts > 0])) if np.any(dts > 0) else 1.0
    cut = cat["cut"] > 0.5
    cut[1:] |= (dts > historian.GAP_FACTOR * dt) | (dts <= 0)
    return History(
        t_s=t - t[0], pv=cat["pv"], sp=cat["sp"], out=cat["out"], auto=cat["auto"] > 0.5,
        kp=cat["kp"], ki=cat["ki"], kd=cat["kd"], ktau=np.full(len(t), np.nan), cut=cut,
        dt_s=dt, span=(0.0, 100.0), source=f"minari:{name}",
    )  # fmt: skip
