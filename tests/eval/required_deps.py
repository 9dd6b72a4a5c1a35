"""Required test dependencies: under CI a missing one fails the test, elsewhere it skips.

CI (env CI=true) installs every extra, so a module that is absent or does not
import there is a broken install, and a skip would hide it behind a green run.
"""
import importlib
import os

import pytest


def in_ci() -> bool:
  return os.environ.get("CI", "").lower() == "true"


def require(module: str, reason: str):
  """The imported module; else pytest.fail under CI, pytest.skip elsewhere (also at collection)."""
  try:
    return importlib.import_module(module)
  except Exception as e:  # noqa: BLE001  (an ImportError, or the module's own import failing)
    message = f"{reason}: cannot import {module} ({type(e).__name__}: {e})"
    if in_ci():
      pytest.fail(f"CI=true and a required dependency is missing. {message}", pytrace=False)
    pytest.skip(message, allow_module_level=True)
