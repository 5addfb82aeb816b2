"""The sample block's one declaration: what the map, the scan and the recorder derive from it."""

from __future__ import annotations

import dataclasses

from hc900 import Access, DataType, builtin_map, sample
from hc900.sample import LevelSample
from hmi_client.data import COLUMNS, Row
from hmi_client.tags import plan_reads


def test_the_map_publishes_every_field_as_one_read_only_block() -> None:
    regmap = builtin_map()
    numbers = [f.variable for f in sample.FIELDS]
    assert numbers == sorted(set(numbers))  # each its own Variable, in order
    spans = plan_reads(regmap, [regmap[t] for t in sample.TAGS])
    assert len(spans) == 1  # one request: one consistent sample
    for f in sample.FIELDS:
        tag = regmap[f.tag]
        assert tag.access is Access.R
        assert tag.unit == f.unit
        assert tag.type is DataType(f.wire)
        assert f.description in tag.description


def test_every_source_is_a_tag_of_the_map_but_the_one_it_does_not_publish_live() -> None:
    regmap = builtin_map()
    assert [f.source for f in sample.FIELDS if f.source not in regmap] == ["loop1.u_hat"]


def test_the_recorded_row_is_the_sample_plus_what_the_recorder_adds() -> None:
    assert COLUMNS[: len(sample.FIELDS)] == tuple(f.name for f in sample.FIELDS)
    assert issubclass(Row, LevelSample)
    values = {f.tag: 7.0 for f in sample.FIELDS}
    latched = LevelSample.from_values(values)
    assert isinstance(latched.scan, int) and isinstance(latched.pv, float)
    assert dataclasses.astuple(latched) == tuple(f.kind(7.0) for f in sample.FIELDS)
