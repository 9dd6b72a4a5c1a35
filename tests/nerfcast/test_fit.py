"""End-to-end reconstruction on datagen scenes (slow; the bulk of nerfcast-train's test time).

* A perfect-mirror sphere under one known studio map (datagen "mirror_sphere",
  32x32, all frames lit alike) is fit by the full model to a stated test PSNR.
* On the shiny demo scene (its ground-truth relit images: every view lit like
  the reference, so no per-image embeddings), cone casting reaches a higher test
  PSNR than the no-reflection baseline in the same time: the baseline gets as
  many steps as fit in the full model's seconds (compilation included for both,
  its step time measured on this machine right after the full run, plus a tenth),
  and its best PSNR at any of several points along that run must stay below the
  full model's. Measured (cheap cone: 4 secondary samples, no grid backward along
  secondary rays): 23.44 dB after 250 steps in 58 s vs at best 22.38 dB in 278
  steps and 52 s (before the 1.1 margin). The win needs the full model's schedule
  to run its course: at 180 steps (43 s) it was still behind, 22.28 vs 22.52 dB
  (baseline 301 steps). The old cone (8 samples, feature
  gradients) cost 3x the baseline's step (368 vs 121 ms) and was behind after
  60 s (22.95 vs 23.31 dB, both on a constant-ish schedule).
Both need the real model (nerfcast.model) and datagen (mitsuba); without them
they skip, saying which is missing.
"""
import os
import time

import numpy as np
import pytest

from nerfcast import data as data_lib
from nerfcast import train as train_lib

# The stated target of the mirror-sphere fit (test-view PSNR, sRGB, through eval.metrics).
# Measured at this config (32 px, 200 steps of 512 rays): 23.14 dB, SSIM 0.753 in 46 s with the
# cheap cone (23.21 dB with the old 8-sample one; 15.52 dB before the normal-head stop-gradient
# fix). The fit must also beat the trivial prediction (the known background everywhere) by
# MIRROR_MARGIN_DB, computed from the ground truth.
MIRROR_TARGET_PSNR = 18.0
MIRROR_MARGIN_DB = 3.0
MIRROR_STEPS = 200
SHINY_STEPS = 250
PROBE_STEPS = 12
BATCH = 512
SIZE = 32

pytestmark = [pytest.mark.slow, pytest.mark.mitsuba]


def _need_real_stack():
  datagen = pytest.importorskip("datagen", reason="datagen (mitsuba extra) not installed")
  os.environ.setdefault("DRJIT_LIBLLVM_PATH", "/usr/lib/x86_64-linux-gnu/libLLVM-19.so")
  return datagen


def _small(**changes):
  from nerfcast.model import NerfCastConfig
  return NerfCastConfig(num_samples=(16, 16, 8), num_multisamples=1, secondary_num_multisamples=1,
                        num_secondary_samples=4, secondary_feature_grad=False, **changes)


def _trainer(scene, model_config, steps, image_set=None):
  config = train_lib.TrainConfig(max_steps=steps, batch_size=BATCH, num_devices=1, lr_warmup_steps=20,
                                 lr_init=1e-2, lr_final=1e-3)
  return train_lib.Trainer(scene, train_config=config, model_config=model_config,
                           data_config=data_lib.DataConfig(image_set=image_set))


def _train(trainer, steps, eval_every=None):
  """Trains `steps` steps -> (seconds, first-step seconds, [(step, test PSNR)] every `eval_every`).
  Seconds count training only (compilation included), not the evaluations."""
  seconds, first, curve = 0.0, None, []
  for k in range(1, steps + 1):
    start = time.perf_counter()
    loss = float(trainer.train_step()["loss"])
    seconds += time.perf_counter() - start
    first = seconds if first is None else first
    if eval_every and (k % eval_every == 0 or k == steps):
      curve.append((k, trainer.evaluate()["psnr"]))
  assert np.isfinite(loss)
  return seconds, first, curve


def _fit(scene, model_config, steps, image_set=None):
  trainer = _trainer(scene, model_config, steps, image_set)
  seconds, _, _ = _train(trainer, steps)
  return trainer.evaluate(), seconds, trainer


@pytest.fixture(scope="module")
def mirror_scene(tmp_path_factory):
  datagen = _need_real_stack()
  return datagen.builtin_scene("mirror_sphere", tmp_path_factory.mktemp("mirror") / "scene", size=SIZE).root


@pytest.fixture(scope="module")
def shiny_scene(tmp_path_factory):
  datagen = _need_real_stack()
  return datagen.builtin_scene("shiny_demo", tmp_path_factory.mktemp("shiny") / "scene", size=SIZE).root


def test_mirror_sphere_reaches_the_stated_psnr(mirror_scene):
  metrics, seconds, trainer = _fit(mirror_scene, _small(), MIRROR_STEPS)
  # The scene is lit alike and masked: the skips drop embeddings and bound the box, cone casting stays.
  assert trainer.model_config.appearance == "none" and trainer.model_config.bounded_box
  assert trainer.model_config.cast_reflections
  print(f"mirror sphere {SIZE}x{SIZE}: test PSNR {metrics['psnr']:.2f} dB, SSIM {metrics['ssim']:.3f} "
        f"after {MIRROR_STEPS} steps in {seconds:.0f} s")
  assert metrics["psnr"] >= MIRROR_TARGET_PSNR
  from eval import metrics as eval_metrics
  from eval import scene as scene_lib
  gt = scene_lib.load_split(scene_lib.load_scene(mirror_scene), "test", color_space="srgb",
                          background=(0.0, 0.0, 0.0)).images  # as the trainer composites it
  trivial = float(np.mean(eval_metrics.psnr(np.zeros_like(gt), gt)))  # background is black
  print(f"trivial all-background prediction: {trivial:.2f} dB")
  assert metrics["psnr"] >= trivial + MIRROR_MARGIN_DB


# Issue 11 (open): cone casting does not pay for itself on this bounded object scene any more. With
# the visual hull (DataConfig.hull_resolution) and noise-free 256-spp renders, the baseline
# reached 24.72 dB at step 404 against the full model's 24.15 dB in the same time (2026-12-15).
# Not strict: the margin is half a dB of a timed race; an XPASS in the report says it won again.
@pytest.mark.xfail(strict=False, reason="issue 11: no-reflections catches up with cone casting in equal time "
                                       "on shiny_demo (hull + 256 spp)")
def test_cone_casting_beats_no_reflections_in_the_same_time(shiny_scene):
  full_config = _small(appearance="none")
  base_config = _small(appearance="none", reflections=False, cast_reflections=False)
  full = _trainer(shiny_scene, full_config, SHINY_STEPS, "relit_gt")
  full_seconds, _, _ = _train(full, SHINY_STEPS)
  full_psnr = full.evaluate()["psnr"]
  # The baseline's step time on this machine now: a short probe (its own compilation, then steps).
  probe = _trainer(shiny_scene, base_config, 10 * SHINY_STEPS, "relit_gt")
  probe_seconds, base_first, _ = _train(probe, PROBE_STEPS)
  base_step = (probe_seconds - base_first) / (PROBE_STEPS - 1)
  # A tenth more than the full model's time, so timing noise cannot shortchange the baseline.
  base_steps = 1 + int((1.1 * full_seconds - base_first) / base_step)
  assert base_steps > SHINY_STEPS, "the baseline's steps are not cheaper: nothing to compare in time"
  base = _trainer(shiny_scene, base_config, base_steps, "relit_gt")  # its schedule anneals over its budget
  base_seconds, _, curve = _train(base, base_steps, eval_every=max(1, base_steps // 4))
  best_step, best_psnr = max(curve, key=lambda c: c[1])
  print(f"shiny demo {SIZE}x{SIZE}, relit_gt: cone casting {full_psnr:.2f} dB after {SHINY_STEPS} steps in "
        f"{full_seconds:.0f} s; no reflections {base_steps} steps in {base_seconds:.0f} s, PSNR along the way "
        + ", ".join(f"{p:.2f} (step {k})" for k, p in curve))
  assert base_seconds >= 0.9 * full_seconds  # the baseline did get (about) the same time
  assert full_psnr > best_psnr, f"no reflections reached {best_psnr:.2f} dB at step {best_step}"
