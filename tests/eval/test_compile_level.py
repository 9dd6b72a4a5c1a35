"""eval.compile_level: XLA's FLOP estimate against the analytic count of a matmul, the
level rule at its threshold, and a program computing the same at either level."""
import jax
import jax.numpy as jnp
import numpy as np

from eval import compile_level


def _matmul(m=32, k=48, n=16):
  a = jnp.asarray(np.random.default_rng(0).normal(size=(m, k)), jnp.float32)
  b = jnp.asarray(np.random.default_rng(1).normal(size=(k, n)), jnp.float32)
  return jax.jit(lambda a, b: jnp.tanh(a @ b)).lower(a, b), (a, b), 2 * m * k * n


def test_lowered_flops_counts_a_matmul():
  lowered, _, analytic = _matmul()
  flops = compile_level.lowered_flops(lowered)
  # The matmul's 2 m k n multiply-adds, plus at most a few FLOPs per output for the tanh.
  assert analytic <= flops <= analytic + 64 * 32 * 16


def test_the_rule_switches_at_its_threshold_and_only_on_cpu():
  assert compile_level.small_run_options("cpu", 1e6, 10, 1e7) == compile_level.O0
  assert compile_level.small_run_options("cpu", 1e6, 11, 1e7) is None
  assert compile_level.small_run_options("cpu", float("inf"), 1, 1e7) is None  # no estimate: defaults
  assert compile_level.small_run_options("tpu", 1.0, 1, 1e7) is None
  assert compile_level.small_run_options("gpu", 1.0, 1, 1e7) is None


def test_a_program_computes_the_same_at_either_level():
  lowered, args, _ = _matmul()
  small = compile_level.compile_for_run(lowered, "cpu", 1, 1e9)
  large = compile_level.compile_for_run(lowered, "cpu", 10 ** 9, 1e9)
  a, b = (np.asarray(x, np.float64) for x in args)
  want = np.tanh(a @ b)
  np.testing.assert_allclose(np.asarray(small(*args)), want, rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(np.asarray(large(*args)), want, rtol=1e-5, atol=1e-5)
