"""The Linux plant in the sweeps: a column of `aqm validate` and a plant of `aqm compare`, never a
default (its cells run in real time), with the values a linux cell needs."""

import argparse

import pytest

from aqm_bringup import compare, validate
from aqm_common.params import ParameterError


def _args(module, argv):
    p = argparse.ArgumentParser()
    module.add_arguments(p, "x")
    return p.parse_args(argv)


def test_a_linux_column_is_the_linux_model_in_real_time():
    assert validate.column_plant_values("linux") == {"model": "linux", "real_time_factor": 1.0}
    assert validate.column_plant_values("linux_cubic") == {"model": "linux", "linux_tcp": "cubic",
                                                           "real_time_factor": 1.0}
    assert validate.column_plant_values("fluid") == {"model": "fluid"}


def test_the_linux_plant_is_never_a_default(monkeypatch):
    monkeypatch.setattr(compare, "plant_models", lambda: {"fluid": None, "flows": None, "packet": None,
                                                          "linux": None})
    *_, models, _seeds, _missing = validate._resolve(_args(validate, []))
    assert "linux" not in models and "linux_cubic" not in models
    *_, models, _seeds, _missing = validate._resolve(_args(validate, ["--models", "fluid,linux_cubic"]))
    assert models == ["fluid", "linux_cubic"]
    _c, _e, plants, _s, _u = compare._resolve(_args(compare, []))
    assert "linux" not in plants
    _c, _e, plants, _s, _u = compare._resolve(_args(compare, ["--plants", "linux"]))
    assert plants == ["linux"]


def test_a_linux_column_that_cannot_run_here_is_refused_with_the_reason(monkeypatch):
    why = "model = linux needs root (...); this process runs as uid 1000"
    monkeypatch.setattr(compare, "plant_models", lambda: {"fluid": None, "flows": None, "packet": None,
                                                          "linux": why})
    with pytest.raises(ParameterError, match="'linux_cubic' cannot run here: model = linux needs root"):
        validate._resolve(_args(validate, ["--models", "linux_cubic"]))
    with pytest.raises(ParameterError, match="'linux' cannot run here"):
        compare._resolve(_args(compare, ["--plants", "linux"]))
