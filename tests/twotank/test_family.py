"""The family of tanks: ranges that hold the paper's rig, a seeded sampler, a held-out split."""

from __future__ import annotations

import numpy as np

from twotank import family
from twotank.tank import Tank


def test_the_papers_rig_is_a_member_and_the_first_held_out_tank() -> None:
    assert family.in_family(Tank()) == []
    held = family.heldout()
    assert len(held) == family.HELDOUT_SIZE == 20
    assert held[0] == Tank()
    assert held == family.heldout()  # the same split every time
    assert all(family.in_family(t) == [] for t in held)


def test_a_tank_outside_the_ranges_is_named_by_its_fields() -> None:
    assert family.in_family(Tank(r_tank_cm=30.0, dead_time_s=25.0)) == ["r_tank_cm", "dead_time_s"]


def test_the_sampler_is_seeded_and_spans_the_ranges() -> None:
    a = family.sample(200, seed=3)
    assert a == family.sample(200, seed=3)
    assert a[:5] != family.sample(5, seed=4)
    assert len(set(a)) == 200
    for r in family.RANGES:
        vals = np.array([getattr(t, r.field) for t in a])
        if r.scale == "choice":
            assert set(vals) == set(r.choices), r.field
            continue
        width = r.hi - r.lo
        # 200 draws reach into the outer fifth of each end of every range
        assert r.lo <= vals.min() < r.lo + 0.2 * width, r.field
        assert r.hi - 0.2 * width < vals.max() <= r.hi, r.field


def test_training_members_are_never_held_out_nor_near_one() -> None:
    held = np.array([family._unit(t) for t in family.heldout()])
    for t in family.sample(300, seed=0):
        d = np.linalg.norm(held - family._unit(t), axis=1)
        assert d.min() >= family.HOLDOUT_RADIUS
