"""XLA compiler options of nerfcast's jitted programs (train step, render chunk, init), in one place.

Passed per program (`jax.jit(..., compiler_options=COMPILER_OPTIONS)`), not through
XLA_FLAGS, so they reach nerfcast's programs and nothing else of the process: the relight
UNet's step compiles slower with them (bench_relight_train.py --config cpu64: 40-50 s ->
72-74 s a step program) for a step 2-10% faster. Other backends ignore XLA:CPU's options.

Measured on the 2-core box, cpu_small's train step at 64 px on the gold knot, cold compile
(no persistent cache), `docs/nerfcast.md` "Compile time" (2026-12-21):
* `xla_cpu_use_fusion_emitters = False`: XLA:CPU's newer fusion emitters lower every
  elementwise fusion through an MLIR pipeline; the older loop emitters compile the full
  model's step in 6.8-8.6 s instead of 10.3-12.4 s (no_reflections 5.0-5.9 s instead of
  7.2-7.9 s), and the step runs no slower.
"""
from eval import compile_level

COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}

# The init program (train.init_model) runs once per process. LLVM's -O0 compiles it in a
# third of the time and runs it slower, which pays up to a size (measured on 2 cores, init
# of model + optimizer, compile and run, no persistent cache; /work/exp20/initcmp.py):
#   cpu_small (828k parameters, 2.5M values written): 5.65 s -> 2.12 s at -O0;
#   paper.gin (152M parameters, 455M values):         12.95 s -> 16.11 s at -O0.
# Break-even lies near 240M values; below INIT_O0_MAX_VALUES the init compiles at -O0.
INIT_O0_MAX_VALUES = 1 << 26


def init_options(num_values: int) -> dict:
  """Compiler options of a program that runs once and writes `num_values` values."""
  if num_values <= INIT_O0_MAX_VALUES:
    return {**COMPILER_OPTIONS, **compile_level.O0}
  return dict(COMPILER_OPTIONS)


# A run of few steps compiles its train step at -O0 (eval.compile_level,
# Trainer.compile_train_step). Measured on the 2-core box (2026-12-21, shiny_demo, 1 device,
# cold compile; -O0 on top of COMPILER_OPTIONS):
#   cpu_small + test_tiny.gin (the tests' model, batch 64, 9.9 MFLOP a step):
#     compile 9.5 s -> 3.6 s, a step 12 ms -> 33 ms: -O0 pays up to ~280 steps;
#   cpu_small (batch 1024, 648 MFLOP a step): compile 7.7 s -> 2.7 s, a step 0.25 s -> 1.16 s:
#     -O0 pays up to ~5 steps.
# Both break even near 3e9 FLOPs in all; below a third of that the step compiles at -O0.
SMALL_RUN_FLOPS = 1e9

