"""Shared fixtures: small scenarios that plan quickly."""

from __future__ import annotations

import numpy as np
import pytest

import ofdr
from ofdr.problem.geometry import ConvexPolygon
from ofdr.problem.scenario import Obstacle


@pytest.fixture(scope="session")
def paper() -> ofdr.Scenario:
    return ofdr.scenarios.paper()


@pytest.fixture(scope="session")
def one_obstacle() -> ofdr.Scenario:
    """The paper's robot in a 2 m x 2 m room with a single obstacle between start and goal."""
    base = ofdr.scenarios.paper()
    return base.replace(
        name="one-obstacle",
        workspace=ConvexPolygon.box(-1.0, 1.0, -0.2, 1.8, "workspace"),
        goal=ConvexPolygon.box(-0.2, 0.2, 1.3, 1.6, "goal"),
        obstacles=(Obstacle(ConvexPolygon.rect(-0.4, 0.6, 0.6, 0.25, "O1"), "O1"),),
    )


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def assert_same(a, b, where: str = "") -> None:
    """Field-by-field equality of (nested) dataclasses, arrays included (dtype and shape too)."""
    from dataclasses import fields

    if hasattr(a, "__dataclass_fields__"):
        assert type(a) is type(b), where
        for f in fields(a):
            assert_same(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, where
        assert np.array_equal(a, b), where
    elif isinstance(a, list | tuple) and a and hasattr(a[0], "__dataclass_fields__"):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    else:
        assert a == b, where
