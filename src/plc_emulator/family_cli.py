"""``plc-emulator family``: the family of tanks the soft-PLC can serve.

    plc-emulator family --describe [--models 40] [--json]
    plc-emulator family --sample N --seed S --out DIR
    plc-emulator family --heldout --out DIR

Member files are what ``plc-emulator serve --plant FILE`` and ``[plc.plant]`` take.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np

from twotank import batch, family
from twotank.tank import Tank


def run(args: argparse.Namespace) -> int:
    if args.describe:
        return _describe(args.models, args.seed, as_json=args.json)
    if args.out is None:
        print(
            "plc-emulator: error: --out: give the directory for the member files", file=sys.stderr
        )
        return 2
    if args.sample is not None:
        if args.sample < 1:
            print(
                f"plc-emulator: error: --sample: need at least 1, not {args.sample}",
                file=sys.stderr,
            )
            return 2
        tanks = family.sample(args.sample, args.seed)
        what = f"training member {{i}} of the tanklab family (sample --seed {args.seed})"
    else:
        tanks = family.heldout()
        what = f"held-out member {{i}} of the tanklab family ({family.HELDOUT})"
    try:
        args.out.mkdir(parents=True, exist_ok=True)
        for i, t in enumerate(tanks):
            path = Path(args.out) / f"tank-{i:03d}.toml"
            path.write_text(t.as_toml(what.format(i=i)), encoding="utf-8")
    except OSError as exc:
        print(f"plc-emulator: error: --out: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {len(tanks)} member files to {args.out}")
    return 0


def describe(models: int, seed: int) -> dict[str, Any]:
    """The ranges, and the FOPDT models of ``models`` training members and the held-out split
    (each from its open-loop step test on the batched simulator)."""
    tanks = family.sample(models, seed) + family.heldout()
    tested = batch.step_test(tanks)
    fits = [m.fopdt for m in tested]
    k_pct = [m.fopdt.k_pct for m in tested]

    def span(xs: list[float]) -> dict[str, float]:
        return {"min": float(np.min(xs)), "median": float(np.median(xs)), "max": float(np.max(xs))}

    return {
        "ranges": [_range(r) for r in family.RANGES],
        "paper_rig": Tank().model_dump(),
        "heldout": {"name": family.HELDOUT, "size": family.HELDOUT_SIZE},
        "fopdt": {
            "members": len(tanks),
            "K_cm_per_pct": span([m.k for m in fits]),
            "K_pct_per_pct": span(k_pct),
            "tau_s": span([m.tau for m in fits]),
            "theta_s": span([m.theta for m in fits]),
            "theta_over_tau": span([m.theta / m.tau for m in fits]),
        },
    }


def _range(r: family.Range) -> dict[str, Any]:
    out: dict[str, Any] = {"field": r.field, "lo": r.lo, "hi": r.hi, "scale": r.scale}
    out["unit"] = r.unit
    if r.choices:
        out["choices"] = list(r.choices)
    return out


def _describe(models: int, seed: int, *, as_json: bool) -> int:
    if models < 1:
        print(f"plc-emulator: error: --models: need at least 1, not {models}", file=sys.stderr)
        return 2
    d = describe(models, seed)
    if as_json:
        print(json.dumps(d))
        return 0
    print("The tanklab family of two-tank rigs (the paper's rig is a member):")
    for r in d["ranges"]:
        rng = (
            ", ".join(f"{c:g}" for c in r["choices"])
            if "choices" in r
            else f"{r['lo']:g} .. {r['hi']:g} ({r['scale']})"
        )
        print(f"  {r['field']:<13} {rng:<28} {r['unit']}")
    f = d["fopdt"]
    print(
        f"\nFOPDT equivalents, from the step tests of {f['members']} members "
        f"({models} sampled with seed {seed}, and the held-out split {d['heldout']['name']}):"
    )
    for key, label in (
        ("K_cm_per_pct", "K, cm per % of flow span"),
        ("K_pct_per_pct", "K, % of level span per %"),
        ("tau_s", "tau, s"),
        ("theta_s", "theta, s"),
        ("theta_over_tau", "theta / tau"),
    ):
        v = f[key]
        print(f"  {label:<27} {v['min']:9.3g} .. {v['max']:<9.3g} (median {v['median']:.3g})")
    print("\nThe paper's rig: K 3.44 cm/%, tau 301 s, theta 9.2 s (the paper's own fit).")
    return 0
