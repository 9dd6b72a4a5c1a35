"""The cone-casting skip on real renders: never a metal or a mirror called diffuse.

datagen renders a sphere and a bumpy blob in several materials and roughnesses (24 px,
4 views, each under its own lighting), and spheres under one lighting for every view
(32 px, 6 views: flat overcast light, where highlights are faint, and studio light).
The skip decides from the scene's provenance (its materials) when it has one, else by
measuring the images; when unsure, cones stay on.
"""
import os
import shutil

import numpy as np
import pytest

from eval.scene import load_scene, save_scene
from nerfcast import data as data_lib
from nerfcast import skips
from nerfcast.model import NerfCastConfig

# The module's tests share rendered scenes (module fixtures): one worker runs them all.
pytestmark = pytest.mark.xdist_group("nerfcast_skips_materials")

if os.environ.get("CI") != "true":
  pytest.importorskip("mitsuba", reason="datagen's renderer (mitsuba) is not installed")

from datagen import assets, materials as mat  # noqa: E402
from datagen.config import SceneConfig  # noqa: E402
from datagen.render import Renderer  # noqa: E402
from datagen.scene_writer import write_scene  # noqa: E402

METALS = {  # name: (material, roughness <= 0.5: the measurement alone must see it too)
    "al_smooth": (mat.Material("conductor", (1, 1, 1), roughness=0.02, conductor="Al"), True),
    "al_rough": (mat.Material("conductor", (1, 1, 1), roughness=0.5, conductor="Al"), True),
    "au_glossy": (mat.Material("conductor", (1, 1, 1), roughness=0.3, conductor="Au"), True),
    "cu_matte": (mat.Material("conductor", (1, 1, 1), roughness=1.0, conductor="Cu"), False),
    "mirror": (mat.mirror(), True),
}
OTHERS = {"diffuse_grey": mat.Material("diffuse", (0.7, 0.7, 0.7)),
          "diffuse_red": mat.Material("diffuse", (0.7, 0.1, 0.1)),
          "plastic_glossy": mat.Material("plastic", (0.5, 0.5, 0.5), roughness=0.05)}


def _asset(shape, material):
  if shape == "sphere":
    return assets.sphere_asset(material)
  v, f, _ = assets._shape_mesh("bumpy", np.random.default_rng(0))  # noqa: SLF001
  return assets.normalise(assets.Asset("bumpy", [assets.Part(material, vertices=v, faces=f)]))


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
  root = tmp_path_factory.mktemp("materials")
  renderer = Renderer(None, max_depth=4)
  cfg = SceneConfig(num_train=4, num_test=0, resolution=24, spp=8, extra_sets=(), env_height=32)
  out = {}
  for shape in ("sphere", "bumpy"):
    for name, material in {**{k: m for k, (m, _) in METALS.items()}, **OTHERS}.items():
      folder = root / f"{shape}_{name}"
      write_scene(cfg, folder, seed=3, renderer=renderer, asset=_asset(shape, material))
      out[(shape, name)] = folder
  return out


def _without_materials(folder, tmp_path, hdr=True):
  """A copy whose provenance no longer says what it is made of (an imported capture)."""
  copy = tmp_path / f"{folder.name}_unknown{'' if hdr else '_ldr'}"
  shutil.copytree(folder, copy)
  scene = load_scene(copy)
  scene.provenance.pop("asset")
  scene.material_class = "unknown"
  if not hdr:
    for f in scene.frames:
      f.aovs.pop("linear", None)
  save_scene(scene)
  return copy


def _verdict(folder):
  return skips.diffuse_verdict(data_lib.SceneData(folder, load_test=False), skips.SkipConfig())


def test_materials_in_the_provenance_decide(scenes):
  for (shape, name), folder in scenes.items():
    verdict, why = _verdict(folder)
    assert verdict == ("diffuse" if name.startswith("diffuse") else "not diffuse"), (shape, name, why)
  # Through the rule itself: a metal keeps its cones, a diffuse object loses them.
  cfg = NerfCastConfig(cast_reflections=True)
  metal, _ = skips.apply_skips(cfg, data_lib.SceneData(scenes[("sphere", "al_rough")], load_test=False))
  grey, messages = skips.apply_skips(cfg, data_lib.SceneData(scenes[("sphere", "diffuse_grey")], load_test=False))
  assert metal.cast_reflections is True
  assert grey.cast_reflections is False and any("cast_reflections" in m for m in messages)


def test_measurement_never_calls_a_metal_or_mirror_diffuse(scenes, tmp_path):
  for (shape, name), folder in scenes.items():
    verdict, why = _verdict(_without_materials(folder, tmp_path))
    assert "(HDR)" in why, why  # measured on the unclipped linear EXRs datagen writes
    if METALS.get(name, (None, False))[1]:
      assert verdict != "diffuse", (shape, name, why)


def test_display_images_with_saturated_highlights_are_unsure(scenes, tmp_path):
  # Without the linear EXRs the 8-bit images clip every highlight at 1: cones stay on.
  for name in ("mirror", "al_rough", "diffuse_grey"):
    verdict, why = _verdict(_without_materials(scenes[("sphere", name)], tmp_path, hdr=False))
    assert verdict == "unsure" and "saturated" in why, (name, why)


def test_builtin_demo_scenes_diffuse_twin_skips_cones_shiny_keeps_them(tmp_path):
  """The bench's built-in scenes: `diffuse_demo` (matte paint) drops cone casting from its
  provenance; `shiny_demo` (glossy plastic, gold) and `gold_knot` (rough gold, one light) keep it."""
  import datagen
  decided = {}
  for name in ("diffuse_demo", "shiny_demo", "gold_knot"):
    root = datagen.builtin_scene(name, tmp_path / name, size=16, num_train=2, num_test=1, spp=4).root
    config, fired = skips.apply_skips(NerfCastConfig(), data_lib.SceneData(root), skips.SkipConfig())
    decided[name] = config.cast_reflections
  assert decided == {"diffuse_demo": False, "shiny_demo": True, "gold_knot": True}


# One lighting for all views: the view-dependence measure applies. Overcast is the hard
# case: a mirror or a rough gold sphere shows no highlight brighter than 2.4x its median.
LIT_ALIKE = {"matte": mat.Material("diffuse", (0.7, 0.7, 0.7)),
             "gold_rough": mat.Material("conductor", (1, 1, 1), roughness=0.45, conductor="Au"),
             "gold_glossy": mat.Material("conductor", (1, 1, 1), roughness=0.3, conductor="Au"),
             "al_smooth": mat.Material("conductor", (1, 1, 1), roughness=0.02, conductor="Al"),
             "mirror": mat.mirror(),
             "plastic_glossy": mat.Material("plastic", (0.5, 0.5, 0.5), roughness=0.05)}


@pytest.fixture(scope="module")
def lit_alike_scenes(tmp_path_factory):
  root = tmp_path_factory.mktemp("lit_alike")
  renderer = Renderer(None, max_depth=4)
  out = {}
  for light, names in (("overcast", list(LIT_ALIKE)), ("studio", ["matte", "gold_rough", "plastic_glossy"])):
    cfg = SceneConfig(num_train=6, num_test=0, resolution=32, spp=32, extra_sets=(), env_height=32,
                      single_light=True, lights=(light,))
    for name in names:
      folder = root / f"{light}_{name}"
      write_scene(cfg, folder, seed=3, renderer=renderer, asset=assets.sphere_asset(LIT_ALIKE[name]))
      out[(light, name)] = _without_materials(folder, root)
  return out


def test_one_lighting_no_metal_mirror_or_gloss_is_measured_diffuse(lit_alike_scenes, caplog):
  import logging
  cfg = NerfCastConfig(cast_reflections=True)
  decided = {}
  for (light, name), folder in lit_alike_scenes.items():
    data = data_lib.SceneData(folder, load_test=False)
    assert data.scene.lit_alike() and data.scene.material_class == "unknown"
    verdict, why = skips.diffuse_verdict(data, skips.SkipConfig())
    decided[(light, name)] = verdict
    with caplog.at_level(logging.INFO, logger="nerfcast.skips"):
      caplog.clear()
      out, messages = skips.apply_skips(cfg, data)
    if name != "matte":
      assert verdict != "diffuse", (light, name, why)
      assert out.cast_reflections is True and "cone casting kept" in caplog.text, (light, name)
    elif verdict == "diffuse":  # a skip is logged with its evidence, as every skip is
      assert out.cast_reflections is False
      assert any("cast_reflections" in m and "between views" in m for m in messages), messages
      assert "skip: cast_reflections" in caplog.text
  # The flat-lit matte sphere is the clear case: the rule does call it diffuse.
  assert decided[("overcast", "matte")] == "diffuse", decided
  # Under flat light the highlights alone cannot tell: the mirror and the rough gold read
  # below the peak ratio a diffuse object may have; the views keep their cones.
  for name in ("mirror", "gold_rough"):
    data = data_lib.SceneData(lit_alike_scenes[("overcast", name)], load_test=False)
    images, masks, _ = skips._linear_train_images(data)  # noqa: SLF001
    largest = max(skips.peak_ratio(images[k:k + 1], masks[k:k + 1]) for k in range(len(images)))
    assert largest < skips.SkipConfig().diffuse_peak_ratio, (name, largest)


def test_one_lighting_display_images_keep_metal_cones(lit_alike_scenes, tmp_path):
  """The same flat-lit scenes as 8-bit display images only (an imported capture)."""
  for name in ("gold_rough", "mirror", "al_smooth"):
    copy = tmp_path / name
    shutil.copytree(lit_alike_scenes[("overcast", name)], copy)
    scene = load_scene(copy)
    for f in scene.frames:
      f.aovs.pop("linear", None)
    save_scene(scene)
    verdict, why = _verdict(copy)
    assert verdict != "diffuse" and "(HDR)" not in why, (name, why)


def test_views_lit_differently_or_too_few_points_are_unsure(lit_alike_scenes, tmp_path):
  """The ratio alone never decides: without comparable views the verdict is unsure."""
  folder = lit_alike_scenes[("overcast", "matte")]
  data = data_lib.SceneData(folder, load_test=False)
  images, masks, hdr = skips._linear_train_images(data)  # noqa: SLF001
  verdict, why = skips.measure_diffuse(images, masks, hdr, skips.SkipConfig(), data=data, lit_alike=False)
  assert verdict == "unsure" and "lit differently" in why
  verdict, why = skips.measure_diffuse(images, masks, hdr, skips.SkipConfig(min_view_points=10 ** 9),
                                       data=data, lit_alike=True)
  assert verdict == "unsure" and "surface points" in why
  plain = data_lib.SceneData(folder, data_lib.DataConfig(hull_resolution=0), load_test=False)
  assert skips.measure_diffuse(images, masks, hdr, skips.SkipConfig(), data=plain, lit_alike=True)[0] == "unsure"
