"""Sizing on the tiny config: abstract build, lowered + compiled sharded step,
XLA cost and memory analyses that track the model and the mesh."""
import math

import jax
import pytest
from flax import nnx

from relight import sizing, unet


def brute_force_param_count(config):
  # Instantiate for real (tiny) and count array elements: no eval_shape involved.
  model = unet.MultiviewUNet(config, rngs=nnx.Rngs(0))
  return sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


@pytest.mark.slow  # one compile of the tiny UNet train step on 8 devices (~1-2 min CPU)
def test_tiny_sizing_report_on_8_devices():
  report = sizing.size_step(config="tiny", frames=2, image_size=32)
  assert report["devices"] == 8 and report["mesh"] == {"data": 8, "fsdp": 1}
  assert report["unet_params"] == brute_force_param_count(unet.UNetConfig())
  m = report["per_device_memory"]
  # Replicated data parallelism: every device holds params + EMA + Adam mu, nu.
  assert m["argument_size_in_bytes"] >= 16 * report["unet_params"]
  assert m["alias_size_in_bytes"] >= 16 * report["unet_params"] * 0.99  # the state is donated
  assert m["temp_size_in_bytes"] > 0
  assert math.isfinite(report["flops_per_step"]) and report["flops_per_step"] > 0
  # FLOPs of a step grow with the views per scene (lowered module, no compile).
  more = sizing.size_step(config="tiny", frames=8, image_size=32, compile=False)
  ratio = more["flops_per_step_unpartitioned"] / report["flops_per_step_unpartitioned"]
  assert 3.0 < ratio < 5.0, ratio
  assert "FLOPs/step" in sizing.summary(report)


def test_remat_option_recomputes_the_forward_pass():
  # With remat the lowered step recomputes each block's forward pass in the backward
  # pass: more FLOPs (between 1x and 2x of a forward pass more), same parameters.
  plain = sizing.size_step(config="tiny", frames=2, image_size=32, compile=False)
  remat = sizing.size_step(config="tiny", frames=2, image_size=32, compile=False, remat=True)
  assert remat["unet_config"]["remat"] and not plain["unet_config"]["remat"]
  assert remat["unet_params"] == plain["unet_params"]
  ratio = remat["flops_per_step_unpartitioned"] / plain["flops_per_step_unpartitioned"]
  # fwd + bwd ~ 3 forwards; recomputing the forward adds up to one more: ratio in (1, 4/3].
  assert 1.05 < ratio < 1.4, ratio
  assert "remat" in sizing.summary(remat)


@pytest.mark.slow  # traces the paper UNet and its optimizer state abstractly (~10 s CPU)
def test_paper_sizing_reads_the_paper_gin():
  """`config="paper"` is gin_configs/relight/paper.gin: SD1.5's UNet (its parameter count, an
  outside number), 64 views of 512 px as 64 x 64 latents, bf16; remat is the flag's, not the file's."""
  from test_unet import OUR_DELTA, SD15_UNET_PARAMS  # noqa: PLC0415
  _, _, facts, _ = sizing.unet_train_step(config="paper")
  assert facts["unet_params"] == SD15_UNET_PARAMS + OUR_DELTA
  assert (facts["image_size"], facts["frames"], facts["latent_hw"]) == (512, 64, [64, 64])
  assert facts["compute_dtype"] == "bfloat16" and facts["unet_config"]["remat"] is False
  assert facts["state_bytes_total"] == 16 * facts["unet_params"]
  _, _, remat, _ = sizing.unet_train_step(config="paper", frames=8, remat=True)
  assert remat["unet_config"]["remat"] is True and remat["frames"] == 8


def test_the_size_cli_replaces_only_a_sizing_report(tmp_path):
  """`relight.cli size --out F` may replace F when it is a report (sizing.is_report), not other JSON."""
  import json  # noqa: PLC0415
  report = tmp_path / "sizing.json"
  report.write_text(json.dumps(sizing.size_step(config="tiny", frames=2, image_size=32, compile=False)))
  notes = tmp_path / "notes.json"
  notes.write_text(json.dumps({"config": "mine", "todo": "size the pod"}))
  broken = tmp_path / "broken.json"
  broken.write_text(report.read_text()[:50])
  assert sizing.is_report(report)
  assert not any(sizing.is_report(p) for p in (notes, broken, tmp_path / "absent.json", tmp_path))
