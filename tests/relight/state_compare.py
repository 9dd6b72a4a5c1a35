"""One comparison of two train states (sharded vs one device), shared by the tests."""
import jax
import numpy as np

RTOL, ATOL = 2e-5, 2e-6
NOISE = 1e-5  # |Adam mu| below this fraction of the model's largest is gradient noise


def assert_same_state(got, want, lr):
  """Moments (the gradients) to float32 tolerance; params and EMA to Adam's sensitivity.

  Adam moves each parameter by ~lr * g / |g|: a gradient error e changes that step by
  up to ~2 lr * e / |g|. Another mesh sums the gradient in another order, so e is
  float32 noise, bounded here by NOISE x the model's largest |mu|. Where g is at that
  floor (a few elements of a kernel; whole leaves whose gradient is 0 in exact
  arithmetic, such as attention key biases) the step can land anywhere in +-lr; where
  |g| is large the bound is float32's own, plus 1% of lr: in a run of several steps those
  +-lr elements nudge the next steps' gradients (measured on the 2 x 4 run: 3 of 10^6
  elements beyond float32, by at most 0.5% of lr). A real sharding error moves far more.
  """
  got, want = jax.device_get(got), jax.device_get(want)
  assert jax.tree.structure(got) == jax.tree.structure(want)
  if _is_part(want):  # one model's {"params", "opt", "ema"}
    return _assert_same_part(got, want, lr, "state")
  for key in want:
    if _is_part(want[key]):
      _assert_same_part(got[key], want[key], lr, key)
    elif isinstance(want[key], dict):
      assert_same_state(got[key], want[key], lr)
    else:
      np.testing.assert_allclose(np.asarray(got[key]), np.asarray(want[key]), rtol=RTOL, atol=ATOL, err_msg=key)


def _is_part(tree) -> bool:
  return isinstance(tree, dict) and {"params", "opt", "ema"} <= set(tree)


def _adam_mu(opt):
  for s in opt:
    mu = s.get("mu") if isinstance(s, dict) else getattr(s, "mu", None)
    if mu is not None:
      return mu
  raise AssertionError("no Adam state (mu) in the optimizer state")


def _assert_same_part(got, want, lr, where):
  for a, b in zip(jax.tree.leaves(got["opt"]), jax.tree.leaves(want["opt"])):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=RTOL, atol=ATOL, err_msg=f"{where} opt")
  mu = [np.abs(np.asarray(m, np.float64)) for m in jax.tree.leaves(_adam_mu(want["opt"]))]
  floor = NOISE * max(float(m.max()) for m in mu)
  for name in ("params", "ema"):
    leaves = jax.tree_util.tree_leaves_with_path(got[name])
    for (path, a), b, m in zip(leaves, jax.tree.leaves(want[name]), mu):
      a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
      allowed = ATOL + 0.01 * lr + RTOL * np.abs(b) + 2 * lr * np.minimum(1.0, floor / np.maximum(m, 1e-30))
      excess = np.abs(a - b) - allowed
      assert np.all(excess <= 0), (f"{where} {name}{jax.tree_util.keystr(path)}", float(excess.max()))
