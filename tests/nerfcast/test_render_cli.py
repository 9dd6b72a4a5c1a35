"""Render CLI: test views named after test frames, depth/normal maps, turntable mp4, chunking."""
import json
from pathlib import Path

import gin
import numpy as np
import pytest

from eval import imageio
from eval.scene import load_scene
from eval.toy_scene import write_toy_scene
from nerfcast import data as data_lib
from nerfcast import hull as hull_lib
from nerfcast import render_cli, render_views
from nerfcast import train as train_lib

ROOT = Path(__file__).resolve().parents[2]
# The module's tests share one trained run (a module fixture): one worker runs them all.
pytestmark = pytest.mark.xdist_group("nerfcast_render_cli")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
  base = tmp_path_factory.mktemp("render")
  scene = base / "scene"
  write_toy_scene(scene, num_train=4, num_test=2, size=24)
  train_lib.parse_gin([str(ROOT / "gin_configs/nerfcast/cpu_small.gin"), str(ROOT / "gin_configs/nerfcast/test_tiny.gin")],
                      ["TrainConfig.max_steps = 30", "TrainConfig.batch_size = 256", "TrainConfig.eval_every = 0",
                       "TrainConfig.checkpoint_every = 0", "TrainConfig.eval_lpips = False",
                       "TrainConfig.num_devices = 2"])
  run = base / "run"
  train_lib.train(scene, run, progress=False)
  train_lib.parse_gin([], [])
  return scene, run


def test_render_cli_writes_views_maps_and_video(trained, tmp_path, monkeypatch):
  scene_dir, run = trained
  out = tmp_path / "out"
  # The run kept its hull: rendering reads it and carves nothing.
  assert (run / train_lib.HULL_CACHE).is_file()
  monkeypatch.setattr(hull_lib, "carve", lambda *a, **k: pytest.fail("render carved the hull again"))
  rc = render_cli.main(["--run", str(run), "--scene", str(scene_dir), "--out", str(out),
                        "--turntable_frames", "6", "--fps", "6", "--chunk", "128", "--num_devices", "2"])
  assert rc == 0
  scene = load_scene(scene_dir)
  names = [f.name for f in scene.frames_in("test")]
  assert sorted(p.stem for p in (out / "test_preds").glob("*.png")) == sorted(names)
  for name in names:
    pred = imageio.read_image(out / "test_preds" / f"{name}.png")
    assert pred.shape[:2] == (24, 24) and np.all((pred >= 0) & (pred <= 1))
    depth = imageio.read_image(out / "depth" / f"{name}.png")
    assert depth.shape[:2] == (24, 24)
    normals = imageio.read_image(out / "normals" / f"{name}.png")
    assert normals.shape[:2] == (24, 24)
  info = json.loads((out / "render_info.json").read_text())
  assert info["step"] == 30 and info["test_frames"] == names
  import imageio.v2 as iio
  reader = iio.get_reader(str(out / "turntable.mp4"), format="FFMPEG")
  frames = [f for f in reader]
  reader.close()
  assert len(frames) == 6 and frames[0].shape[2] == 3
  # The 24x24 frames were padded to the codec's 16-pixel blocks; the content is not constant.
  assert frames[0].shape[:2] == (32, 32) and np.std(frames[0][:24, :24]) > 0


def test_training_views_render_as_under_the_references_light(trained, tmp_path):
  """--training_views: train_preds/ holds every training view rendered with the reference's
  per-image code. A twin of the scene whose test frames sit at the training cameras (test frames
  are rendered with the reference's code) gives the same images."""
  import dataclasses
  import shutil
  from eval.scene import save_scene
  scene_dir, run = trained
  twin = tmp_path / "twin"
  shutil.copytree(scene_dir, twin)
  scene = load_scene(twin)
  train = scene.frames_in("train")
  scene.frames = train + [dataclasses.replace(f, name=f"at_{f.name}", split="test", is_reference=False)
                          for f in train]
  save_scene(scene, twin)
  out = tmp_path / "out"
  assert render_cli.main(["--run", str(run), "--scene", str(twin), "--out", str(out), "--turntable_frames", "0",
                          "--num_devices", "2", "--training_views"]) == 0
  names = [f.name for f in train]
  assert sorted(p.stem for p in (out / "train_preds").glob("*.png")) == sorted(names)
  assert json.loads((out / "render_info.json").read_text())["training_frames"] == names
  for name in names:
    np.testing.assert_allclose(imageio.read_image(out / "train_preds" / f"{name}.png"),
                               imageio.read_image(out / "test_preds" / f"at_{name}.png"), atol=1.5 / 255)
  # A scene of training frames only (a held-out relighting scene) renders them alone.
  scene.frames = train
  save_scene(scene, twin)
  alone = tmp_path / "alone"
  assert render_cli.main(["--run", str(run), "--scene", str(twin), "--out", str(alone), "--turntable_frames", "0",
                          "--num_devices", "2", "--training_views"]) == 0
  assert not (alone / "test_preds").exists()
  for name in names:
    np.testing.assert_array_equal(imageio.read_image(alone / "train_preds" / f"{name}.png"),
                                  imageio.read_image(out / "train_preds" / f"{name}.png"))
  assert render_cli.main(["--run", str(run), "--scene", str(twin), "--out", str(tmp_path / "none"),
                          "--num_devices", "2"]) == 2  # nothing to render: a clear error


def test_chunk_size_does_not_change_the_rendering(trained):
  scene_dir, run = trained
  trainer = train_lib.Trainer.from_run(run, scene_dir, num_devices=2)
  # The run's bindings built its configs and were cleared: this process's next NerfCastConfig()
  # gets the code's defaults, not the run's (test_model.py's tiny configs once got the run's).
  assert gin.config_str() == "" and trainer.model_config.grid_levels == 4
  fn = render_views.make_render_chunk(trainer.model_graphdef, trainer.mesh)
  rays = {k: v[0] for k, v in trainer.data.test.rays.items()}
  small = render_views.render_rays(fn, trainer.model_state, rays, trainer.mesh, chunk=50)  # ragged last chunk
  whole = render_views.render_rays(fn, trainer.model_state, rays, trainer.mesh, chunk=1024)
  for k in whole:
    # Different chunk shapes compile to different reduction orders: float tolerance, not bitwise.
    np.testing.assert_allclose(small[k], whole[k], rtol=1e-4, atol=1e-4)


def test_turntable_cameras_orbit_the_bounds_centre(trained):
  scene_dir, _ = trained
  data = data_lib.SceneData(scene_dir)
  rays = data.turntable_rays(8, 16, 16)
  origins = rays["origins"][:, 0, 0]
  centre = np.asarray(data.center)
  eyes = data.train_split.camera_to_world[:, :3, 3]
  np.testing.assert_allclose(np.linalg.norm(origins - centre, axis=-1),
                             np.mean(np.linalg.norm(eyes - centre, axis=-1)), rtol=1e-5)
  # The central pixel's ray passes through the centre (within the half-pixel offset of an even image).
  d = rays["directions"][:, 8, 8]
  to_centre = (centre - origins) / np.linalg.norm(centre - origins, axis=-1, keepdims=True)
  assert np.all(np.sum(d * to_centre, -1) > 0.99)
  # Eight distinct azimuths, equally spaced about world up (z).
  az = np.sort(np.arctan2(origins[:, 1] - centre[1], origins[:, 0] - centre[0]))
  np.testing.assert_allclose(np.diff(az), 2 * np.pi / 8, atol=1e-4)


def test_normals_and_depth_to_unit():
  n = np.array([[[0.0, 0.0, 2.0], [0.0, 0.0, 0.0]]])
  np.testing.assert_allclose(render_views.normals_to_unit(n), [[[0.5, 0.5, 1.0], [0.5, 0.5, 0.5]]])
  d = render_views.depth_to_unit(np.array([[1.0, 2.0, 5.0]]), np.array([1.0]), np.array([3.0]))
  np.testing.assert_allclose(d, [[0.0, 0.5, 1.0]])


# ------------------------------------------------------------------- a healthy run is never harmed


def _files(folder):
  return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(Path(folder).rglob("*")) if p.is_file()}


def test_resume_with_another_model_config_is_refused_and_touches_nothing(trained, capsys):
  scene_dir, run = trained
  before = _files(run)
  rc = train_lib.main(["--scene", str(scene_dir), "--out", str(run), "--no_progress", "--gin_configs",
                       str(ROOT / "gin_configs/nerfcast/cpu_small.gin"), str(ROOT / "gin_configs/nerfcast/test_tiny.gin"),
                       "--gin_bindings", "TrainConfig.max_steps = 40", "TrainConfig.num_devices = 2",
                       "NerfCastConfig.grid_levels = 2"])
  err = capsys.readouterr().err
  assert rc == 2 and "Traceback" not in err
  assert str(run) in err and "cannot resume" in err and "NerfCastConfig.grid_levels: run has 4, now 2" in err
  assert _files(run) == before  # config.gin, config_all.gin, run_info.json and checkpoints as they were
  # ... and the run still renders.
  assert train_lib.Trainer.from_run(run, scene_dir, num_devices=2).step == 30


def test_render_of_a_step_without_checkpoint_names_the_saved_steps(trained, tmp_path, capsys):
  scene_dir, run = trained
  rc = render_cli.main(["--run", str(run), "--scene", str(scene_dir), "--out", str(tmp_path / "out"),
                        "--step", "999", "--num_devices", "2"])
  err = capsys.readouterr().err
  assert rc == 2 and "Traceback" not in err
  assert f"{run / 'checkpoints'}: no checkpoint of step 999 (saved steps: [30])" in err
  assert not (tmp_path / "out").exists()


def test_render_into_a_folder_of_other_files_is_refused(trained, tmp_path, capsys):
  scene_dir, run = trained
  out = tmp_path / "mine"
  out.mkdir()
  (out / "notes.txt").write_text("keep")
  rc = render_cli.main(["--run", str(run), "--scene", str(scene_dir), "--out", str(out), "--turntable_frames", "0",
                        "--num_devices", "2"])
  assert rc == 2 and "--overwrite" in capsys.readouterr().err
  assert _files(out) == {"notes.txt": b"keep"}
  assert render_cli.main(["--run", str(run), "--scene", str(scene_dir), "--out", str(out), "--turntable_frames", "0",
                          "--num_devices", "2", "--overwrite"]) == 0
  assert not (out / "notes.txt").exists() and (out / "render_info.json").exists()
