"""End-to-end reconstruction on datagen scenes (slow; the bulk of nerfcast-train's test time).

* A perfect-mirror sphere under one known studio map (datagen "mirror_sphere",
  32x32, all frames lit alike) is fit by the full model to a stated test PSNR.
* On the shiny demo scene (its ground-truth relit images, so every view is lit
  like the reference), cone casting reaches a higher test PSNR than the
  no-reflection baseline after the same number of steps; both runs' times are
  printed (equal steps, not equal seconds: the machine is shared, so seconds are
  noisy). Measured after the normal-head stop-gradient fix: 21.75 dB (101 s)
  vs 21.02 dB (23 s); before it 12.49 vs 18.15 dB.
Both need the real model (nerfcast.model) and datagen (mitsuba); without them
they skip, saying which is missing.
"""
import dataclasses
import os
import time

import numpy as np
import pytest

from nerfcast import data as data_lib
from nerfcast import train as train_lib

# The stated target of the mirror-sphere fit (test-view PSNR, sRGB, through eval.metrics).
# Measured at this config (32 px, 200 steps of 512 rays): 23.21 dB, SSIM 0.762 after the
# normal-head stop-gradient fix (15.52 dB before it). The fit must also beat the trivial
# prediction (the known background everywhere) by MIRROR_MARGIN_DB, computed from the ground truth.
MIRROR_TARGET_PSNR = 18.0
MIRROR_MARGIN_DB = 3.0
MIRROR_STEPS = 200
SHINY_STEPS = 150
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
                        num_secondary_samples=8, **changes)


def _fit(scene, model_config, steps, image_set=None):
  config = train_lib.TrainConfig(max_steps=steps, batch_size=BATCH, num_devices=1, lr_warmup_steps=20,
                                 lr_init=1e-2, lr_final=1e-3)
  trainer = train_lib.Trainer(scene, train_config=config, model_config=model_config,
                              data_config=data_lib.DataConfig(image_set=image_set))
  start = time.perf_counter()
  for _ in range(steps):
    stats = trainer.train_step()
  loss = float(stats["loss"])
  seconds = time.perf_counter() - start
  assert np.isfinite(loss)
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


def test_cone_casting_beats_no_reflections_on_a_shiny_scene(shiny_scene):
  full, t_full, _ = _fit(shiny_scene, _small(appearance="none"), SHINY_STEPS, image_set="relit_gt")
  base, t_base, _ = _fit(shiny_scene, _small(appearance="none", reflections=False, cast_reflections=False),
                         SHINY_STEPS, image_set="relit_gt")
  print(f"shiny demo {SIZE}x{SIZE}, {SHINY_STEPS} steps: cone casting {full['psnr']:.2f} dB in {t_full:.0f} s, "
        f"no reflections {base['psnr']:.2f} dB in {t_base:.0f} s")
  assert full["psnr"] > base["psnr"]
