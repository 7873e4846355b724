"""Fixtures shared by all the tests; plain helpers are in tests/helpers/."""

from __future__ import annotations

from collections.abc import Callable
from types import ModuleType

import pytest

from tests.helpers.tools import load_tool


@pytest.fixture
def tool() -> Callable[[str], ModuleType]:
    """``tool("name")``: the script ``tools/name.py`` imported as a module."""
    return load_tool
