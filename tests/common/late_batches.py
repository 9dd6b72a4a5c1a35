"""A trainer's CLI with every batch late, so that a test can signal the run mid-way.

Nothing is swapped into the trainer: its data iterator's batch method is wrapped to
sleep first (`delay` seconds from an environment variable the test sets).
"""
import os
import time


def run(main, iterator_class, method: str, env_var: str, argv=None):
  """main(argv) with iterator_class.method sleeping float($env_var) seconds before each call."""
  delay = float(os.environ.get(env_var, "0"))
  if delay:
    original = getattr(iterator_class, method)
    setattr(iterator_class, method, lambda self: (time.sleep(delay), original(self))[1])
  return main(argv)

