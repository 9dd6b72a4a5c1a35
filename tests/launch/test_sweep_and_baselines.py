"""launch: sweep planning/sharding and the nearest-view baseline."""
import json
from pathlib import Path

import numpy as np
import pytest

from eval import imageio, scene as scene_lib, toy_scene
from launch import baselines, steps, sweep


def test_shards_partition_the_plan_deterministically():
  scenes = [Path(f"s/{n}") for n in ("c", "a", "b")]
  jobs = sweep.plan(scenes, ["full", "no_reflections"])
  assert [j.name for j in jobs[:2]] == ["a/full", "a/no_reflections"]
  for n in (1, 2, 4, 7):
    parts = [sweep.shard(jobs, i, n) for i in range(n)]
    flat = [j for part in parts for j in part]
    assert sorted(flat, key=lambda j: j.name) == sorted(jobs, key=lambda j: j.name)
    assert len(flat) == len(set(flat))
  assert sweep.shard(jobs, 1, 3) == sweep.shard(list(jobs), 1, 3)
  with pytest.raises(ValueError):
    sweep.shard(jobs, 3, 3)


def test_nearest_view_picks_the_coinciding_camera(tmp_path):
  scene = toy_scene.write_toy_scene(tmp_path / "s", num_train=4, num_test=2, size=12)
  # Put test frame 1 exactly at training frame 2's camera: its prediction must be that image.
  data = json.loads((tmp_path / "s" / "scene.json").read_text())
  train2 = next(f for f in data["frames"] if f["name"] == "train_002")
  test1 = next(f for f in data["frames"] if f["name"] == "test_001")
  test1["camera_to_world"] = train2["camera_to_world"]
  (tmp_path / "s" / "scene.json").write_text(json.dumps(data))
  out = baselines.nearest_view(tmp_path / "s", tmp_path / "pred")
  pred = imageio.read_image(out / "test_001.png")
  train = imageio.read_image(tmp_path / "s" / "images" / "train_002.png")[..., :3]
  np.testing.assert_allclose(pred, train, atol=1 / 255)


def test_steps_resume_and_fail_cleanly(tmp_path):
  calls = []
  assert steps.run_step(tmp_path, "a", lambda: calls.append(1))
  assert not steps.run_step(tmp_path, "a", lambda: calls.append(2))
  assert calls == [1]
  with pytest.raises(steps.StepFailed, match="exit code 3"):
    steps.run_step(tmp_path, "b", ["python3", "-c", "import sys; print('boom'); sys.exit(3)"])
  assert not (tmp_path / ".steps" / "b.done").exists()


def test_combine_merges_jobs_into_one_table_and_report(tmp_path):
  from eval import cli as eval_cli
  proto = {"name": "full", "composite": False, "align": "none", "lpips": {"net": "alex"}}
  values = {("chair", "full"): (30.0, 0.9, 0.1), ("chair", "no_reflections"): (28.0, 0.8, 0.2),
            ("teapot", "full"): (25.0, 0.7, 0.3)}
  for (scene, variant), v in values.items():
    job = tmp_path / scene / variant
    res = {"format": eval_cli.RESULTS_FORMAT, "version": eval_cli.RESULTS_VERSION,
           "scene": {"name": scene, "material_class": "shiny"}, "protocol": proto,
           "methods": {variant: {"mean": dict(zip(("psnr", "ssim", "lpips"), v))}}}
    (job / "eval").mkdir(parents=True)
    (job / "eval" / "results.json").write_text(json.dumps(res))
    (job / "run").mkdir()
    imageio.write_png(job / "run" / "psnr_vs_time.png", np.full((4, 4, 3), 0.5, np.float32))
  table = sweep.combine(tmp_path)
  text = table.read_text()
  # Group mean over the two scenes for 'full' (27.5); no_reflections only on chair.
  assert "| full | 27.50 |" in text and "| no_reflections | 28.00 |" in text
  html = (tmp_path / "tables" / "report.html").read_text()
  assert html.count("<img ") == 3 and "chair / no_reflections" in html and "27.50" in html
