"""Optional importers, the variant fallback, gin configs and the public API."""
import base64
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from datagen import envmaps, importers_optional
from datagen.builtins import builtin_config
from datagen.config import DatasetConfig, SceneConfig, from_gin
from eval import imageio
from eval.errors import InputError

REPO = Path(__file__).resolve().parents[2]
GIN = REPO / "gin_configs" / "datagen"


def test_pmndrs_exr_js_decodes_to_the_same_map(tmp_path):
  env = envmaps.studio(np.random.default_rng(0), 8)
  imageio.write_exr(tmp_path / "src.exr", env)
  payload = base64.b64encode((tmp_path / "src.exr").read_bytes()).decode()
  pkg = tmp_path / "package" / "dist" / "hdri"
  pkg.mkdir(parents=True)
  (pkg / "studio.exr.js").write_text(f'export default "data:application/octet-stream;base64,{payload}";\n')
  (out,) = importers_optional.import_pmndrs(tmp_path / "package", tmp_path / "maps")
  assert out.name == "studio.exr"
  assert np.allclose(envmaps.load_envmap(out), imageio.read_image(tmp_path / "src.exr"), rtol=1e-3)
  (pkg / "bad.exr.js").write_text('export default "data:application/octet-stream;base64,aGVsbG8=";')
  with pytest.raises(InputError, match="not an OpenEXR"):
    importers_optional.decode_exr_js(pkg / "bad.exr.js", tmp_path / "bad.exr")


def test_pybullet_meshes_load():
  if importers_optional.pybullet_data_dir() is None:
    pytest.skip("optional: pybullet (pip install pybullet==3.2.7) is not installed here")
  from datagen import assets
  for path in importers_optional.pybullet_meshes(limit=3):
    assert len(assets.load_mesh(path).parts) >= 1


def test_llvm_failure_falls_back_to_scalar_and_renders(tmp_path):
  """A broken libLLVM: warning, scalar_rgb, and a scene that still renders right."""
  code = (
      "import warnings, numpy as np\n"
      "warnings.simplefilter('always')\n"
      "from datagen import backend, assets, materials\n"
      "from datagen.scene_writer import write_scene\n"
      "from datagen.config import SceneConfig\n"
      "from eval.scene import load_scene, load_split\n"
      "asset = assets.sphere_asset(materials.Material('diffuse', (0.5, 0.25, 0.125)))\n"
      f"cfg = SceneConfig(num_train=1, num_test=1, resolution=8, spp=16, lights=({str(tmp_path / 'c.exr')!r},), augment=False, extra_sets=())\n"
      f"s = write_scene(cfg, {str(tmp_path / 'scene')!r}, asset=asset)\n"
      "print('VARIANT', backend.variant(), s.provenance['variant'])\n"
      "d = load_split(load_scene(s.root), 'test')\n"
      "sel = d.masks[0] > 0.999\n"
      "print('MEAN', *d.images[0][sel].mean(0))\n"
      "from datagen.render import Renderer\n"
      "from datagen import cameras, envmaps\n"
      "from eval import cameras as ec\n"
      "box = assets.perturbable(assets.procedural_asset(0, 'box'))\n"
      "out = Renderer().render(box, envmaps.constant(1.0), ec.look_at([3, 1, 1], [0, 0, 0]), cameras.intrinsics_for(40.0, 8), spp=2)\n"
      "print('MESH', float(out.alpha.mean()), bool(np.isfinite(out.rgb).all()))\n"
      "sky = envmaps.sunsky(np.random.default_rng(0), 8, sun_to_sky=100.0)\n"
      "print('SKY', float(envmaps.mean_radiance(sky, True)))\n")
  imageio.write_exr(tmp_path / "c.exr", envmaps.constant(2.0, 8))
  env = {**__import__("os").environ, "DRJIT_LIBLLVM_PATH": "/nonexistent/libLLVM.so"}
  env.pop("DATAGEN_VARIANT", None)
  out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
  assert out.returncode == 0, out.stderr[-3000:]
  assert "VARIANT scalar_rgb scalar_rgb" in out.stdout
  assert "using mitsuba variant 'scalar_rgb'" in out.stderr
  mean = np.array([float(x) for x in out.stdout.split("MEAN")[1].split("MESH")[0].split()])
  mesh_alpha, finite = out.stdout.split("MESH")[1].split("SKY")[0].split()
  # the scalar variant bakes the same sky as the JIT variant of this process
  sky = envmaps.sunsky(np.random.default_rng(0), 8, sun_to_sky=100.0)
  assert np.isclose(float(out.stdout.split("SKY")[1]), envmaps.mean_radiance(sky, True), rtol=1e-4)
  assert float(mesh_alpha) > 0.05 and finite == "True"
  expected = np.array([1.0, 0.5, 0.25])  # albedo * L, compared in linear space
  assert np.allclose(mean, expected, rtol=0.05), mean


def test_gin_configs_parse():
  paper = from_gin(GIN / "paper.gin")
  assert (paper.num_train, paper.num_test, paper.resolution) == (64, 36, 512)
  small = from_gin(GIN / "small_cpu.gin")
  assert (small.num_train, small.num_test, small.resolution) == (16, 8, 64)
  demo = from_gin(GIN / "builtin_demo.gin")
  assert demo == builtin_config("shiny_demo", 64)
  ds = from_gin(GIN / "train_set.gin", kind=DatasetConfig)
  assert ds.mirror_copies and ds.scene.extra_sets == ("relit_gt",) and ds.scene.num_test == 0
  assert from_gin(None, ["SceneConfig.spp = 3"]).spp == 3
  assert SceneConfig().spp == 16  # gin state does not leak
  with pytest.raises(InputError, match="does not exist"):
    from_gin(GIN / "nope.gin")


def test_cli_help_and_bad_input_exit_code(tmp_path):
  out = subprocess.run([sys.executable, "-m", "datagen.cli", "--help"], cwd=REPO, capture_output=True, text=True, timeout=60)
  assert out.returncode == 0 and "dataset" in out.stdout and "manifest" in out.stdout
  out = subprocess.run([sys.executable, "-m", "datagen.cli", "manifest", str(tmp_path)], cwd=REPO,
                       capture_output=True, text=True, timeout=60)
  assert out.returncode == 2 and "not a datagen dataset" in out.stderr


def test_gin_include_resolves_from_any_cwd(tmp_path, monkeypatch):
  monkeypatch.chdir(tmp_path)
  ds = from_gin(GIN / "train_set_tiny.gin", kind=DatasetConfig)
  assert ds.num_objects == 2 and ds.scene.resolution == 32 and ds.mirror_copies  # tiny overrides + included base
