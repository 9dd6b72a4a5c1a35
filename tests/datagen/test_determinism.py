"""Determinism: same seed -> identical files; union of shards == unsharded run;
a dataset job killed with SIGKILL and rerun completes with identical files."""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from datagen.config import DatasetConfig, SceneConfig
from datagen.dataset import build_manifest, complete_markers, load_manifest, plan, render_dataset, write_manifest
from datagen.scene_writer import write_scene
from eval.scene import load_scene, load_split

# module-scoped renders: keep this module on one xdist worker (make test uses --dist loadgroup)
pytestmark = pytest.mark.xdist_group("datagen_dataset")


REPO = Path(__file__).resolve().parents[2]
TINY = dict(num_objects=2, lightings_per_object=1, mirror_copies=True, seed=7)
TINY_SCENE = dict(num_train=2, num_test=0, resolution=16, spp=4, env_height=16, extra_sets=("relit_gt",))
TINY_GIN = [f"DatasetConfig.{k} = {v!r}" for k, v in TINY.items()] + [
    f"SceneConfig.{k} = {v!r}" for k, v in TINY_SCENE.items()]


def tiny_config() -> DatasetConfig:
  return DatasetConfig(**TINY, scene=SceneConfig(**TINY_SCENE))


def files_of(root: Path, skip=("manifest.json",)) -> dict:
  return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
          if p.is_file() and p.name not in skip}


@pytest.fixture(scope="module")
def unsharded(renderer, tmp_path_factory):
  root = tmp_path_factory.mktemp("ds") / "full"
  render_dataset(tiny_config(), root, renderer=renderer, progress=False)
  return root


def test_same_seed_gives_identical_files(renderer, tmp_path):
  cfg = SceneConfig(asset="procedural:9", num_train=2, num_test=1, resolution=16, spp=4, env_height=16,
                    extra_sets=("relit_gt", "relit_perturbed"))
  write_scene(cfg, tmp_path / "a", seed=3, renderer=renderer)
  write_scene(cfg, tmp_path / "b", seed=3, renderer=renderer)
  write_scene(cfg, tmp_path / "c", seed=4, renderer=renderer)
  a, b, c = files_of(tmp_path / "a"), files_of(tmp_path / "b"), files_of(tmp_path / "c")
  assert a.keys() == b.keys() and len(a) > 20
  assert a == b
  assert a["scene.json"] != c["scene.json"] and a["images/train_000.png"] != c["images/train_000.png"]
  scene = load_scene(tmp_path / "a")
  gt = load_split(scene, "train", image_set="relit_gt")
  bumped = load_split(scene, "train", image_set="relit_perturbed")
  lit = load_split(scene, "train")
  assert np.array_equal(gt.images[0], lit.images[0])  # the reference view is its own relit target
  diff = np.abs(bumped.images - gt.images).mean()
  assert 0 < diff < 0.2 * gt.images.mean()  # small but real perturbation


def test_dataset_layout_and_manifest(unsharded):
  m = load_manifest(unsharded)
  assert [e["path"] for e in m["scenes"]] == [f"scenes/{e['id']}" for e in plan(tiny_config())]
  assert [e["mirror"] for e in m["scenes"]] == [False, True, False, True]
  for e in m["scenes"]:
    assert set(e) >= {"path", "object", "mirror", "num_train", "image_sets", "resolution", "shard"}
    scene = load_scene(unsharded / e["path"])
    assert all("relit_gt" in f.extra_images for f in scene.frames_in("train"))
    assert len(scene.frames_in("train")) == e["num_train"] == 2
    ids = scene.illumination_ids("train")
    assert len(set(ids)) == len(ids)  # each train frame its own map
    for lid in ids:
      assert (scene.root / scene.illuminations[lid]["map"]).exists()
    assert scene.material_class == ("shiny" if e["mirror"] else scene.material_class)


def test_union_of_shards_equals_unsharded_run(renderer, unsharded, tmp_path):
  root = tmp_path / "sharded"
  for shard in (1, 0):  # order does not matter
    render_dataset(tiny_config(), root, shard=shard, num_shards=2, renderer=renderer, progress=False)
  assert files_of(root) == files_of(unsharded)
  strip = lambda m: [{k: v for k, v in e.items() if k != "shard"} for e in m["scenes"]]  # noqa: E731
  assert strip(load_manifest(root)) == strip(load_manifest(unsharded))
  assert [e["shard"] for e in load_manifest(root)["scenes"]] == [0, 1, 0, 1]
  # the manifest can be rebuilt from the scene folders alone
  (root / "manifest.json").unlink()
  out = subprocess.run([sys.executable, "-m", "datagen.cli", "manifest", str(root), "--num-shards", "2"],
                       cwd=REPO, capture_output=True, text=True, timeout=120)
  assert out.returncode == 0, out.stderr
  assert load_manifest(root) == build_manifest(root, 2)


def test_manifest_leaves_out_scenes_still_being_written(unsharded, tmp_path):
  # Another shard's scene between its marker and its rename into place looks like this.
  root = tmp_path / "copy"
  shutil.copytree(unsharded, root)
  first = load_manifest(unsharded)["scenes"][0]
  shutil.copytree(root / first["path"], root / "scenes" / f".{Path(first['path']).name}.x1y2.tmp")
  assert build_manifest(root) == load_manifest(unsharded)


def test_dataset_config_mismatch_rejected(renderer, unsharded):
  from eval.errors import InputError
  other = DatasetConfig(**{**TINY, "seed": 8}, scene=SceneConfig(**TINY_SCENE))
  with pytest.raises(InputError, match="different config"):
    render_dataset(other, unsharded, renderer=renderer, progress=False)


@pytest.mark.slow
def test_sigkill_mid_run_then_rerun_gives_identical_files(unsharded, tmp_path):
  root = tmp_path / "killed"
  cmd = [sys.executable, "-m", "datagen.cli", "dataset", "--out", str(root), "--no-progress"]
  for binding in TINY_GIN:
    cmd += ["--gin_param", binding]
  proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
  deadline = time.time() + 240
  try:
    while time.time() < deadline and proc.poll() is None:
      if complete_markers(root / "scenes"):  # none yet while the folder does not exist
        break
      time.sleep(0.02)
    assert proc.poll() is None, "job ended before it could be killed: " + proc.stderr.read().decode()[-2000:]
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=30)
  finally:
    if proc.poll() is None:
      proc.kill()
  done_before = len(complete_markers(root / "scenes"))
  assert 1 <= done_before < 4
  out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  assert f"{done_before} done" in out.stderr  # finished scenes were skipped
  assert not [p for p in (root / "scenes").iterdir() if p.name.startswith(".")]  # stale partials cleaned
  assert (root / "operative_config.gin").exists()
  assert files_of(root, skip=("manifest.json", "operative_config.gin")) == files_of(unsharded)
