"""The training data iterator: determinism, state round-trip, host shards, views."""
import json

import numpy as np
import pytest
from skimage.transform import downscale_local_mean

from eval.errors import InputError
from eval.scene import load_scene, load_split
from relight import data
from relight_tiny import write_toy_dataset


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
  return write_toy_dataset(tmp_path_factory.mktemp("ds"), num_scenes=3, num_train=5, size=32)


def make_iter(dataset, **kw):
  args = dict(global_batch=4, frames=3, image_size=16, seed=7)
  args.update(kw)
  return data.SceneBatchIterator(data.dataset_scene_paths(dataset), **args)


def test_state_round_trips(dataset):
  it = make_iter(dataset)
  for _ in range(3):
    it.next_local()
  saved = json.loads(json.dumps(it.state()))  # as a checkpoint stores it
  expected = [it.next_local() for _ in range(2)]
  fresh = make_iter(dataset, seed=0)
  fresh.restore(saved)
  for want in expected:
    got = fresh.next_local()
    for key in want:
      np.testing.assert_array_equal(got[key], want[key])
  # 5 batches of 4 over 3 scenes: 20 samples = epoch 6, position 2.
  assert fresh.state() == {"epoch": 6, "position": 2, "seed": 7}


def test_reference_first_and_views_distinct(dataset):
  it = make_iter(dataset, frames=5, image_size=32)
  batch = it.next_local()
  paths = data.dataset_scene_paths(dataset)
  refs = []
  for p in paths:
    scene = load_scene(p)
    split = load_split(scene, "train", color_space="srgb")
    refs.append(np.clip(split.images[split.reference_index], 0, 1) * 2 - 1)
  for row in range(4):
    first = batch["inputs"][row, 0]
    assert min(np.abs(first - r).max() for r in refs) < 1e-6  # view 0 is a reference image
    # 5 frames of a 5-view scene without replacement: every view exactly once.
    flat = batch["inputs"][row].reshape(5, -1)
    assert len({v.tobytes() for v in flat}) == 5


def test_host_shards_assemble_the_global_batch(dataset):
  whole = make_iter(dataset).next_local()
  parts = [make_iter(dataset, process_index=p, process_count=2).next_local() for p in range(2)]
  for key in whole:
    assert parts[0][key].shape[0] == 2
    np.testing.assert_array_equal(np.concatenate([parts[0][key], parts[1][key]]), whole[key])


def test_resize_matches_skimage_and_intrinsics_scale(dataset):
  scene = load_scene(data.dataset_scene_paths(dataset)[0])
  split = load_split(scene, "train", color_space="srgb")
  arrays = data.load_scene_arrays(scene.root, 8)
  want = downscale_local_mean(np.clip(split.images, 0, 1), (1, 4, 4, 1)) * 2 - 1
  np.testing.assert_allclose(arrays.inputs, want, atol=1e-6)
  # A pixel centre maps to the same ray: u' = (u + 0.5) / 4 - 0.5 at 1/4 size.
  k, k2 = split.intrinsics[0], arrays.intrinsics[0]
  x = np.array([0.3, -0.2, -1.0])
  uv = (k @ x)[:2] / (k @ x)[2]
  uv2 = (k2 @ x)[:2] / (k2 @ x)[2]
  np.testing.assert_allclose(uv2, uv / 4, rtol=1e-6)


def test_bad_manifest_names_the_file(tmp_path):
  (tmp_path / "manifest.json").write_text(json.dumps({"format": "other"}))
  with pytest.raises(InputError, match="manifest.json"):
    data.dataset_scene_paths(tmp_path)
  with pytest.raises(InputError, match="neither a dataset"):
    data.dataset_scene_paths(tmp_path / "missing")
