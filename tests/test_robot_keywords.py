"""A nonlinear model's constructor refuses an unknown keyword by name, with the model's parameters
(not the dataclass's bare ``TypeError``)."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.problem.robots import MODELS


def test_another_models_parameter_is_named_with_this_models():
    with pytest.raises(ofdr.ScenarioError) as err:
        ofdr.DiffDrive(v_max=1.0)
    msg = str(err.value)
    assert msg.startswith("robot.v_max: not a parameter of a diffdrive (a unicycle's)")
    assert "wheel_radius, track, wheel_speed_max" in msg and "\n" not in msg


@pytest.mark.parametrize("model", list(MODELS))
def test_an_unknown_keyword_is_one_line_naming_it_and_the_parameters(model):
    cls = MODELS[model]
    with pytest.raises(ofdr.ScenarioError) as err:
        cls(G=np.eye(3), W=np.eye(3), V=np.eye(2), bogus=1.0)
    msg = str(err.value)
    assert msg.startswith(f"robot.bogus: unknown parameter of a {model} robot (its own: ")
    assert all(p in msg for p in cls.parameters) and "dt" in msg and "\n" not in msg


def test_known_keywords_still_construct():
    r = ofdr.scenarios.get("diffdrive").robot
    import dataclasses

    assert dataclasses.replace(r, track=0.4).track == 0.4  # replace() goes through the constructor
    with pytest.raises(TypeError, match="required"):  # a missing field stays Python's message
        ofdr.DiffDrive()
