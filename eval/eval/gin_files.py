"""Parsing gin files and bindings for the command lines, with errors that name the culprit.

gin raises ValueError, KeyError, SyntaxError, even AttributeError (an `include`
of a missing file) with several lines of context; a user wants one line: which
file (or which bindings flag) and what is wrong in it.
"""
from __future__ import annotations

import re
from pathlib import Path

import gin

from eval.errors import InputError

_IN_FILE = re.compile(r'In file "([^"]+)"')


def _culprit(err: Exception, files, bindings_flag: str) -> str:
  """The gin file the error happened in, else the bindings flag."""
  text = str(err)
  found = _IN_FILE.search(text)
  if found:
    return found.group(1)
  name = getattr(err, "filename", None)
  if name:
    return next((f for f in files if Path(f).name == Path(name).name), name)
  if "In bindings string" in text or isinstance(err, SyntaxError) or not files:
    return bindings_flag  # gin names the file of a file's syntax error; none here
  return ", ".join(map(str, files))


def one_line(err: Exception) -> str:
  lines = [line.strip() for line in str(err).splitlines() if line.strip()]
  return f"{type(err).__name__}: " + "; ".join(lines)


def parse_gin(files=(), bindings=(), *, bindings_flag: str = "--gin_param", finalize: bool = False,
              search_root=None) -> None:
  """Clears gin, then parses files and bindings; raises InputError naming the culprit.

  search_root: a folder that files (and their `include`s) may also be relative to.
  """
  files, bindings = [str(f) for f in files], list(bindings)
  if search_root is not None:
    gin.add_config_file_search_path(str(search_root))
  for path in files:
    if not (Path(path).is_file() or (search_root is not None and (Path(search_root) / path).is_file())):
      raise InputError(path, "gin config file does not exist")
  gin.clear_config()
  try:
    gin.parse_config_files_and_bindings(files, bindings, finalize_config=finalize)
  except Exception as err:  # noqa: BLE001  (gin raises many types, see the module doc)
    gin.clear_config()
    raise InputError(_culprit(err, files, bindings_flag), f"bad gin config ({one_line(err)})") from None


def bad_value(err: Exception, files, bindings_flag: str = "--gin_param") -> InputError:
  """A config built from parsed gin refused a value (its __post_init__): name where it came from."""
  return InputError(", ".join([*map(str, files), bindings_flag]), f"bad value in the gin config ({one_line(err)})")
