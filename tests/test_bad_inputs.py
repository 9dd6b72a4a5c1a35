"""Bad inputs across the command lines, as a hostile new user would type them.

Each case asserts a non-zero exit, one error naming the file or flag at fault,
no traceback, and nothing written or removed at the output path (nor temporary
folders left beside it). The CLIs run in-process through their main(argv)
(a subprocess pays ~3 s of jax import each); a few cases run the real entry
points as subprocesses to check the exit code reaches the shell.
"""
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eval import cameras, imageio
from eval.toy_scene import write_toy_scene

# Module-scoped inputs are built once: keep the module on one xdist worker.
pytestmark = pytest.mark.xdist_group("bad_inputs")

REPO = Path(__file__).resolve().parents[1]
SHIPPED_EXPORT = REPO / "relight" / "checkpoints" / "cpu64"
NERFCAST_GIN = [str(REPO / "gin_configs/nerfcast/cpu_small.gin"), str(REPO / "gin_configs/nerfcast/test_tiny.gin")]


# ----------------------------------------------------------------------------- the inputs


def _scene_json(root: Path) -> dict:
  return json.loads((root / "scene.json").read_text())


def _edit_scene(src: Path, dst: Path, edit) -> Path:
  shutil.copytree(src, dst)
  data = _scene_json(dst)
  edit(data)
  (dst / "scene.json").write_text(json.dumps(data))
  return dst


def _nerf_synthetic(root: Path, n=2, size=8) -> Path:
  rng = np.random.default_rng(0)
  for split in ("train", "test"):
    (root / split).mkdir(parents=True)
    frames = []
    for k in range(n):
      imageio.write_png(root / split / f"r_{k}.png", rng.random((size, size, 4)))
      c2w = cameras.look_at(rng.normal(size=3) + [0, 0, 3], [0, 0, 0])
      frames.append({"file_path": f"./{split}/r_{k}", "transform_matrix": c2w.tolist()})
    (root / f"transforms_{split}.json").write_text(json.dumps({"camera_angle_x": 0.8, "frames": frames}))
  return root


def _navi(root: Path, n=3, h=8, w=8) -> Path:
  rng = np.random.default_rng(1)
  (root / "images").mkdir(parents=True)
  (root / "masks").mkdir()
  ann = []
  for k in range(n):
    q, t = cameras.c2w_to_world_to_camera_cv(cameras.look_at(rng.normal(size=3) + [0, 0, 4], [0, 0, 0]))
    imageio.write_png(root / "images" / f"{k:03d}.png", rng.random((h, w, 3)))
    imageio.write_png(root / "masks" / f"{k:03d}.png", np.ones((h, w, 1)))
    ann.append({"camera": {"q": q.tolist(), "t": t.tolist(), "focal_length": 10.0}, "filename": f"{k:03d}.png",
                "image_size": [h, w], "split": "train" if k < 2 else "val"})
  (root / "annotations.json").write_text(json.dumps(ann))
  return root


def _edit_json(src: Path, dst: Path, name: str, edit) -> Path:
  shutil.copytree(src, dst)
  data = json.loads((dst / name).read_text())
  edit(data)
  (dst / name).write_text(json.dumps(data))
  return dst


def _export_variant(dst: Path, record: str | None = None, truncate: bool = False) -> Path:
  dst.mkdir()
  (dst / "relight_export.json").write_text(record if record is not None
                                           else (SHIPPED_EXPORT / "relight_export.json").read_text())
  params = (SHIPPED_EXPORT / "params.npz").read_bytes()
  (dst / "params.npz").write_bytes(params[:4096] if truncate else params)
  return dst


@pytest.fixture(scope="module")
def w(tmp_path_factory):
  """Every bad input of the table, under one folder; keys name them."""
  root = tmp_path_factory.mktemp("bad")
  p = {"root": root}
  p["scene"] = root / "scene"
  write_toy_scene(p["scene"], num_train=4, num_test=2, size=16)
  p["notest"] = root / "notest"
  write_toy_scene(p["notest"], num_train=3, num_test=0, size=16)
  p["oneview"] = root / "oneview"
  write_toy_scene(p["oneview"], num_train=1, num_test=1, size=16)
  p["zeromask"] = root / "zeromask"
  shutil.copytree(p["scene"], p["zeromask"])
  imageio.write_png(p["zeromask"] / "masks" / "train_001.png", np.zeros((16, 16, 1)))
  p["strwidth"] = _edit_scene(p["scene"], root / "strwidth",
                              lambda d: d["frames"][0]["intrinsics"].update(width="16"))
  p["user"] = root / "user"  # someone's folder of their own files
  p["user"].mkdir()
  (p["user"] / "precious.txt").write_text("years of work")
  p["user_scene"] = root / "user_scene"  # a scene.json someone else wrote
  p["user_scene"].mkdir()
  (p["user_scene"] / "scene.json").write_text(json.dumps({"format": "theirs", "note": "keep"}))
  p["user_imgs"] = root / "user_imgs"  # someone's downscaled copies where an import would write its own
  (p["user_imgs"] / "images_2").mkdir(parents=True)
  (p["user_imgs"] / "images_2" / "000.png").write_bytes(b"their own picture")
  p["sizing_notes"] = root / "notes.json"  # a JSON file that is not a sizing report
  p["sizing_notes"].write_text(json.dumps({"todo": "size the pod"}))
  p["file"] = root / "afile.txt"
  p["file"].write_text("a regular file")
  p["empty"] = root / "empty_dir"
  p["empty"].mkdir()
  p["typo_gin"] = root / "typo.gin"
  p["typo_gin"].write_text("NoSuchConfigurable.value = 3\n")
  p["syntax_gin"] = root / "syntax.gin"
  p["syntax_gin"].write_text("SceneConfig.resolution = \n")
  p["param_gin"] = root / "param.gin"
  p["param_gin"].write_text("SceneConfig.resolutoin = 3\n")
  p["garbage_json"] = root / "garbage.json"
  p["garbage_json"].write_text("{not json")
  p["png_as_exr"] = root / "studio.exr"  # an 8-bit PNG renamed: OpenImageIO would read it by content
  imageio.write_png(root / "studio.png", np.full((8, 16, 3), 0.5))
  (root / "studio.png").rename(p["png_as_exr"])
  p["garbage_mesh"] = root / "garbage.obj"
  p["garbage_mesh"].write_bytes(b"\x00\x01 this is not a mesh \xff" * 10)
  # eval: prediction folders
  p["preds_small"] = root / "preds_small"
  for name in ("test_000", "test_001"):
    imageio.write_png(p["preds_small"] / f"{name}.png", np.zeros((8, 8, 3)))
  p["prior_small"] = root / "prior_small"  # relight.cli --prior: the training frames' names, the wrong size
  for k in range(4):
    imageio.write_png(p["prior_small"] / f"train_{k:03d}.png", np.zeros((8, 8, 3)))
  p["prior_garbage"] = root / "prior_garbage"  # not a PNG under a PNG's name
  shutil.copytree(p["prior_small"], p["prior_garbage"])
  (p["prior_garbage"] / "train_000.png").write_bytes(b"not a picture")
  p["prior_missing"] = root / "prior_missing"  # one training frame's image left out
  for k in range(3):
    imageio.write_png(p["prior_missing"] / f"train_{k:03d}.png", np.zeros((16, 16, 3)))
  p["preds_extra"] = root / "preds_extra"
  for name in ("test_000", "test_001", "holiday"):
    imageio.write_png(p["preds_extra"] / f"{name}.png", np.zeros((16, 16, 3)))
  p["preds_nan"] = root / "preds_nan"
  imageio.write_png(p["preds_nan"] / "test_000.png", np.zeros((16, 16, 3)))
  nan = np.zeros((16, 16, 3), np.float32)
  nan[3, 4] = np.nan
  import OpenImageIO as oiio  # imageio.write_exr refuses NaN: write one the way a buggy renderer would
  out = oiio.ImageOutput.create(str(p["preds_nan"] / "test_001.exr"))
  out.open(str(p["preds_nan"] / "test_001.exr"), oiio.ImageSpec(16, 16, 3, "float"))
  out.write_image(nan)
  out.close()
  # importers
  p["ns"] = _nerf_synthetic(root / "ns")
  p["ns_nofile"] = _edit_json(p["ns"], root / "ns_nofile", "transforms_train.json",
                              lambda d: d["frames"][0].pop("file_path"))
  p["ns_angle"] = _edit_json(p["ns"], root / "ns_angle", "transforms_train.json",
                             lambda d: d.update(camera_angle_x="wide"))
  p["ns_noimage"] = _edit_json(p["ns"], root / "ns_noimage", "transforms_train.json",
                               lambda d: d["frames"][1].update(file_path="./train/gone"))
  p["ns_pose"] = _edit_json(p["ns"], root / "ns_pose", "transforms_train.json",
                            lambda d: d["frames"][0].update(transform_matrix=[[1, 0], [0, 1]]))
  p["ns_badjson"] = root / "ns_badjson"
  shutil.copytree(p["ns"], p["ns_badjson"])
  (p["ns_badjson"] / "transforms_train.json").write_text("{")
  p["navi"] = _navi(root / "obj" / "wild_set")
  p["navi_dict"] = _edit_json(p["navi"], root / "navi_dict", "annotations.json", lambda d: d.clear())
  p["navi_nocam"] = _edit_json(p["navi"], root / "navi_nocam", "annotations.json", lambda d: d[0].pop("camera"))
  p["navi_split"] = _edit_json(p["navi"], root / "navi_split", "annotations.json", lambda d: d[1].update(split="dev"))
  p["navi_size"] = _edit_json(p["navi"], root / "navi_size", "annotations.json",
                              lambda d: d[0].update(image_size=[9, 8]))
  p["navi_q0"] = _edit_json(p["navi"], root / "navi_q0", "annotations.json",
                            lambda d: d[0]["camera"].update(q=[0, 0, 0, 0]))
  p["navi_nomask"] = root / "navi_nomask"
  shutil.copytree(p["navi"], p["navi_nomask"])
  (p["navi_nomask"] / "masks" / "001.png").unlink()
  # relight checkpoints
  p["export_truncated"] = _export_variant(root / "export_truncated", truncate=True)
  p["export_badjson"] = _export_variant(root / "export_badjson", record="{\"unet_config\": ")
  p["export_nokeys"] = _export_variant(root / "export_nokeys", record=json.dumps({"latent_scale": 1.0}))
  p["export_badconfig"] = _export_variant(root / "export_badconfig", record=json.dumps(
      {"latent_scale": 1.0, "image_size": 32, "unet_config": ["not", "a", "dict"], "vae_config": {}}))
  # nerfcast: a run folder whose saved config is another model's
  p["otherrun"] = root / "otherrun"
  p["otherrun"].mkdir()
  (p["otherrun"] / "run_info.json").write_text(json.dumps(
      {"image_set": None, "model_config": {"grid_levels": "999"}}))
  (p["otherrun"] / "config.gin").write_text("# the healthy run's config\n")
  (p["otherrun"] / "checkpoints" / "30").mkdir(parents=True)
  return p


# ----------------------------------------------------------------------------- the table

S = "{scene}"
D, E, I, R, N, C, L = "datagen", "eval", "importers", "relight", "nerfcast.train", "render_cli", "launch.demo"
T = "relight.train"
BN, BQ = "bench/bench_nerfcast.py", "bench/bench_relight_quality.py"
TINY_TRAIN = str(REPO / "gin_configs/relight/tiny_cpu.gin")
BATCH_8 = "train.batch_size = 8"  # the in-process tests see 8 devices (conftest)
GOOD_DG = ["--gin_param", "SceneConfig.num_train = 1", "--gin_param", "SceneConfig.num_test = 0",
           "--gin_param", "SceneConfig.resolution = 8", "--gin_param", "SceneConfig.spp = 1"]
RELIGHT = ["relight", "--checkpoint", str(SHIPPED_EXPORT), "--scene", S, "--no-progress"]
NC = ["--scene", S, "--no_progress", "--gin_configs", *NERFCAST_GIN]
UNWRITABLE = "/proc/mvrelight_no_such_dir"  # nothing can be created under /proc, even as root

# (id, cli, argv, output path key (checked untouched), substrings the error must contain)
CASES = [
    # relight.train: gin files and bindings, the dataset, --out; nothing is written
    ("rt-gin-missing", T, ["--gin_configs", "{missing}.gin", "--out", "{missing}"], "missing", ["{missing}.gin"]),
    ("rt-gin-unknown", T, ["--gin_configs", "{typo_gin}", "--out", "{missing}"], "missing", ["{typo_gin}"]),
    ("rt-binding-typo", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.datset = 'x'", "--out",
                            "{missing}"], "missing", ["--gin_bindings", "datset"]),
    ("rt-dataset-missing", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{missing}'",
                               "--out", "{missing}"], "missing", ["{missing}", "neither a dataset"]),
    ("rt-out-user", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{scene}'", BATCH_8,
                        "--out", "{user}"], "user", ["{user}", "--overwrite"]),
    ("rt-out-file", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{scene}'", BATCH_8,
                        "--out", "{file}"], "file", ["{file}", "not a folder"]),
    ("rt-batch-vs-devices", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{scene}'",
                                "train.batch_size = 3", "--out", "{missing}"], "missing",
     ["train.batch_size", "divisible"]),
    ("rt-noise-fraction", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{scene}'",
                              "train.max_noise_fraction = 2.0", "--out", "{missing}"], "missing",
     ["train.max_noise_fraction"]),
    ("rt-init-from-missing", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{scene}'",
                                 "train.vae_stage = None", "train.init_from = '{user}'", "--out", "{missing}"],
     "missing", ["{user}", "neither a training run"]),
    ("rt-init-from-models", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{scene}'",
                                "train.init_from_models = ('unet',)", "--out", "{missing}"], "missing",
     ["train.init_from_models"]),
    ("rt-dataset-one-view", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{oneview}'",
                                "--out", "{missing}"], "missing", ["{oneview}/scene.json", "at least 2"]),
    ("rt-dataset-width-text", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{strwidth}'",
                                  "--out", "{missing}"], "missing", ["{strwidth}/scene.json", "width"]),
    ("rt-dataset-not-scenes", T, ["--gin_configs", TINY_TRAIN, "--gin_bindings", "train.dataset = '{user}'",
                                  "--out", "{missing}"], "missing", ["{user}"]),
    # datagen: numbers, names, outputs
    ("dg-size-0", D, ["builtin", "shiny_demo", "--out", "{missing}", "--size", "0"], "missing", ["--size"]),
    ("dg-size-neg", D, ["builtin", "shiny_demo", "--out", "{missing}", "--size", "-5"], "missing", ["--size"]),
    ("dg-size-text", D, ["builtin", "shiny_demo", "--out", "{missing}", "--size", "big"], "missing", ["--size"]),
    ("dg-spp-0", D, ["builtin", "shiny_demo", "--out", "{missing}", "--spp", "0"], "missing", ["--spp"]),
    ("dg-builtin-name", D, ["builtin", "shiny_dmeo", "--out", "{missing}"], "missing", ["name", "shiny_dmeo"]),
    ("dg-builtin-out-user", D, ["builtin", "shiny_demo", "--out", "{user}", "--size", "8"], "user",
     ["{user}", "--overwrite"]),
    ("dg-builtin-out-file", D, ["builtin", "shiny_demo", "--out", "{file}", "--size", "8"], "file", ["{file}"]),
    ("dg-builtin-out-under-file", D, ["builtin", "shiny_demo", "--out", "{file}/scene", "--size", "8"], "file",
     ["{file}", "is a file"]),
    ("dg-out-unwritable", D, ["builtin", "shiny_demo", "--out", f"{UNWRITABLE}/scene", "--size", "8"], None,
     [UNWRITABLE]),
    ("dg-no-command", D, [], None, ["command"]),
    ("dg-scene-gin-missing", D, ["scene", "--gin_file", "{missing}.gin", "--out", "{missing}"], "missing",
     ["{missing}.gin", "does not exist"]),
    ("dg-scene-gin-unknown", D, ["scene", "--gin_file", "{typo_gin}", "--out", "{missing}"], "missing",
     ["{typo_gin}", "NoSuchConfigurable"]),
    ("dg-scene-gin-syntax", D, ["scene", "--gin_file", "{syntax_gin}", "--out", "{missing}"], "missing",
     ["{syntax_gin}"]),
    ("dg-scene-gin-param-typo", D, ["scene", "--gin_file", "{param_gin}", "--out", "{missing}"], "missing",
     ["{param_gin}", "resolutoin"]),
    ("dg-scene-binding-typo", D, ["scene", "--gin_param", "SceneConfig.num_trian = 2", "--out", "{missing}"],
     "missing", ["--gin_param", "num_trian"]),
    ("dg-scene-binding-unknown", D, ["scene", "--gin_param", "Foo.x = 1", "--out", "{missing}"], "missing",
     ["--gin_param", "Foo"]),
    ("dg-scene-binding-syntax", D, ["scene", "--gin_param", "SceneConfig.spp = = 2", "--out", "{missing}"],
     "missing", ["--gin_param"]),
    ("dg-scene-resolution-0", D, ["scene", "--gin_param", "SceneConfig.resolution = 0", "--out", "{missing}"],
     "missing", ["--gin_param", "resolution"]),
    ("dg-scene-num-train-0", D, ["scene", "--gin_param", "SceneConfig.num_train = 0", "--out", "{missing}"],
     "missing", ["--gin_param", "num_train"]),
    ("dg-scene-extra-set", D, ["scene", "--gin_param", "SceneConfig.extra_sets = ('relit_gtt',)", "--out",
                               "{missing}"], "missing", ["--gin_param", "relit_gtt"]),
    ("dg-scene-no-lights", D, ["scene", "--gin_param", "SceneConfig.lights = ()", "--out", "{missing}"],
     "missing", ["--gin_param", "lights"]),
    ("dg-scene-out-user", D, ["scene", *GOOD_DG, "--out", "{user}"], "user", ["{user}", "--overwrite"]),
    ("dg-scene-out-file", D, ["scene", *GOOD_DG, "--out", "{file}"], "file", ["{file}", "not a folder"]),
    ("dg-scene-mesh-missing", D, ["scene", *GOOD_DG, "--gin_param", "SceneConfig.asset = '{missing}.obj'",
                                  "--out", "{missing}"], "missing", ["{missing}.obj", "does not exist"]),
    ("dg-scene-mesh-garbage", D, ["scene", *GOOD_DG, "--gin_param", "SceneConfig.asset = '{garbage_mesh}'",
                                  "--out", "{missing}"], "missing", ["{garbage_mesh}"]),
    ("dg-scene-builtin-asset", D, ["scene", *GOOD_DG, "--gin_param", "SceneConfig.asset = 'builtin:teapot'",
                                   "--out", "{missing}"], "missing", ["builtin:teapot"]),
    ("dg-scene-map-png-as-exr", D, ["scene", *GOOD_DG, "--gin_param", "SceneConfig.lights = ('{png_as_exr}',)",
                                    "--out", "{missing}"], "missing", ["{png_as_exr}", "not a EXR"]),
    ("dg-scene-map-missing", D, ["scene", *GOOD_DG, "--gin_param", "SceneConfig.lights = ('{missing}.exr',)",
                                 "--out", "{missing}"], "missing", ["{missing}.exr"]),
    ("dg-scene-map-empty-dir", D, ["scene", *GOOD_DG, "--gin_param", "SceneConfig.lights = ('{empty}',)",
                                   "--out", "{missing}"], "missing", ["{empty}", "no environment maps"]),
    ("dg-scene-camera-inside", D, ["scene", *GOOD_DG, "--gin_param", "SceneConfig.camera_distance = 0.8",
                                   "--out", "{missing}"], "missing", ["camera_distance"]),
    ("dg-dataset-shard-5-of-2", D, ["dataset", "--out", "{missing}", "--shard", "5", "--num-shards", "2"],
     "missing", ["--shard"]),
    ("dg-dataset-shards-0", D, ["dataset", "--out", "{missing}", "--num-shards", "0"], "missing", ["--num-shards"]),
    ("dg-dataset-shard-neg", D, ["dataset", "--out", "{missing}", "--shard", "-1"], "missing", ["--shard"]),
    ("dg-dataset-max-scenes-0", D, ["dataset", "--out", "{missing}", "--max-scenes", "0"], "missing",
     ["--max-scenes"]),
    ("dg-dataset-gin-unknown", D, ["dataset", "--gin_file", "{typo_gin}", "--out", "{missing}"], "missing",
     ["{typo_gin}"]),
    ("dg-dataset-objects-0", D, ["dataset", "--gin_param", "DatasetConfig.num_objects = 0", "--out", "{missing}"],
     "missing", ["--gin_param", "num_objects"]),
    ("dg-dataset-objects-text", D, ["dataset", "--gin_param", "DatasetConfig.num_objects = 'many'", "--out",
                                    "{missing}"], "missing", ["--gin_param", "num_objects"]),
    ("dg-dataset-out-user", D, ["dataset", "--gin_param", "DatasetConfig.num_objects = 1", "--out", "{user}"],
     "user", ["{user}", "--overwrite"]),
    ("dg-dataset-out-foreign-scene", D, ["dataset", "--gin_param", "DatasetConfig.num_objects = 1", "--out",
                                         "{user_scene}"], "user_scene", ["{user_scene}", "dataset_config.json"]),
    ("dg-dataset-out-file", D, ["dataset", "--gin_param", "DatasetConfig.num_objects = 1", "--out", "{file}"],
     "file", ["{file}"]),
    ("dg-manifest-missing", D, ["manifest", "{missing}"], "missing", ["{missing}", "not a datagen dataset"]),
    ("dg-manifest-user", D, ["manifest", "{user}"], "user", ["{user}", "not a datagen dataset"]),
    ("dg-manifest-shards-0", D, ["manifest", "{user}", "--num-shards", "0"], "user", ["--num-shards"]),
    # eval.cli
    ("ev-scene-missing", E, ["--scene", "{missing}", "--pred", "m={preds_small}", "--out", "{missing}"],
     "missing", ["{missing}"]),
    ("ev-pred-no-equals", E, ["--scene", S, "--pred", "{preds_small}", "--out", "{missing}"], "missing",
     ["--pred"]),
    ("ev-pred-missing", E, ["--scene", S, "--pred", "m={missing}", "--out", "{missing}"], "missing",
     ["{missing}", "does not exist"]),
    ("ev-pred-wrong-size", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{missing}"], "missing",
     ["{preds_small}/test_000.png", "8x8"]),
    ("ev-pred-extra-file", E, ["--scene", S, "--pred", "m={preds_extra}", "--out", "{missing}"], "missing",
     ["{preds_extra}", "holiday"]),
    ("ev-pred-nan", E, ["--scene", S, "--pred", "m={preds_nan}", "--out", "{missing}"], "missing",
     ["{preds_nan}/test_001.exr", "NaN"]),
    ("ev-pred-missing-frame", E, ["--scene", S, "--pred", "m={empty}", "--out", "{missing}"], "missing",
     ["{empty}/test_000.png", "missing"]),
    ("ev-scene-width-text", E, ["--scene", "{strwidth}", "--pred", "m={preds_small}", "--out", "{missing}"],
     "missing", ["{strwidth}/scene.json", "width"]),
    ("ev-no-test-frames", E, ["--scene", "{notest}", "--pred", "m={preds_small}", "--out", "{missing}"],
     "missing", ["{notest}"]),
    ("ev-gin-missing", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{missing}", "--gin_file",
                           "{missing}.gin"], "missing", ["{missing}.gin", "does not exist"]),
    ("ev-gin-unknown", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{missing}", "--gin_file",
                           "{typo_gin}"], "missing", ["{typo_gin}", "NoSuchConfigurable"]),
    ("ev-binding-typo", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{missing}", "--gin_param",
                            "make_protocol.nmae = 'full'"], "missing", ["--gin_param", "nmae"]),
    ("ev-binding-bad-value", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{missing}", "--gin_param",
                                 "make_protocol.name = 'fulll'"], "missing", ["fulll"]),
    ("ev-protocol", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{missing}", "--protocol", "best"],
     "missing", ["--protocol"]),
    ("ev-out-user", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{user}"], "user",
     ["{user}", "--overwrite"]),
    ("ev-out-foreign-scene", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{user_scene}"], "user_scene",
     ["{user_scene}", "--overwrite"]),
    ("ev-combine-out-user", E, ["--combine", "{garbage_json}", "--out", "{user}"], "user", ["{user}", "--overwrite"]),
    ("ev-out-file", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{file}"], "file", ["{file}"]),
    ("ev-out-under-file", E, ["--scene", S, "--pred", "m={preds_small}", "--out", "{file}/eval"], "file",
     ["{file}", "is a file"]),
    ("ev-combine-missing", E, ["--combine", "{missing}.json", "--out", "{missing}"], "missing",
     ["{missing}.json", "does not exist"]),
    ("ev-combine-garbage", E, ["--combine", "{garbage_json}", "--out", "{missing}"], "missing", ["{garbage_json}"]),
    ("ev-combine-not-results", E, ["--combine", "{scene}/scene.json", "--out", "{missing}"], "missing",
     ["{scene}/scene.json"]),
    ("ev-combine-and-scene", E, ["--combine", "{garbage_json}", "--scene", S, "--out", "{missing}"], "missing",
     ["--combine"]),
    ("ev-no-scene", E, ["--pred", "m={preds_small}", "--out", "{missing}"], "missing", ["--scene"]),
    ("ev-no-out", E, ["--scene", S, "--pred", "m={preds_small}"], None, ["--out"]),
    # eval.importers
    ("im-src-missing", I, ["nerf-synthetic", "{missing}", "--out", "{missing}_out"], "missing", ["{missing}"]),
    ("im-ns-no-transforms", I, ["nerf-synthetic", "{empty}", "--out", "{missing}"], "missing",
     ["transforms_train.json", "does not exist"]),
    ("im-ns-reference-99", I, ["nerf-synthetic", "{ns}", "--out", "{missing}", "--reference", "99"], "missing",
     ["transforms_train.json", "--reference 99"]),
    ("im-ns-reference-neg", I, ["nerf-synthetic", "{ns}", "--out", "{missing}", "--reference", "-1"], "missing",
     ["--reference"]),
    ("im-ns-bad-json", I, ["nerf-synthetic", "{ns_badjson}", "--out", "{missing}"], "missing",
     ["{ns_badjson}/transforms_train.json", "JSON"]),
    ("im-ns-no-file-path", I, ["nerf-synthetic", "{ns_nofile}", "--out", "{missing}"], "missing",
     ["{ns_nofile}/transforms_train.json", "frame 0"]),
    ("im-ns-angle-text", I, ["nerf-synthetic", "{ns_angle}", "--out", "{missing}"], "missing",
     ["{ns_angle}/transforms_train.json", "camera_angle_x"]),
    ("im-ns-image-missing", I, ["nerf-synthetic", "{ns_noimage}", "--out", "{missing}"], "missing",
     ["gone.png", "does not exist"]),
    ("im-ns-bad-pose", I, ["nerf-synthetic", "{ns_pose}", "--out", "{missing}"], "missing",
     ["{ns_pose}/transforms_train.json", "frame 0"]),
    ("im-ns-downscale", I, ["nerf-synthetic", "{ns}", "--out", "{missing}", "--downscale", "2"], "missing",
     ["--downscale"]),
    ("im-ns-out-foreign-scene", I, ["nerf-synthetic", "{ns}", "--out", "{user_scene}"], "user_scene",
     ["{user_scene}/scene.json", "--overwrite"]),
    ("im-ns-out-file", I, ["nerf-synthetic", "{ns}", "--out", "{file}"], "file", ["{file}"]),
    ("im-navi-no-annotations", I, ["navi", "{empty}", "--out", "{missing}"], "missing",
     ["annotations.json", "does not exist"]),
    ("im-navi-not-a-list", I, ["navi", "{navi_dict}", "--out", "{missing}"], "missing",
     ["{navi_dict}/annotations.json", "non-empty list"]),
    ("im-navi-no-camera", I, ["navi", "{navi_nocam}", "--out", "{missing}"], "missing",
     ["{navi_nocam}/annotations.json", "annotation 0"]),
    ("im-navi-reference-99", I, ["navi", "{navi}", "--out", "{missing}", "--reference", "99"], "missing",
     ["annotations.json", "--reference 99"]),
    ("im-navi-reference-99-downscaled", I, ["navi", "{navi}", "--out", "{missing}", "--reference", "99",
                                            "--downscale", "2"], "missing", ["--reference 99"]),
    ("im-navi-downscale-0", I, ["navi", "{navi}", "--out", "{missing}", "--downscale", "0"], "missing",
     ["--downscale"]),
    ("im-navi-no-mask", I, ["navi", "{navi_nomask}", "--out", "{missing}"], "missing",
     ["{navi_nomask}/masks/001.png", "does not exist"]),
    ("im-navi-size", I, ["navi", "{navi_size}", "--out", "{missing}"], "missing",
     ["{navi_size}/images/000.png", "annotations.json says"]),
    ("im-navi-split", I, ["navi", "{navi_split}", "--out", "{missing}"], "missing",
     ["{navi_split}/annotations.json", "dev"]),
    ("im-navi-zero-q", I, ["navi", "{navi_q0}", "--out", "{missing}"], "missing",
     ["{navi_q0}/annotations.json", "q is zero"]),
    ("im-navi-out-foreign-scene", I, ["navi", "{navi}", "--out", "{user_scene}"], "user_scene",
     ["{user_scene}/scene.json", "--overwrite"]),
    ("im-navi-downscale-over-user-images", I, ["navi", "{navi}", "--out", "{user_imgs}", "--downscale", "2"],
     "user_imgs", ["{user_imgs}/images_2", "--overwrite"]),
    ("im-out-unwritable", I, ["navi", "{navi}", "--out", f"{UNWRITABLE}/scene"], None, [UNWRITABLE]),
    ("im-layout", I, ["colmap", "{navi}", "--out", "{missing}"], "missing", ["layout"]),
    # relight.cli
    ("rl-steps-0", R, [*RELIGHT, "--out", "{missing}", "--steps", "0"], "missing", ["--steps"]),
    ("rl-group-size-1", R, [*RELIGHT, "--out", "{missing}", "--group-size", "1"], "missing", ["--group-size"]),
    ("rl-reference-neg", R, [*RELIGHT, "--out", "{missing}", "--reference", "-1"], "missing", ["--reference"]),
    ("rl-reference-99", R, [*RELIGHT, "--out", "{missing}", "--reference", "99"], "missing",
     ["{scene}", "--reference 99"]),
    ("rl-guidance-text", R, [*RELIGHT, "--out", "{missing}", "--guidance", "lots"], "missing", ["--guidance"]),
    ("rl-sampler", R, [*RELIGHT, "--out", "{missing}", "--sampler", "euler"], "missing", ["--sampler"]),
    ("rl-out-user", R, [*RELIGHT, "--out", "{user}"], "user", ["{user}", "--overwrite"]),
    ("rl-prior-missing", R, [*RELIGHT, "--out", "{missing}", "--prior", "{missing}_prior"], "missing",
     ["{missing}_prior", "not a folder"]),
    ("rl-prior-missing-image", R, [*RELIGHT, "--out", "{missing}", "--prior", "{prior_missing}"], "missing",
     ["{prior_missing}/train_003.png", "missing", "one image per training frame"]),
    ("rl-prior-size", R, [*RELIGHT, "--out", "{missing}", "--prior", "{prior_small}"], "missing",
     ["{prior_small}/train_000.png", "8x8", "16x16"]),
    ("rl-prior-garbage", R, [*RELIGHT, "--out", "{missing}", "--prior", "{prior_garbage}"], "missing",
     ["{prior_garbage}/train_000.png", "cannot"]),
    ("rl-out-file", R, [*RELIGHT, "--out", "{file}"], "file", ["{file}", "not a folder"]),
    ("rl-out-under-file", R, [*RELIGHT, "--out", "{file}/relit"], "file", ["{file}", "is a file"]),
    ("rl-scene-missing", R, ["relight", "--checkpoint", str(SHIPPED_EXPORT), "--scene", "{missing}", "--out",
                             "{missing}_out"], "missing", ["{missing}"]),
    ("rl-scene-width-text", R, ["relight", "--checkpoint", str(SHIPPED_EXPORT), "--scene", "{strwidth}", "--out",
                                "{missing}"], "missing", ["{strwidth}/scene.json", "width"]),
    ("rl-checkpoint-missing", R, ["relight", "--checkpoint", "{missing}", "--scene", S, "--out", "{empty}/x"],
     "empty", ["{missing}"]),
    ("rl-checkpoint-truncated", R, ["relight", "--checkpoint", "{export_truncated}", "--scene", S, "--out",
                                    "{missing}"], "missing", ["{export_truncated}/params.npz"]),
    ("rl-checkpoint-bad-json", R, ["relight", "--checkpoint", "{export_badjson}", "--scene", S, "--out",
                                   "{missing}"], "missing", ["{export_badjson}/relight_export.json"]),
    ("rl-checkpoint-no-keys", R, ["relight", "--checkpoint", "{export_nokeys}", "--scene", S, "--out",
                                  "{missing}"], "missing", ["{export_nokeys}/relight_export.json"]),
    ("rl-checkpoint-bad-config", R, ["relight", "--checkpoint", "{export_badconfig}", "--scene", S, "--out",
                                     "{missing}"], "missing", ["{export_badconfig}/relight_export.json"]),
    ("rl-export-run-missing", R, ["export", "--run", "{missing}", "--out", "{missing}_out"], "missing",
     ["{missing}", "not a training run"]),
    ("rl-export-out-user", R, ["export", "--run", "{missing}", "--out", "{user}"], "user",
     ["{user}", "--overwrite"]),
    ("rl-export-out-file", R, ["export", "--run", "{missing}", "--out", "{file}"], "file", ["{file}"]),
    ("rl-size-devices-0", R, ["size", "--devices", "0", "--out", "{missing}.json"], "missing", ["--devices"]),
    ("rl-size-fsdp-0", R, ["size", "--fsdp", "0", "--out", "{missing}.json"], "missing", ["--fsdp"]),
    ("rl-size-frames-1", R, ["size", "--frames", "1", "--out", "{missing}.json"], "missing", ["--frames"]),
    ("rl-size-config", R, ["size", "--config", "huge", "--out", "{missing}.json"], "missing", ["--config"]),
    ("rl-size-out-folder", R, ["size", "--config", "tiny", "--out", "{user}"], "user", ["{user}", "is a folder"]),
    ("rl-size-target", R, ["size", "--target", "v5p:9", "--out", "{missing}.json"], "missing",
     ["--target", "unknown TPU target 'v5p:9'"]),
    ("rl-size-unet-fields-json", R, ["size", "--unet-fields", "channels=16", "--out", "{missing}.json"], "missing",
     ["--unet-fields", "not JSON"]),
    ("rl-size-unet-fields-unknown", R, ["size", "--unet-fields", '{{"widths": [8]}}', "--out", "{missing}.json"],
     "missing", ["--unet-fields", "unknown UNetConfig fields ['widths']"]),
    ("rl-size-unet-fields-bad", R, ["size", "--config", "tiny", "--unet-fields", '{{"channels": [12, 24]}}', "--out", "{missing}.json"],
     "missing", ["--unet-fields", "width 12 not divisible"]),
    ("rl-size-out-not-a-report", R, ["size", "--config", "tiny", "--out", "{sizing_notes}"], "sizing_notes",
     ["{sizing_notes}", "not a sizing report"]),
    ("rl-no-command", R, [], None, ["command"]),
    # nerfcast.train
    ("nc-scene-missing", N, ["--scene", "{missing}", "--out", "{missing}_run", "--no_progress"], "missing",
     ["{missing}"]),
    ("nc-gin-missing", N, [*NC, "{missing}.gin", "--out", "{missing}"], "missing", ["{missing}.gin", "does not exist"]),
    ("nc-gin-unknown", N, [*NC, "{typo_gin}", "--out", "{missing}"], "missing", ["{typo_gin}", "NoSuchConfigurable"]),
    ("nc-binding-typo", N, [*NC, "--gin_bindings", "TrainConfig.max_stepz = 3", "--out", "{missing}"], "missing",
     ["--gin_bindings", "max_stepz"]),
    ("nc-binding-syntax", N, [*NC, "--gin_bindings", "TrainConfig.max_steps = = 3", "--out", "{missing}"],
     "missing", ["--gin_bindings"]),
    ("nc-max-steps-0", N, [*NC, "--gin_bindings", "TrainConfig.max_steps = 0", "--out", "{missing}"], "missing",
     ["max_steps"]),
    ("nc-batch-0", N, [*NC, "--gin_bindings", "TrainConfig.batch_size = 0", "--out", "{missing}"], "missing",
     ["batch_size"]),
    ("nc-dtype", N, [*NC, "--gin_bindings", "TrainConfig.compute_dtype = 'float16'", "--out", "{missing}"],
     "missing", ["float16"]),
    ("nc-lr-negative", N, [*NC, "--gin_bindings", "TrainConfig.lr_init = -1.0", "--out", "{missing}"], "missing",
     ["learning rates"]),
    ("nc-color-space", N, [*NC, "--gin_bindings", "DataConfig.color_space = 'xyz'", "--out", "{missing}"],
     "missing", ["color_space"]),
    ("nc-one-view", N, ["--scene", "{oneview}", "--no_progress", "--gin_configs", *NERFCAST_GIN, "--out",
                        "{missing}"],
     "missing", ["{oneview}/scene.json", "at least 2 views"]),
    ("nc-zero-mask", N, ["--scene", "{zeromask}", "--no_progress", "--gin_configs", *NERFCAST_GIN, "--out",
                         "{missing}"], "missing", ["{zeromask}/masks/train_001.png", "all zero"]),
    ("nc-width-text", N, ["--scene", "{strwidth}", "--no_progress", "--gin_configs", *NERFCAST_GIN, "--out",
                          "{missing}"], "missing", ["{strwidth}/scene.json", "width"]),
    ("nc-image-set", N, [*NC, "--image_set", "relit_gtt", "--out", "{missing}"], "missing",
     ["{scene}/scene.json", "relit_gtt"]),
    ("nc-out-file", N, [*NC, "--out", "{file}"], "file", ["{file}"]),
    ("nc-out-user", N, [*NC, "--out", "{user}"], "user", ["{user}", "--overwrite"]),
    ("nc-out-foreign-scene", N, [*NC, "--out", "{user_scene}"], "user_scene", ["{user_scene}", "run_info.json"]),
    ("nc-out-unwritable", N, [*NC, "--out", f"{UNWRITABLE}/run"], None, [UNWRITABLE]),
    ("nc-resume-other-model", N, [*NC, "--out", "{otherrun}"], "otherrun",
     ["{otherrun}", "cannot resume", "grid_levels"]),
    # nerfcast.render_cli
    ("rc-chunk-0", C, ["--run", "{otherrun}", "--scene", S, "--chunk", "0"], "otherrun", ["--chunk"]),
    ("rc-turntable-neg", C, ["--run", "{otherrun}", "--scene", S, "--turntable_frames", "-3"], "otherrun",
     ["--turntable_frames"]),
    ("rc-fps-0", C, ["--run", "{otherrun}", "--scene", S, "--fps", "0"], "otherrun", ["--fps"]),
    ("rc-step-neg", C, ["--run", "{otherrun}", "--scene", S, "--step", "-1"], "otherrun", ["--step"]),
    ("rc-devices-0", C, ["--run", "{otherrun}", "--scene", S, "--num_devices", "0"], "otherrun", ["--num_devices"]),
    ("rc-run-missing", C, ["--run", "{missing}", "--scene", S], "missing", ["{missing}/config_all.gin"]),
    ("rc-run-not-a-run", C, ["--run", "{user}", "--scene", S], "user", ["{user}/config_all.gin"]),
    ("rc-out-user", C, ["--run", "{otherrun}", "--scene", S, "--out", "{user}"], "user",
     ["{user}", "--overwrite"]),
    ("rc-out-file", C, ["--run", "{otherrun}", "--scene", S, "--out", "{file}"], "file", ["{file}"]),
    # launch.demo
    ("demo-size-0", L, ["--out", "{missing}", "--size", "0"], "missing", ["--size"]),
    ("demo-size-4", L, ["--out", "{missing}", "--size", "4"], "missing", ["--size"]),
    ("demo-steps-0", L, ["--out", "{missing}", "--steps", "0"], "missing", ["--steps"]),
    ("demo-batch-0", L, ["--out", "{missing}", "--batch_size", "-1"], "missing", ["--batch_size"]),
    ("demo-protocol", L, ["--out", "{missing}", "--protocol", "photo"], "missing", ["--protocol", "object"]),
    ("demo-out-file", L, ["--out", "{file}"], "file", ["{file}"]),
    ("demo-out-user", L, ["--out", "{user}"], "user", ["{user}", "--overwrite"]),
    # benches that write a folder
    ("bench-nerfcast-out-user", BN, ["--out", "{user}"], "user", ["{user}", "--overwrite"]),
    ("bench-nerfcast-out-file", BN, ["--out", "{file}"], "file", ["{file}", "not a folder"]),
    ("bench-nerfcast-step-marks", BN, ["--step_marks", "200,x", "--out", "{missing}"], "missing",
     ["--step_marks", "'200,x'"]),
    ("bench-relight-quality-out-user", BQ, ["--checkpoint", str(SHIPPED_EXPORT), "--out", "{user}"], "user",
     ["{user}", "--overwrite"]),
]

# Real entry points (python -m ...): the exit code and message must reach the shell.
SUBPROCESS_CASES = [
    ("sub-dg-size-0", "datagen.cli", ["builtin", "shiny_demo", "--out", "{missing}", "--size", "0"], "missing",
     ["--size"]),
    ("sub-im-reference-99", "eval.importers", ["navi", "{navi}", "--out", "{missing}", "--reference", "99"],
     "missing", ["--reference 99"]),
    ("sub-rl-out-user", "relight.cli", [*RELIGHT, "--out", "{user}"], "user", ["{user}", "--overwrite"]),
    ("sub-nc-one-view", "nerfcast.train", ["--scene", "{oneview}", "--out", "{missing}", "--no_progress"], "missing",
     ["{oneview}/scene.json"]),
]


def _main(cli: str):
  if cli == D:
    from datagen.cli import main
  elif cli == E:
    from eval.cli import main
  elif cli == I:
    from eval.importers import main
  elif cli == R:
    from relight.cli import main
  elif cli == N:
    from nerfcast.train import main
  elif cli == L:
    from launch.demo import main
  elif cli == T:
    from relight.train import main
  elif cli in (BN, BQ):  # scripts, not modules: loaded from their files
    import importlib.util  # noqa: PLC0415
    spec = importlib.util.spec_from_file_location(Path(cli).stem, REPO / cli)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    main = module.main
  else:
    from nerfcast.render_cli import main
  return main


def _fill(text: str, w: dict) -> str:
  return text.format(**{k: str(v) for k, v in w.items()})


def _state(path: Path | None):
  """What is at `path` (file bytes, or every file's hash under a folder), plus temporary siblings."""
  if path is None:
    return None
  siblings = sorted(p.name for p in path.parent.glob(f".{path.name}.*")) if path.parent.exists() else []
  if path.is_file():
    return "file", path.read_bytes(), siblings
  if path.is_dir():
    files = {str(p.relative_to(path)): hashlib.sha1(p.read_bytes()).hexdigest()
             for p in sorted(path.rglob("*")) if p.is_file()}
    return "dir", files, siblings
  return "absent", os.path.lexists(path), siblings


def _check(code, err: str, before, after, expect: list[str]):
  assert code not in (0, None), f"exit code {code}; stderr:\n{err}"
  assert "Traceback" not in err, err
  for text in expect:
    assert text in err, f"{text!r} not in the error:\n{err}"
  assert after == before, "the output path changed"


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_rejected_cleanly(case, w, capsys):
  name, cli, argv, out_key, expect = case
  w = dict(w, missing=w["root"] / f"absent_{name}")  # each case its own: one that writes cannot hide others
  out = Path(w[out_key]) if out_key else None
  before = _state(out)
  try:
    code = _main(cli)([_fill(a, w) for a in argv])
  except SystemExit as e:  # argparse
    code = e.code
  err = capsys.readouterr().err
  _check(code, err, before, _state(out), [_fill(t, w) for t in expect])
  errors = [line for line in err.splitlines() if "error:" in line]
  assert len(errors) == 1, err  # one line of error (argparse puts its usage above it)


@pytest.mark.parametrize("case", SUBPROCESS_CASES, ids=[c[0] for c in SUBPROCESS_CASES])
def test_bad_input_is_rejected_cleanly_from_the_shell(case, w):
  name, module, argv, out_key, expect = case
  w = dict(w, missing=w["root"] / f"absent_{name}")
  out = Path(w[out_key])
  before = _state(out)
  proc = subprocess.run([sys.executable, "-m", module, *[_fill(a, w) for a in argv]], cwd=REPO,
                        capture_output=True, text=True, timeout=300)
  _check(proc.returncode, proc.stderr, before, _state(out), [_fill(t, w) for t in expect])


def test_the_table_is_large():
  assert len(CASES) + len(SUBPROCESS_CASES) >= 100
