"""model.json: what the step test writes, SIMC's --from and the agent's --model read back."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from hmi_client.analysis.model_file import ModelFileError, read_models, write_models
from loopmath.fopdt import StepFit

FOPDT = StepFit(k=3.41, tau=301.4, theta=10.4, rms=0.12, r2=0.999)
SOPDT = StepFit(k=3.41, tau=301.1, tau2=5.77, theta=4.78, rms=0.11, r2=0.9995, second_lag=True)


def test_what_is_written_is_read_back(tmp_path: Path) -> None:
    path = tmp_path / "model.json"
    doc = write_models(path, FOPDT, SOPDT)
    assert json.loads(path.read_text()) == doc
    assert doc["K"] == 3.41 and doc["second_lag"]["tau2"] == 5.77  # FOPDT keys at the top
    assert read_models(path) == (FOPDT, SOPDT)
    write_models(path, FOPDT, None)
    assert read_models(path) == (FOPDT, None)


def test_a_file_written_by_hand_has_no_second_lag_and_no_fit_quality(tmp_path: Path) -> None:
    path = tmp_path / "model.json"
    path.write_text('{"K": 3.44, "tau": 301.19, "theta": 9.21}')
    fopdt, sopdt = read_models(path)
    assert (fopdt.k, fopdt.tau, fopdt.theta) == (3.44, 301.19, 9.21)
    assert math.isnan(fopdt.rms) and math.isnan(fopdt.r2) and sopdt is None


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("{not json", "Expecting property name"),
        ("[1, 2]", "a JSON object was expected, not list"),
        ('{"K": 3.4, "tau": 301}', "no 'theta' in it"),
        ('{"K": "3.4", "tau": 301, "theta": 9}', "'K' is '3.4', not a finite number"),
        ('{"K": 3.4, "tau": NaN, "theta": 9}', "'tau' is nan"),
        ('{"K": 3.4, "tau": 301, "theta": 9, "second_lag": 5}', "'second_lag' is 5"),
        (
            '{"K": 3.4, "tau": 301, "theta": 9, "second_lag": {"K": 3.4, "tau": 301, "theta": 5}}',
            "no 'tau2' in second_lag",
        ),
    ],
)
def test_a_bad_file_says_what_is_wrong(text: str, needle: str, tmp_path: Path) -> None:
    path = tmp_path / "model.json"
    path.write_text(text)
    with pytest.raises(ModelFileError) as info:
        read_models(path)
    assert needle in str(info.value)


def test_a_missing_file_is_a_model_file_error(tmp_path: Path) -> None:
    with pytest.raises(ModelFileError, match="No such file"):
        read_models(tmp_path / "none.json")
