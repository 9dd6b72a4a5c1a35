"""XLA compiler options of nerfcast's jitted train step and render chunk, in one place.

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

COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
