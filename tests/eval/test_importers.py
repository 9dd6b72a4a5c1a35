"""Importers on small folders written here, checked against independent projections."""
import json

import numpy as np
import pytest

from eval import cameras, imageio, importers, scene as scene_lib
from eval.errors import InputError
from nerf_synthetic_folder import write_nerf_synthetic


def test_nerf_synthetic_import_export_roundtrip(tmp_path):
  src = tmp_path / "lego"
  write_nerf_synthetic(src)
  scene = importers.import_nerf_synthetic(src, tmp_path / "out")
  scene = scene_lib.load_scene(tmp_path / "out", require_test=True)
  assert len(scene.frames_in("train")) == 3 and scene.reference.name == "train_000"
  f = scene.frames[0]
  assert f.intrinsics.fx == pytest.approx(0.5 * 20 / np.tan(0.4))
  train = scene_lib.load_split(scene, "train")
  raw = imageio.read_image(src / "train" / "r_0.png")
  np.testing.assert_allclose(train.masks[0], raw[..., 3], atol=1e-6)
  importers.export_nerf_synthetic(scene, tmp_path / "export")
  meta = json.loads((tmp_path / "export" / "transforms_train.json").read_text())
  orig = json.loads((src / "transforms_train.json").read_text())
  assert meta["camera_angle_x"] == pytest.approx(0.8)
  for a, b in zip(meta["frames"], orig["frames"]):
    np.testing.assert_allclose(a["transform_matrix"], b["transform_matrix"], atol=1e-12)


def test_nerf_synthetic_illumination_ids_are_read_or_unknown(tmp_path):
  # Without the per-frame key nothing says how the frames were lit: unknown, not "alike".
  write_nerf_synthetic(tmp_path / "plain")
  plain = scene_lib.load_scene(importers.import_nerf_synthetic(tmp_path / "plain").root)
  assert plain.illumination_ids("train") == [None] * 3 and plain.illumination_ids("test") == [None] * 3
  assert plain.illuminations == {} and not plain.lit_alike()
  # With it, each frame gets its own id (integers as strings); test frames without one stay unknown.
  write_nerf_synthetic(tmp_path / "keyed", illumination=["sun", "sun", 7])
  keyed = scene_lib.load_scene(importers.import_nerf_synthetic(tmp_path / "keyed").root)
  assert keyed.illumination_ids("train") == ["sun", "sun", "7"] and keyed.illumination_ids("test") == [None] * 3
  assert sorted(keyed.illuminations) == ["7", "sun"] and not keyed.lit_alike()
  importers.export_nerf_synthetic(keyed, tmp_path / "keyed_export")
  frames = json.loads((tmp_path / "keyed_export" / "transforms_train.json").read_text())["frames"]
  assert [f["illumination"] for f in frames] == ["sun", "sun", "7"]
  test_frames = json.loads((tmp_path / "keyed_export" / "transforms_test.json").read_text())["frames"]
  assert all("illumination" not in f for f in test_frames)
  write_nerf_synthetic(tmp_path / "alike", illumination=["studio"] * 3)
  assert importers.import_nerf_synthetic(tmp_path / "alike").lit_alike()


@pytest.mark.parametrize("bad", [["a", "", "b"], ["a", ["b"], "c"], ["a", True, "c"]])
def test_nerf_synthetic_bad_illumination_names_file_and_frame(tmp_path, bad):
  write_nerf_synthetic(tmp_path / "bad", illumination=bad)
  with pytest.raises(InputError, match=r"transforms_train\.json: frame 1: 'illumination' must be"):
    importers.import_nerf_synthetic(tmp_path / "bad")


def _navi(root, n=4, h=12, w=16, focal=20.0):
  rng = np.random.default_rng(2)
  (root / "images").mkdir(parents=True)
  (root / "masks").mkdir()
  ann, world_pts = [], []
  for k in range(n):
    c2w_gl = cameras.look_at(rng.normal(size=3) + [0, 0, 4], [0, 0, 0])
    q, t = cameras.c2w_to_world_to_camera_cv(c2w_gl)
    imageio.write_png(root / "images" / f"{k:03d}.png", rng.random((h, w, 3)))
    imageio.write_png(root / "masks" / f"{k:03d}.png", (rng.random((h, w, 1)) > 0.5).astype(float))
    ann.append({"object_id": "obj", "camera": {"q": q.tolist(), "t": t.tolist(), "focal_length": focal, "camera_model": "x"},
                "filename": f"{k:03d}.png", "image_size": [h, w], "scene_name": root.name,
                "split": "train" if k < 3 else "val"})
  (root / "annotations.json").write_text(json.dumps(ann))
  return ann


def test_navi_import_projects_like_opencv(tmp_path):
  src = tmp_path / "obj" / "wild_set"
  ann = _navi(src)
  scene = importers.import_navi(src, tmp_path / "out")
  scene = scene_lib.load_scene(tmp_path / "out", require_test=True)
  assert len(scene.frames_in("test")) == 1
  assert len(set(scene.illumination_ids("train"))) == 3  # wild set: one lighting per image
  # Independent check: an OpenCV projection x = K (R X + t) of a world point must
  # land where our OpenGL ray for that pixel points.
  point = np.array([0.1, -0.2, 0.3])
  for a, frame in zip(ann, scene.frames):
    r = cameras.quaternion_to_rotation(a["camera"]["q"])
    pc = r @ point + np.asarray(a["camera"]["t"])
    u = 20.0 * pc[0] / pc[2] + 8.0
    v = 20.0 * pc[1] / pc[2] + 6.0
    c2w = frame.camera_to_world
    cam_dir = np.array([(u - 8.0) / 20.0, -(v - 6.0) / 20.0, -1.0])
    d = c2w[:3, :3] @ cam_dir
    to_p = point - c2w[:3, 3]
    np.testing.assert_allclose(d / np.linalg.norm(d), to_p / np.linalg.norm(to_p), atol=1e-9)


def test_navi_downscale_and_errors(tmp_path):
  src = tmp_path / "obj" / "multiview_00"
  _navi(src)
  scene = importers.import_navi(src, tmp_path / "small", downscale=2)
  loaded = scene_lib.load_split(scene_lib.load_scene(tmp_path / "small"), "train")
  assert loaded.images.shape == (3, 6, 8, 3)
  assert len(set(scene.illumination_ids("train"))) == 1  # a multiview set shares one lighting
  (src / "masks" / "001.png").unlink()
  with pytest.raises(InputError, match=r"001\.png: mask of annotation 1 does not exist"):
    importers.import_navi(src, tmp_path / "again")
  bad = json.loads((src / "annotations.json").read_text())
  bad[0]["camera"]["q"] = [float("nan"), 0, 0, 0]
  (src / "annotations.json").write_text(json.dumps(bad))
  with pytest.raises(InputError, match="not finite"):
    importers.import_navi(src, tmp_path / "again")


def test_cli(tmp_path):
  src = tmp_path / "ship"
  write_nerf_synthetic(src, n=2)
  importers.main(["nerf-synthetic", str(src), "--out", str(tmp_path / "o")])
  assert (tmp_path / "o" / "scene.json").exists()
