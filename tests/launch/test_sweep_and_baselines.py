"""launch: sweep planning/sharding, failure policy, combine + report, the nearest-view baseline."""
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eval import imageio, scene as scene_lib, toy_scene
from eval.errors import InputError
from launch import baselines, steps, sweep, sweep_report


def test_shards_partition_the_plan_deterministically():
  scenes = [Path(f"s/{n}") for n in ("c", "a", "b")]
  jobs = sweep.plan(scenes, ["full", "no_reflections"])
  assert [j.name for j in jobs[:2]] == ["a/full-s0", "a/no_reflections-s0"]
  seeded = sweep.plan(scenes, ["full", sweep.NEAREST_VIEW], seeds=[0, 1])
  assert [j.name for j in seeded[:3]] == ["a/full-s0", "a/full-s1", "a/nearest_view-s0"]  # the floor once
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


def test_bad_sweep_input_is_refused_before_anything_is_written(tmp_path):
  (tmp_path / "scene").mkdir()
  cases = [([], "no scene folders given"),
           ([str(tmp_path / "scenes" / "*")], "no such scene folder (a pattern that matched nothing?)"),
           ([str(tmp_path / "scene"), str(tmp_path / "scene")], "names must differ")]
  for scenes, message in cases:
    with pytest.raises(InputError, match=message.replace("(", r"\(").replace(")", r"\)").replace("?", r"\?")):
      sweep.check_scenes(scenes)
  with pytest.raises(InputError, match="no such nerfcast variant"):
    sweep.plan([tmp_path / "scene"], ["fulll"])
  out = tmp_path / "out"
  proc = subprocess.run([sys.executable, "-m", "launch.sweep", "--backend", "local", "--scenes",
                         str(tmp_path / "none*"), "--out", str(out)], capture_output=True, text=True,
                        cwd=tmp_path)  # another folder: the default gin path is the checkout's
  assert proc.returncode == 2 and "none*: no such scene folder" in proc.stderr
  assert "Traceback" not in proc.stderr and not out.exists()


def test_sweep_folder_guard(tmp_path):
  # A folder of someone else's files is not written into; a sweep's settings cannot change.
  foreign = tmp_path / "foreign"
  foreign.mkdir()
  (foreign / "notes.txt").write_text("mine")
  with pytest.raises(InputError, match="not a sweep folder"):
    sweep.open_sweep(sweep.Settings(foreign))
  assert sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
  out = tmp_path / "sweep"
  sweep.open_sweep(sweep.Settings(out, protocol="full"))
  sweep.open_sweep(sweep.Settings(out, protocol="full"))  # the same sweep again: fine
  with pytest.raises(InputError, match="protocol: 'full' there, 'illuminerf' now"):
    sweep.open_sweep(sweep.Settings(out, protocol="illuminerf"))


def test_failure_policy_retries_crashes_but_not_bad_input(tmp_path):
  status = sweep.Status(tmp_path)
  job = sweep.Job(Path("s/a"), "full")
  crash = steps.StepFailed("step 'train' failed with exit code -9", -9)
  bad = steps.StepFailed("step 'train' failed with exit code 2\nerror: a.png: cannot open image", 2)
  assert sweep._settle(job, 1, crash, 1, status)          # retried once ...
  assert not sweep._settle(job, 2, crash, 1, status)      # ... then reported
  assert status.failed()[job.name]["attempts"] == 2
  assert not sweep._settle(job, 1, bad, 3, status)        # bad input fails the same way again
  assert not sweep._settle(job, 1, InputError("a.png", "bad"), 3, status)
  assert sweep.error_summary(sweep.error_text(bad)) == "error: a.png: cannot open image"
  assert json.loads((tmp_path / sweep.STATUS_FILE).read_text())["jobs"][job.name]["state"] == "failed"
  assert not sweep._settle(job, 2, None, 1, status) and status.failed() == {}


def _fake_job(out, scene_dir, method, seed, psnr, order):
  """A finished job folder as run_job leaves it, with made-up scores and real predictions."""
  job = sweep.Job(scene_dir, "full", seed=seed, method=method, order=order)
  folder = out / scene_dir.name / job.key
  preds = baselines.nearest_view(scene_dir, folder / "preds")
  res = {"format": "mvrelight-eval-results", "version": 1, "protocol": {"name": "full", "lpips": {"net": "alex"}},
         "scene": {"name": "toy_sphere", "material_class": "standard"},
         "methods": {method: {"predictions": str(preds), "mean": {"psnr": psnr, "ssim": 0.5, "lpips": 0.2}}}}
  (folder / "eval").mkdir(parents=True)
  (folder / "eval" / "results.json").write_text(json.dumps(res))
  (folder / "job.json").write_text(json.dumps(job.to_dict()))
  (folder / "run").mkdir()
  (folder / "run" / "metrics.csv").write_text(f"step,train_seconds,test_psnr\n2,1.0,{psnr - 3}\n4,2.0,{psnr}\n")
  (folder / "run" / "run_info.json").write_text(json.dumps({"skips": [f"bounded_box=True: masks ({method})"]}))


def test_combine_merges_seeds_into_one_table_and_report(tmp_path):
  from eval import cli as eval_cli
  assert eval_cli.RESULTS_FORMAT == "mvrelight-eval-results" and eval_cli.RESULTS_VERSION == 1
  out = tmp_path / "sweep"
  for k, name in enumerate(("chair", "teapot")):  # two folders of one scene.json name
    scene_dir = tmp_path / "scenes" / name
    toy_scene.write_toy_scene(scene_dir, num_train=4, num_test=2, size=16, seed=k)
    for seed, psnr in ((0, 30.0 + k), (1, 32.0 + k)):
      _fake_job(out, scene_dir, "ours", seed, psnr, 0)
    _fake_job(out, scene_dir, "base", 0, 20.0, 1)
  table = sweep.combine(out).read_text()
  # Scenes named after their folders; ours: per-seed group means 30.5 and 32.5 -> 31.5 ± 1.41.
  assert "| chair | ours | 31.00 ± 1.41 |" in table and "| teapot | base | 20.00 |" in table
  assert "| ours | **31.50 ± 1.41** |" in table
  assert table.index("| ours |") < table.index("| base |")  # plan order, not alphabetical
  html = (out / "tables" / "report.html").read_text()
  assert html.count("<img ") == 4  # a grid and a PSNR plot per scene
  assert "bounded_box=True: masks (ours)" in html and "31.50 ± 1.41" in html
  assert (out / "tables" / "table.tex").exists() and (out / "tables" / "table.csv").exists()
  records = sweep_report.collect(out)
  assert [(r.scene_name, r.label, r.seed) for r in records][:3] == [("chair", "ours", 0), ("chair", "ours", 1),
                                                                   ("chair", "base", 0)]
  # A scene folder moved away since: its figures are left out (and said), the tables stand.
  import shutil
  shutil.rmtree(tmp_path / "scenes" / "teapot")
  assert "| teapot | ours |" in sweep.combine(out).read_text()
  html = (out / "tables" / "report.html").read_text()
  assert html.count("<img ") == 2 and "figures of scene teapot left out" in html
