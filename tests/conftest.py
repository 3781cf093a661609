"""Test configuration: float64 everywhere, and shared fixtures.

The library never enables x64 itself (MODEL.md §9); reference-quality tests need it, so it
is switched on here, at import, before any array is created.
"""

import jax

jax.config.update("jax_enable_x64", True)

import pytest  # noqa: E402

from flexjax import PlantParams, model_constants  # noqa: E402


@pytest.fixture(scope="session")
def params() -> PlantParams:
    """The default plant (MODEL.md §9)."""
    return PlantParams()


@pytest.fixture(scope="session")
def constants(params):
    """Model constants of the default plant, float64."""
    return model_constants(params)
