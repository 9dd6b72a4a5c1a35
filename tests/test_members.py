"""The workspace members are listed once (the root pyproject.toml); everything else reads
that list, and each member's editable install is a plain path entry (no finder, no
deprecated 'compat' mode)."""
import os
import subprocess
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _toml(path):
  with open(path, "rb") as f:
    return tomllib.load(f)


def test_one_member_list_read_by_the_scripts_and_conftest():
  root = _toml(REPO / "pyproject.toml")
  members = root["tool"]["uv"]["workspace"]["members"]
  # Every member folder with a pyproject is listed, and nothing else.
  found = sorted(p.parent.name for p in REPO.glob("*/pyproject.toml"))
  assert sorted(members) == found
  # Each member is a workspace source of the root's extras.
  names = {_toml(REPO / m / "pyproject.toml")["project"]["name"] for m in members}
  assert names == set(root["tool"]["uv"]["sources"])
  # env.sh's PYTHONPATH: the members' folders, in the list's order, first.
  out = subprocess.run(["bash", "-c", "source scripts/env.sh && echo \"$PYTHONPATH\""], cwd=REPO, text=True,
                       capture_output=True, env=dict(os.environ, PYTHONPATH=""), check=True).stdout.strip()
  assert out.split(":") == [str(REPO / m) for m in members]
  names_out = subprocess.run(["python3", "scripts/members.py", ".", "--names"], cwd=REPO, text=True,
                             capture_output=True, check=True).stdout.split()
  assert names_out == members
  for script in ("scripts/setup.sh", "scripts/env.sh", "conftest.py"):  # they read the list there
    assert "members.py" in (REPO / script).read_text(), script


def test_each_member_maps_its_package_from_its_own_folder():
  # setuptools then makes the editable install a static .pth entry of the member's
  # folder (what 'compat' mode did, without its deprecation warning).
  for m in _toml(REPO / "pyproject.toml")["tool"]["uv"]["workspace"]["members"]:
    config = _toml(REPO / m / "pyproject.toml")["tool"]["setuptools"]
    assert config["package-dir"] == {"": "."}, m
    assert config["packages"]["find"]["include"] == [f"{m}*"], m
  assert "editable_mode=compat" not in (REPO / "scripts/setup.sh").read_text()
