"""Root pytest configuration.

* Puts this checkout's members first on sys.path, so tests always exercise the
  tree they live in (also from a git worktree that shares a venv).
* Gives jax an 8-device CPU platform (sharding tests build meshes on it); this
  must happen before jax initialises, hence here and not in a fixture.
"""
import importlib.util
import os
import sys

_ROOT = os.path.dirname(os.path.abspath(__file__))
# The members: the one list, pyproject.toml's [tool.uv.workspace], read by
# scripts/members.py (as scripts/env.sh and scripts/setup.sh do), in its order on the path.
_spec = importlib.util.spec_from_file_location("_members", os.path.join(_ROOT, "scripts", "members.py"))
_members = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_members)
_MEMBER_PATHS = [os.path.join(_ROOT, m) for m in _members.members(_ROOT)]
sys.path[:0] = _MEMBER_PATHS

# Test helper modules (tests/<stage>/*_reference.py etc.) import by bare name; the
# importlib import mode does not put test folders on sys.path, so we do.
for _tests in sorted(os.listdir(os.path.join(_ROOT, "tests"))):
  _dir = os.path.join(_ROOT, "tests", _tests)
  if os.path.isdir(_dir) and not _tests.startswith(("_", ".")):
    sys.path.append(_dir)

os.environ.setdefault("JAX_NUM_CPU_DEVICES", "8")
os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Tests that shell out to the CLIs get the same view of the tree.
os.environ["PYTHONPATH"] = os.pathsep.join(
    _MEMBER_PATHS + ([os.environ["PYTHONPATH"]] if os.environ.get("PYTHONPATH") else []))
