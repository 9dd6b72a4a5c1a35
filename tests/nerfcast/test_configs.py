"""Every shipped nerfcast gin config (base x variant) parses and builds its model; the paper
config is the paper's model, not the tiny CPU default."""
from pathlib import Path

import gin
import jax
import numpy as np
import pytest
from flax import nnx

from nerfcast import model as model_lib
from nerfcast import train as train_lib

GIN = Path(__file__).resolve().parents[2] / "gin_configs" / "nerfcast"
BASES = ("cpu_small.gin", "paper.gin")
VARIANTS = {"full.gin": dict(appearance="shading_embedding", reflections=True, cast_reflections=True),
            "no_reflections.gin": dict(reflections=False, cast_reflections=False),
            "appearance_embedding.gin": dict(appearance="appearance_embedding"),
            "no_embedding.gin": dict(appearance="none")}


def _configs(*files):
  try:
    train_lib.parse_gin([str(GIN / f) for f in files], [])
    return train_lib.configs_from_gin()
  finally:
    gin.clear_config()


def _abstract_model(config, num_images=64):
  return nnx.eval_shape(lambda: model_lib.NerfCastModel(config, num_images, 0, rngs=nnx.Rngs(0)))


@pytest.mark.parametrize("base", BASES)
@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_every_config_pair_parses_and_builds(base, variant):
  config = _configs(base, variant)["model"]
  for name, value in VARIANTS[variant].items():
    assert getattr(config, name) == value, (base, variant, name)
  model = _abstract_model(config)
  # A separate reflection decoder exists only where cones are cast and not read by the view MLP.
  assert hasattr(model, "reflection_mlp") == (config.casts_cones and not config.cone_features_in_view_mlp)
  assert hasattr(model, "reflection_mlp") == config.reflection_decoder
  # The normal field only where d' reads it (cpu_small's reflecting variants).
  reflects_on_cpu_small = base == "cpu_small.gin" and config.reflections
  assert hasattr(model, "normal_grid") == config.uses_normal_field == reflects_on_cpu_small


def test_paper_config_is_the_paper_model():
  configs = _configs("paper.gin", "full.gin")
  c = configs["model"]
  assert configs["train"].batch_size % 8 == 0 and configs["train"].max_steps >= 10000
  model = _abstract_model(c)
  # The seed paper's shading MLP: 3 hidden layers x 128 on [f(x), v_i], then the 3-vector.
  mlp = nnx.to_pure_dict(nnx.state(model.shading_mlp))
  widths = [mlp["hidden"][i]["kernel"].shape for i in range(len(mlp["hidden"]))]
  assert widths == [(c.bottleneck_width + c.shading_embedding_dim, 128), (128, 128), (128, 128)]
  assert mlp["out"]["kernel"].shape == (128, 3)
  # Zip-NeRF-scale final grid (an independent count: levels x 2^21 entries x features).
  table = nnx.to_pure_dict(nnx.state(model.field))["grid"]["tables"]
  assert table.shape == (c.grid_levels, 2 ** 21, c.grid_features)
  assert c.num_cone_rays == 5 and c.num_samples == (64, 64, 32)
  n_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
  cpu = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(
      nnx.state(_abstract_model(_configs("cpu_small.gin", "full.gin")["model"]), nnx.Param)))
  assert n_params > 100 * cpu
