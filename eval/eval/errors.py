"""One error type for bad input, so every stage reports it the same way."""
import os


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
