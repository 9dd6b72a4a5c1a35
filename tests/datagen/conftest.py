"""Shared fixtures for datagen tests: one Mitsuba renderer per test process
(llvm kernels compile once and are reused; see datagen.render)."""
import pytest

from required_deps import require

require("mitsuba", "datagen tests need the datagen extra (mitsuba)")


@pytest.fixture(scope="session")
def renderer():
  from datagen.render import Renderer
  return Renderer()
