"""One comparison of two train states (sharded vs one device), shared by the tests."""
import jax
import numpy as np


def assert_same_state(got, want, lr):
  """Optimizer moments (the gradients) to float32 noise; params and EMA to 5% of lr.

  Adam's first steps move each parameter by ~lr * g / |g|: where |g| is itself at the
  float32 noise floor (1-2 elements in ~10^4 of a kernel, measured), the reduction order
  of another mesh changes that step by up to lr, so params are compared to 0.05 * lr.
  """
  got, want = jax.device_get(got), jax.device_get(want)
  paths = jax.tree_util.tree_leaves_with_path(got)
  assert len(paths) == len(jax.tree.leaves(want))
  for (path, a), b in zip(paths, jax.tree.leaves(want)):
    name = jax.tree_util.keystr(path)
    atol = 2e-6 if "'opt'" in name else 0.05 * lr
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=2e-5, atol=atol, err_msg=name)
