"""The paper-scale data path meets the paper-scale trainer.

datagen's `train_set.gin` must render what relight's `paper.gin` trains on (the paper: 64
frames of 512 x 512 per scene), and relight.data must read a scene rendered from it as the
trainer does: 64 distinct views (none repeated), at the rendered size (no box-downsampling),
with the cameras of the rendered images. The render is the real train_set.gin through gin;
its bindings only lower the cost (1 spp, one object, one lighting, no mirror copy, small
maps), never the layout (views, resolution).
"""
import hashlib
import os
from pathlib import Path

import gin
import numpy as np
import pytest

from datagen.config import DatasetConfig, SceneConfig, from_gin
from eval.errors import InputError
from eval.scene import load_scene, load_split
from relight import data
from relight_tiny import write_toy_dataset

REPO = Path(__file__).resolve().parents[2]
TRAIN_SET = REPO / "gin_configs" / "datagen" / "train_set.gin"
PAPER_SCENES = REPO / "gin_configs" / "datagen" / "paper.gin"
PAPER_TRAINER = REPO / "gin_configs" / "relight" / "paper.gin"
# Cost only: the layout (num_train, resolution) stays train_set.gin's.
COST_BINDINGS = ["SceneConfig.spp = 1", "SceneConfig.env_height = 16", "DatasetConfig.num_objects = 1",
                 "DatasetConfig.lightings_per_object = 1", "DatasetConfig.mirror_copies = False"]


def paper_trainer_data_settings() -> tuple[int, list[int]]:
  """(train.image_size, each stage's frames) of relight's paper.gin, through gin."""
  from relight import train, unet, vae  # noqa: F401, PLC0415  (register the configurables paper.gin binds)
  with gin.unlock_config():
    gin.clear_config()
    try:
      gin.parse_config_file(str(PAPER_TRAINER))
      return gin.query_parameter("train.image_size"), [s["frames"] for s in gin.query_parameter("train.stages")]
    finally:
      gin.clear_config()


def test_training_set_matches_the_paper_trainer_and_scenes():
  image_size, frames = paper_trainer_data_settings()
  train_set = from_gin(TRAIN_SET, kind=DatasetConfig).scene
  paper_scene = from_gin(PAPER_SCENES, kind=SceneConfig)
  assert (image_size, max(frames)) == (512, 64)  # the paper: 64 frames of 512 x 512
  assert train_set.resolution == image_size  # trained at the rendered size: no box-downsampling
  assert train_set.num_train >= max(frames)  # every stage draws its views without replacement
  assert "relit_gt" in train_set.extra_sets
  # Training views laid out as the paper's evaluation scenes' training split.
  layout = lambda c: (c.num_train, c.resolution, c.env_height)
  assert layout(train_set) == layout(paper_scene)


def test_training_set_smaller_than_the_trainer_names_the_scene(tmp_path):
  dataset = write_toy_dataset(tmp_path / "ds", num_scenes=1, num_train=3, size=16)
  it = data.SceneBatchIterator(data.dataset_scene_paths(dataset), global_batch=1, frames=2, image_size=32)
  with pytest.raises(InputError, match=r"toy_000.*16x16 cannot be box-downsampled to 32x32.*render the training set"):
    it.next_local()


def _require_mitsuba():
  """Rendering needs datagen's mitsuba: a skip on a partial install, a failure under CI."""
  if os.environ.get("CI", "").lower() == "true":
    import mitsuba  # noqa: F401, PLC0415  (CI installs every extra)
  else:
    pytest.importorskip("mitsuba", reason="needs the datagen extra (mitsuba)")


@pytest.fixture(scope="module")
def paper_dataset(tmp_path_factory):
  _require_mitsuba()
  from datagen.dataset import render_dataset  # noqa: PLC0415
  config = from_gin(TRAIN_SET, COST_BINDINGS, kind=DatasetConfig)
  root = tmp_path_factory.mktemp("paper_ds")
  render_dataset(config, root, progress=False)  # ~25 s of CPU: 64 views + 63 relit_gt at 512 px
  return root, config.scene


def _to_unit(images):
  return (np.clip(images, 0.0, 1.0) * 2.0 - 1.0).astype(np.float32)


def _digest(image) -> str:
  return hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()


@pytest.mark.slow
@pytest.mark.mitsuba
def test_paper_pipeline_reads_every_rendered_view_at_full_size(paper_dataset):
  root, scene_cfg = paper_dataset
  image_size, frames = paper_trainer_data_settings()
  paths = data.dataset_scene_paths(root)  # through the manifest, as the trainer reads it
  scene = load_scene(paths[0])
  inputs = load_split(scene, "train", color_space="srgb")
  targets = load_split(scene, "train", image_set="relit_gt", color_space="srgb")
  assert len(paths) == 1 and inputs.images.shape == (64, 512, 512, 3)
  view_of = {_digest(image): k for k, image in enumerate(_to_unit(inputs.images))}  # exact pixels -> view
  it = data.SceneBatchIterator(paths, global_batch=1, frames=frames[0], image_size=image_size)
  for n in frames:  # the curriculum's stages: 8, 16, 32, 64 frames
    it.set_frames(n)
    batch = it.next_local()
    assert batch["inputs"].shape == (1, n, 512, 512, 3)
    views = [view_of[_digest(image)] for image in batch["inputs"][0]]
    assert views[0] == inputs.reference_index and len(set(views)) == n  # reference first, none repeated
    np.testing.assert_array_equal(batch["targets"][0], _to_unit(targets.images[views]))
    np.testing.assert_array_equal(batch["camera_to_world"][0], inputs.camera_to_world[views])
  assert sorted(views) == list(range(64))  # the 64-frame stage sees every view once
  _check_cameras_frame_the_object(batch, inputs.masks[views], scene_cfg)


def _check_cameras_frame_the_object(batch, masks, scene_cfg):
  """The batch's intrinsics describe its 512 px images: datagen frames the unit bounding
  sphere (seen from camera_distance) to `fill` of the width, centred on the object."""
  k, c2w, size = batch["intrinsics"][0], batch["camera_to_world"][0], batch["inputs"].shape[2]
  np.testing.assert_allclose(k[:, 0, 0], k[:, 1, 1])
  np.testing.assert_allclose(k[:, :2, 2], size / 2)
  rim = k[:, 0, 0] * np.tan(np.arcsin(1.0 / scene_cfg.camera_distance))  # the sphere's image radius
  np.testing.assert_allclose(rim, scene_cfg.fill * size / 2, rtol=1e-5)
  centre = np.einsum("nij,j->ni", np.linalg.inv(c2w.astype(np.float64)), [0.0, 0.0, 0.0, 1.0])
  np.testing.assert_allclose(centre[:, :2], 0.0, atol=1e-5)  # the origin is on every optical axis
  yy, xx = np.mgrid[:size, :size] + 0.5
  radius = np.hypot(xx - size / 2, yy - size / 2)
  silhouette = radius[(masks > 0).any(0)]
  assert 0.8 * rim[0] <= silhouette.max() <= rim[0] + 1.0  # the object fills the framed circle
  assert np.all(batch["inputs"][0][:, radius > rim[0] + 1.0] == -1.0)  # black background beyond it
