"""Properties of the multiview UNet and of its camera inputs.

One tiny UNet and one compiled forward (B=2, N=4, 8x8 latents, attention in
blocks of 64 tokens) are shared by all UNet tests, once without and once with
UNetConfig.reference_embedding.
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx
from scipy.spatial.transform import Rotation

import camera_reference
from relight import raymap
from relight.unet import MultiviewUNet, UNetConfig, host_init

B, N, H, W, C = 2, 4, 8, 8, 8


# reference_embedding: the reference's pooled latents also reach every view's time embedding;
# every property below (guidance's masking above all) must hold with it too.
@pytest.fixture(scope="module", params=[False, True], ids=["attention-only", "reference-embedding"])
def model(request):
  cfg = UNetConfig(channels=(32, 64), attention_levels=(True, True), num_res_blocks=1,
                   attention_block=64, reference_embedding=request.param)
  unet = host_init(lambda: MultiviewUNet(cfg, rngs=nnx.Rngs(0)), seed=0)
  forward = nnx.jit(lambda m, z, c, r, ref, t, drop: m(z, c, r, ref, t, drop_reference=drop))
  rng = np.random.default_rng(0)
  normal = lambda *s: jnp.asarray(rng.normal(size=s), jnp.float32)
  ref = jnp.zeros((B, N, H, W, 1)).at[:, 0].set(1.0)
  inputs = dict(z=normal(B, N, H, W, C), c=normal(B, N, H, W, C), r=normal(B, N, H, W, 6),
                ref=ref, t=jnp.array([0.3, 0.8]))
  run = lambda drop=(False, False), **kw: np.asarray(
      forward(unet, **{**inputs, **kw}, drop=jnp.array(drop)))
  return unet, run, inputs, normal


def test_permutation_equivariance_over_nonreference_views(model):
  _, run, x, _ = model
  perm = np.array([0, 3, 1, 2])  # reference stays first
  base = run()
  permuted = run(z=x["z"][:, perm], c=x["c"][:, perm], r=x["r"][:, perm], ref=x["ref"][:, perm])
  np.testing.assert_allclose(permuted, base[:, perm], atol=2e-5, rtol=1e-4)
  assert np.abs(base[:, 1] - base[:, 2]).max() > 1e-2  # views differ: the test can fail


def test_3d_attention_mixes_views(model):
  _, run, x, normal = model
  base = run()
  changed = run(c=x["c"].at[:, 2].set(normal(B, H, W, C)))  # only view 2's clean latent
  for view in (0, 1, 3):
    assert np.abs(changed[:, view] - base[:, view]).max() > 1e-3, view


def test_drop_reference_removes_reference_information(model):
  _, run, x, normal = model
  drop = (True, False)  # scene 0 masks its reference, scene 1 does not
  base = run(drop=drop)
  other_ref = dict(z=x["z"].at[:, 0].set(normal(B, H, W, C)),
                   c=x["c"].at[:, 0].set(normal(B, H, W, C)),
                   r=x["r"].at[:, 0].set(normal(B, H, W, 6)))
  changed = run(drop=drop, **other_ref)
  np.testing.assert_allclose(changed[0, 1:], base[0, 1:], atol=1e-5, rtol=0)
  assert np.abs(changed[1, 1:] - base[1, 1:]).max() > 1e-3  # unmasked scene does see it
  # Dropping changes the prediction (the reference really was used), and a
  # non-dropped scene computes the same as without any drop argument.
  assert np.abs(base[0, 1:] - run()[0, 1:]).max() > 1e-3
  np.testing.assert_allclose(base[1], run()[1], atol=2e-5)


def test_parameters_do_not_depend_on_num_views(model):
  unet, _, _, _ = model
  tree_before = jax.tree.map(lambda a: (a.shape, a.dtype), nnx.state(unet, nnx.Param))
  for n in (1, 3, 8):
    shape = (1, n, H, W)
    out = jax.eval_shape(
        lambda m, *a: m(*a, drop_reference=jnp.array([True])), unet,
        jax.ShapeDtypeStruct(shape + (C,), jnp.float32),
        jax.ShapeDtypeStruct(shape + (C,), jnp.float32),
        jax.ShapeDtypeStruct(shape + (6,), jnp.float32),
        jax.ShapeDtypeStruct(shape + (1,), jnp.float32), jax.ShapeDtypeStruct((1,), jnp.float32))
    assert out.shape == shape + (C,)
  tree_after = jax.tree.map(lambda a: (a.shape, a.dtype), nnx.state(unet, nnx.Param))
  assert tree_after == tree_before


def test_bad_latent_size_is_rejected(model):
  unet, _, x, _ = model
  with pytest.raises(ValueError, match="not divisible"):
    unet(x["z"][:, :, :7], x["c"][:, :, :7], x["r"][:, :, :7], x["ref"][:, :, :7], x["t"])


# ---------------------------------------------------------------- raymaps


def _cameras(rng, n):
  c2w = np.tile(np.eye(4), (n, 1, 1))
  c2w[:, :3, :3] = Rotation.random(n, random_state=1).as_matrix()
  c2w[:, :3, 3] = rng.normal(size=(n, 3)) * 2
  k = np.array([[[60.0, 0, 33.0], [0, 55.0, 30.0], [0, 0, 1]]] * n)
  return c2w, k


def test_raymap_rays_pass_through_projected_points():
  """A point seen at a latent-pixel centre lies on that pixel's ray (independent projection)."""
  rng = np.random.default_rng(0)
  c2w, k = _cameras(rng, 3)
  maps = np.asarray(raymap.raymaps(jnp.asarray(c2w), jnp.asarray(k), (8, 8), (64, 64),
                                   ref_index=1))
  rel = np.linalg.inv(c2w[1]) @ c2w  # poses in the reference frame
  i, j, depth = 5, 2, 3.7
  u, v = (j + 0.5) * 8, (i + 0.5) * 8
  for view in range(3):
    # OpenGL camera: x right, y up, -z forward; image v grows downwards.
    p_cam = np.array([(u - k[view, 0, 2]) / k[view, 0, 0] * depth,
                      -(v - k[view, 1, 2]) / k[view, 1, 1] * depth, -depth, 1.0])
    p_ref = rel[view] @ p_cam
    o, d = maps[view, i, j, :3], maps[view, i, j, 3:]
    np.testing.assert_allclose(np.linalg.norm(d), 1.0, atol=1e-5)
    np.testing.assert_allclose(o, rel[view, :3, 3], atol=1e-5)
    dist = np.linalg.norm(np.cross(p_ref[:3] - o, d))
    assert dist < 1e-4 and np.dot(p_ref[:3] - o, d) > 0


def test_camera_rays_project_back_onto_latent_pixel_centres():
  """Brute force, latent pixel by latent pixel: each ray projects (inverted pose, then K of
  the full image) onto the centre of the image area its latent pixel covers."""
  c2w, k = camera_reference.random_cameras(np.random.default_rng(3), 2, 48, 64)
  o, d = raymap.camera_rays(jnp.asarray(c2w, jnp.float32), jnp.asarray(k, jnp.float32), (6, 8), (48, 64))
  camera_reference.check_rays(np.asarray(o), np.asarray(d), c2w, k,
                              camera_reference.pixel_centres(6, 8, image_hw=(48, 64)), atol_px=2e-3)


def test_raymap_reference_camera_is_canonical_and_invariant_to_world_frame():
  rng = np.random.default_rng(1)
  c2w, k = _cameras(rng, 4)
  k[:, 0, 2], k[:, 1, 2] = 32.0, 32.0  # principal point at the centre
  maps = np.asarray(raymap.raymaps(jnp.asarray(c2w), jnp.asarray(k), (4, 4), (64, 64)))
  np.testing.assert_allclose(maps[0, ..., :3], 0.0, atol=1e-5)  # reference at the origin
  centre = maps[0, 1:3, 1:3, 3:].mean(axis=(0, 1))
  np.testing.assert_allclose(centre / np.linalg.norm(centre), [0, 0, -1], atol=1e-6)
  assert maps[0, 0, 0, 4] > 0 and maps[0, 0, 0, 3] < 0  # top-left ray: up and left
  world = np.eye(4)
  world[:3, :3] = Rotation.from_rotvec([0.3, -1.0, 0.5]).as_matrix()
  world[:3, 3] = [5.0, -2.0, 1.0]
  moved = np.asarray(raymap.raymaps(jnp.asarray(world @ c2w), jnp.asarray(k), (4, 4), (64, 64)))
  np.testing.assert_allclose(moved, maps, atol=1e-4)


def test_reference_map_and_pose_tokens():
  ref = np.asarray(raymap.reference_map(3, (4, 4), ref_index=2))
  assert ref.shape == (3, 4, 4, 1) and ref[2].min() == 1 and ref[:2].max() == 0
  grid = np.arange(2 * 8 * 8 * 6, dtype=np.float32).reshape(2, 8, 8, 6)
  tokens = np.asarray(raymap.pose_tokens(jnp.asarray(grid), grid=4))
  assert tokens.shape == (2, 16, 6)
  np.testing.assert_allclose(tokens[1, 4 + 3], grid[1, 2:4, 6:8].mean(axis=(0, 1)))
  with pytest.raises(ValueError, match="divisible"):
    raymap.pose_tokens(jnp.asarray(grid[:, :6]), grid=4)


def test_reference_views_inverts_the_reference_map():
  # A batch of scenes, each with its reference elsewhere: the views read back are the indices given.
  refs = [0, 2, 1, 3]
  maps = jnp.stack([raymap.reference_map(4, (2, 3), ref_index=k) for k in refs])
  np.testing.assert_array_equal(np.asarray(raymap.reference_views(maps)), np.eye(4, dtype=bool)[refs])
