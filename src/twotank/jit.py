"""The batch's compiled path: the rig's own scan, compiled by numba, one tank after another.

numba compiles the single owners themselves (``twotank.plant``'s equations and
``twotank.cascade.advance`` here, ``hc900.pid_law`` in ``loopmath.jit``) from their source:
``register_jitable`` makes each callable from compiled code without changing it for Python.
The two helpers that dispatch on float or array (``plant._sqrt_pos`` and ``plant._coeffs``)
get their float form here, as numba overloads (``pid_law.limit`` gets its own in
``loopmath.jit``). What this module adds is the loop over tanks and
scans (tank after tank, each through all its scans), the tanks' states as array rows, and each
tank's sample line (the ring buffer ``batch.RingLine`` holds for the numpy path, the same
arithmetic).

Nothing is cached on disk: a cache keyed on this file would not see a change to the equations
it compiles. The first call in a process compiles (a few seconds); ``tests/twotank/test_batch.py``
holds the two paths to each other.
"""

from __future__ import annotations

import math
from typing import Any

import numba
import numpy as np
import numpy.typing as npt
from numba.extending import overload, register_jitable

from hc900.pid_law import LoopGains, PidState
from loopmath import jit as _law  # noqa: F401  (the PID law's compiled form, registered there)
from twotank import cascade, plant
from twotank.cascade import LoopSettings, LoopState, RigSettings
from twotank.plant import PlantState, _Coeffs

F64 = npt.NDArray[np.float64]


# numba compares an overload's signature with its implementation's, annotations and all.
@overload(plant._sqrt_pos)
def _sqrt_pos_float(x: Any) -> Any:
    def impl(x: Any) -> Any:
        return math.sqrt(x) if x > 0.0 else 0.0

    return impl


@overload(plant._coeffs)
def _coeffs_folded(params: Any) -> Any:
    def impl(params: Any) -> Any:
        return params

    return impl


for _fn in (
    plant.derivatives, plant._ahead, plant._weighted, plant.step,
    cascade._pct, cascade._loop_sample, cascade.flow_sp_from_level_out, cascade.advance,
):  # fmt: skip
    register_jitable(_fn)


@numba.njit(cache=False)
def _run(
    scans: int,
    scan0: int,
    dt: float,
    every: int,
    flow_every: int,
    x: F64,  # (N, 5) plant states
    lpid: F64,  # (N, 5) level loop PidState
    lout: F64,  # (N, 2) level loop out, wsp
    fpid: F64,  # (N, 5)
    fout: F64,  # (N, 2)
    gains: F64,  # (N, 5) level kp, ki, kd, ktau, tf
    sp: F64,  # (N,)
    auto: bool,
    manual: F64,  # (N,)
    pv_hi: F64,  # (N,) level span
    fgains: F64,  # (N, 5) the flow loop's kp, ki, kd, ktau, tf
    fpv_hi: F64,  # (N,) flow span
    valve: F64,  # (N,)
    coeffs: F64,  # (N, 8)
    buf: F64,  # (L, N) sample lines
    k0: int,
    delays: npt.NDArray[np.int64],  # (N,)
    noise: F64,  # (scans, N) or (0, N): none
    rec_pv: F64,  # (samples, N) out: what the level loop saw at each sample
    rec_sp: F64,
    rec_out: F64,
) -> int:
    n_tanks = x.shape[0]
    length = buf.shape[0]
    noisy = noise.shape[0] > 0
    recording = rec_pv.shape[0] > 0
    rows = 0
    # tank after tank, each through all its scans: a tank's state stays in registers (the tanks
    # do not interact, so the order is free; the numpy path runs scan after scan)
    for i in range(n_tanks):
        xs = PlantState(x[i, 0], x[i, 1], x[i, 2], x[i, 3], x[i, 4])
        lv = LoopState(PidState(lpid[i, 0], lpid[i, 1], lpid[i, 2], lpid[i, 3], lpid[i, 4]),
                       lout[i, 0], lout[i, 1])  # fmt: skip
        fl = LoopState(PidState(fpid[i, 0], fpid[i, 1], fpid[i, 2], fpid[i, 3], fpid[i, 4]),
                       fout[i, 0], fout[i, 1])  # fmt: skip
        fg = LoopGains(fgains[i, 0], fgains[i, 1], fgains[i, 2], fgains[i, 3], fgains[i, 4])
        settings = RigSettings(
            LoopSettings(LoopGains(gains[i, 0], gains[i, 1], gains[i, 2], gains[i, 3], gains[i, 4]),
                         every, sp[i], auto, False, manual[i], 0.0, 100.0, 0.0, pv_hi[i]),
            LoopSettings(fg, flow_every, 0.0, True, True, 0.0, 0.0, 100.0, 0.0, fpv_hi[i]),
            valve[i], True,
        )  # fmt: skip
        c = _Coeffs(coeffs[i, 0], coeffs[i, 1], coeffs[i, 2], coeffs[i, 3], coeffs[i, 4],
                    coeffs[i, 5], coeffs[i, 6], coeffs[i, 7])  # fmt: skip
        d = delays[i]
        row = 0
        for s in range(scans):
            n = scan0 + s
            k = k0 + s
            seen = xs.meas_cm if d == 0 else buf[(k - d) % length, i]
            if length > 1:
                buf[k % length, i] = xs.meas_cm
            pv = seen + (noise[s, i] if noisy else 0.0)
            xs, lv, fl = cascade.advance(xs, lv, fl, n, settings, dt, c, pv, 0.0)
            if recording and n % every == 0:
                rec_pv[row, i] = pv
                rec_sp[row, i] = lv.wsp
                rec_out[row, i] = lv.out
                row += 1
        for j in range(5):
            x[i, j] = xs[j]
            lpid[i, j] = lv.pid[j]
            fpid[i, j] = fl.pid[j]
        lout[i, 0], lout[i, 1] = lv.out, lv.wsp
        fout[i, 0], fout[i, 1] = fl.out, fl.wsp
        rows = row
    return rows
