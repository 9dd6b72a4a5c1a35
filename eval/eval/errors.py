"""One error type for bad input, so every stage reports it the same way; and the
few helpers every command line uses to turn bad input into one line, no traceback."""
import argparse
import math
import os
import sys

from eval import platforms


class InputError(ValueError):
  """Bad input: names the offending file (or folder) and the problem.

  str(err) reads "<path>: <problem>", which is what a user sees first.
  """

  def __init__(self, path, problem: str):
    self.path = os.fspath(path) if path is not None else "<input>"
    self.problem = problem
    super().__init__(f"{self.path}: {problem}")

  def __reduce__(self):  # pickles (across processes, e.g. from a Ray worker) with its two fields
    return type(self), (self.path, self.problem)


def from_os_error(err: OSError) -> InputError | None:
  """An OSError that names a file (unwritable --out, a file where a folder must be)
  as an InputError; None for one that names no file (a real bug, keep its traceback)."""
  if err.filename is None:
    return None
  return InputError(err.filename, err.strerror or type(err).__name__)


def run_cli(action) -> int:
  """Runs action() of a command line; bad input becomes one line on stderr and exit 2.

  action returns the exit code (None for 0). JAX's TPU backend is left out first on a machine
  without TPU chips (eval.platforms: libtpu's start-up errors are not the user's problem).
  """
  platforms.skip_absent_tpu()
  try:
    return action() or 0
  except InputError as err:
    print(f"error: {err}", file=sys.stderr)
  except OSError as err:
    as_input = from_os_error(err)
    if as_input is None:
      raise
    print(f"error: {as_input}", file=sys.stderr)
  return 2


def _number_at_least(convert, noun: str, minimum):
  """argparse type: convert(text) >= minimum, finite (argparse puts the flag's name before our message)."""

  def parse(text: str):
    try:
      value = convert(text)
    except ValueError:
      raise argparse.ArgumentTypeError(f"not {noun}: {text!r}") from None
    if not math.isfinite(value):
      raise argparse.ArgumentTypeError(f"must be a finite number, got {text!r}")
    if value < minimum:
      raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
    return value

  parse.__name__ = f"{noun.split()[-1]} >= {minimum}"
  return parse


def int_at_least(minimum: int):
  """argparse type: an int >= minimum."""
  return _number_at_least(int, "an integer", minimum)


def float_at_least(minimum: float):
  """argparse type: a finite float >= minimum."""
  return _number_at_least(float, "a number", minimum)
