"""Sizing on the tiny config: abstract build, lowered + compiled sharded step,
XLA cost and memory analyses that track the model and the mesh; TPU targets
compiled by the TPU compiler (libtpu) for abstract slices."""
import json
import math

import jax
import pytest
from flax import nnx

from eval import compile_level
from relight import cli, sizing, train, unet
from required_deps import require


def brute_force_param_count(config):
  # Instantiate for real (tiny) and count array elements: no eval_shape involved.
  model = unet.MultiviewUNet(config, rngs=nnx.Rngs(0))
  return sum(x.size for x in jax.tree.leaves(nnx.state(model, nnx.Param)))


# relight_tiny's one-level UNet (a fast compile), 64 wide so that its 3x3 kernels (36,864
# weights) are over MIN_FSDP_SIZE and FSDP splits them; attention left to the target.
TPU_UNET = {"channels": [64], "attention_levels": [True], "head_dim": 16, "norm_groups": 8, "context_dim": 16}


@pytest.mark.slow  # one compile of a one-level UNet's train step on 8 CPU devices
def test_tiny_sizing_report_on_8_devices():
  report = sizing.size_step(config="tiny", frames=2, image_size=32, unet_fields=TPU_UNET)
  assert report["devices"] == 8 and report["mesh"] == {"data": 8, "fsdp": 1}
  assert report["unet_params"] == brute_force_param_count(sizing.unet_config("tiny", fields=TPU_UNET))
  m = report["per_device_memory"]
  # Replicated data parallelism: every device holds params + EMA + Adam mu, nu.
  assert m["argument_size_in_bytes"] >= 16 * report["unet_params"]
  assert m["alias_size_in_bytes"] >= 16 * report["unet_params"] * 0.99  # the state is donated
  assert m["temp_size_in_bytes"] > 0
  assert math.isfinite(report["flops_per_step"]) and report["flops_per_step"] > 0
  # FLOPs of a step grow with the views per scene (lowered module, no compile).
  more = sizing.size_step(config="tiny", frames=8, image_size=32, compile=False, unet_fields=TPU_UNET)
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


@pytest.mark.parametrize("name, topology, accelerator, chips, hosts", [
    ("v5p:4x4x4", "v5p:4x4x4", "v5p-128", 64, 16),
    ("v5p-64", "v5p:2x4x4", "v5p-64", 32, 8),       # gcloud counts v5p TensorCores: 2 per chip
    ("v5litepod-64", "v5e:8x8", "v5litepod-64", 64, 16),
    ("V6E:8x8", "v6e:8x8", "v6e-64", 64, 16),
    ("v5e:2x2", "v5e:2x2", "v5litepod-4", 4, 1),
])
def test_target_names(name, topology, accelerator, chips, hosts):
  t = sizing.parse_target(name)
  assert (t.topology, t.accelerator_type, t.chips, t.hosts) == (topology, accelerator, chips, hosts)
  assert sizing.parse_target(t.accelerator_type) == t  # the two names are one slice


@pytest.mark.parametrize("name", ["v7x:2x2", "v5p:4x4", "v5p-3", "gpu", "v6e-12"])
def test_bad_target_is_refused_with_the_names_that_work(name):
  with pytest.raises(ValueError, match="unknown TPU target.*v5p:4x4x4"):
    sizing.parse_target(name)




@pytest.mark.slow  # one TPU compile of a one-level UNet's train step (~30 s of CPU)
@pytest.mark.tpu_compiler
def test_tiny_step_compiled_by_the_tpu_compiler_with_fsdp_and_views(tmp_path, capsys):
  require("libtpu", "TPU-compiler sizing needs the tpu extra (pip install -r requirements/tpu.txt)")
  # 64 px, 4 frames split over 2 chips ('views'): 128 query tokens per chip at the top level,
  # the splash kernel's minimum.
  out = tmp_path / "tpu.json"
  code = cli.main(["size", "--config", "tiny", "--target", "v5p:2x2x1", "--fsdp", "2", "--views", "2",
                   "--frames", "4",
                   "--image-size", "64", "--unet-fields", json.dumps(TPU_UNET), "--out", str(out)])
  printed = capsys.readouterr()
  assert code == 0, printed.err[-3000:]
  # Strict JSON: a figure the cost model leaves out is null, never a bare NaN.
  report = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"{c} in {out.name}"))
  unpartitioned = report["flops_per_step_unpartitioned"]
  assert unpartitioned is None or unpartitioned > 0
  assert report["target"] == "v5p:2x2x1" and report["accelerator_type"] == "v5p-8"
  assert report["platform"] == "tpu" and report["device_kind"] == "TPU v5"
  assert report["devices"] == 4 and report["mesh"] == {"data": 1, "fsdp": 2, "views": 2}
  assert report["global_batch_scenes"] == 2 and report["scenes_per_device"] == 0.5
  assert report["unet_params"] == brute_force_param_count(sizing.unet_config("tiny", fields=TPU_UNET))
  # The kernels follow the target, not this CPU host: splash attention is in the program.
  assert report["attention_impl"] == "splash" and report["mosaic_kernels"] >= 1
  assert report["fits"] and report["compile_seconds"] > 0
  # The compiler's cost model may give -1 (reported as None), as it does with the 'views' collectives.
  assert report["est_step_seconds"] is None or report["est_step_seconds"] > 0
  # The floor: FLOPs at v5p's bf16 peak or bytes at its HBM bandwidth, whichever is slower.
  assert report["roofline_step_seconds"] == max(report["flops_per_device"] / 459e12,
                                                report["bytes_accessed_per_device"] / 2765e9)
  assert report["flops_per_device"] > 0
  m = report["per_device_memory"]
  assert m["temp_size_in_bytes"] > 0 and m["peak_estimate_bytes"] >= m["argument_size_in_bytes"]
  assert "TPU v5" in printed.out and "attention splash" in printed.out
  # FSDP over 2 chips. The reference: the TPU compiler's bytes per chip of the train state
  # alone (an identity program on it, laid out split and replicated), since TPU tiling pads
  # small arrays (16 bytes x parameters is far off) and leaves under MIN_FSDP_SIZE stay whole.
  devices = sizing.target_devices(sizing.parse_target("v5p:2x2x1"))

  def state_bytes(fsdp):
    _, args, _, (_, state_sh) = sizing.unet_train_step(config="tiny", fsdp=fsdp, frames=2, image_size=64,
                                                        devices=devices, unet_fields=TPU_UNET)
    identity = jax.jit(lambda s: s, in_shardings=(state_sh,), out_shardings=state_sh, donate_argnums=(0,))
    return identity.trace(args[0]).lower().compile().memory_analysis().argument_size_in_bytes

  split, whole = state_bytes(2), state_bytes(1)
  assert abs(m["alias_size_in_bytes"] - split) <= 0.01 * split, (m, split)  # the donated state, split
  assert whole / 2 <= split < 0.85 * whole, (split, whole)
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
  # The flag, not the file, decides remat; the config says so without a second build of the
  # paper UNet (~10 s of tracing). Overriding the frames: test_tiny_sizing_report_on_8_devices.
  assert sizing.unet_config("paper", remat=True).remat is True


def test_cpu64_sizing_reads_the_shipped_models_gin():
  """`config="cpu64"` is the shipped CPU model as trained (relight/checkpoints/cpu64/command.txt:
  64 px images, a downsampling-4 VAE, 16 x 16 x 16 latents, N = 8 in its last stage, f32)."""
  _, _, facts, _ = sizing.unet_train_step(config="cpu64", per_device_batch=4)
  assert (facts["image_size"], facts["frames"], facts["latent_hw"]) == (64, 8, [16, 16])
  assert facts["compute_dtype"] == "float32" and facts["global_batch_scenes"] == 4 * facts["devices"]
  assert tuple(facts["unet_config"]["channels"]) == (64, 128, 128)


def _step_flops(**kw) -> float:
  step, args, _, _ = sizing.unet_train_step(devices=jax.devices()[:1], **kw)  # batch = the run's
  return compile_level.lowered_flops(step.lower(*args))


def test_only_small_stages_compile_their_step_at_O0():
  """train.SMALL_STAGE_FLOPS on XLA's cost of real steps: every cpu64 denoiser stage
  (cpu64.gin; priced at its cheapest step, N = 2 at batch 4, times its shortest stage) keeps
  the default level, and the tests' tiny stages (relight_tiny.TINY_RUN; priced by the UNet
  step on their latents) compile at -O0."""
  from relight_tiny import TINY_RUN, TINY_UNET_ARGS, TINY_VAE  # noqa: PLC0415
  def level(platform, flops, steps):  # what train.compile_step compiles with
    return compile_level.small_run_options(platform, flops, steps, train.SMALL_STAGE_FLOPS)

  cpu64 = sizing._configs("cpu64")
  cheapest = _step_flops(config="cpu64", frames=min(s.frames for s in cpu64["stages"]), per_device_batch=4)
  assert cheapest > 1e9  # a cost, not a placeholder
  assert level("cpu", cheapest, min(s.steps for s in cpu64["stages"])) is None
  # The step's cost is the UNet's on the tiny run's latents (16 px through TINY_VAE: 8 x 8);
  # "tiny" sizes its latents with the default VAE's factor, so ask for the image that gives 8 x 8.
  latent = TINY_RUN["image_size"] // TINY_VAE.downsampling
  image_size = latent * sizing._configs("tiny")["vae"].downsampling
  largest = max(TINY_RUN["stages"], key=lambda s: (s["frames"], s["steps"]))
  assert all(s["steps"] <= largest["steps"] for s in TINY_RUN["stages"])  # so the others cost less
  flops = _step_flops(config="tiny", frames=largest["frames"], image_size=image_size,
                      per_device_batch=TINY_RUN["batch_size"], unet_fields=TINY_UNET_ARGS)
  assert level("cpu", flops, largest["steps"]) == {"xla_backend_optimization_level": 0}
  assert level("tpu", 1.0, 1) is None  # only XLA:CPU trades code for compile time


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
