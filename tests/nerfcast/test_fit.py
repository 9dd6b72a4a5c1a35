"""End-to-end reconstruction on datagen scenes (slow; the bulk of nerfcast-train's test time).

* A perfect-mirror sphere under one known studio map (datagen "mirror_sphere",
  32x32, all frames lit alike) is fit by the full model to a stated test PSNR.
Cone casting against no reflections in equal time is bench/bench_nerfcast.py's (a timed
comparison is a benchmark, not a test).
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


def _fit(scene, model_config, steps, image_set=None):
  """Trains `steps` steps -> (test metrics, training seconds, trainer)."""
  trainer = _trainer(scene, model_config, steps, image_set)
  seconds = 0.0
  for _ in range(steps):
    start = time.perf_counter()
    loss = float(trainer.train_step()["loss"])
    seconds += time.perf_counter() - start
  assert np.isfinite(loss)
  return trainer.evaluate(), seconds, trainer


@pytest.fixture(scope="module")
def mirror_scene(tmp_path_factory):
  datagen = _need_real_stack()
  return datagen.builtin_scene("mirror_sphere", tmp_path_factory.mktemp("mirror") / "scene", size=SIZE).root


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


# Cone casting against no reflections in equal wall time is a timed comparison, so it is a
# benchmark (bench/bench_nerfcast.py prints both variants' PSNR at 30 / 60 / 120 / 180 s and
# the difference beside issue 11's +1 dB target), not a test.
