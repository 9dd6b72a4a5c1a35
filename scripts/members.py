"""Prints the workspace members of pyproject.toml ([tool.uv.workspace] members: the one
list) for the shell scripts: `members.py ROOT` their folders joined by ':' (a
PYTHONPATH), `members.py ROOT --names` their names, one a line."""
import sys
import tomllib
from pathlib import Path


def members(root) -> list[str]:
  with open(Path(root) / "pyproject.toml", "rb") as f:
    return tomllib.load(f)["tool"]["uv"]["workspace"]["members"]


if __name__ == "__main__":
  root = Path(sys.argv[1]).resolve()
  names = members(root)
  print("\n".join(names) if "--names" in sys.argv[2:] else ":".join(str(root / m) for m in names))
