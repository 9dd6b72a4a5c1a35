"""NeRF-Casting with per-image shading embeddings, and its baselines.

Pipeline of one batch of rays (see docs/nerfcast_model.md for the figure):
1. Proposal sampling (Zip-NeRF): every level resamples intervals in the
   normalised spacing s in [0, 1] from the previous level's weights
   (level 0 from one uniform interval); `num_samples` lists the proposal
   levels then the final one. Rays are clipped to the object box when
   `bounded_box` (masks exist, background known); otherwise the scene is
   contracted and spacing is Zip-NeRF's inverse spacing.
2. Final field per sample: density, geometry bottleneck b, density normals
   -normalize(grad raw density) (gradient of the pre-activation density: same
   direction, no overflow at huge densities), diffuse colour, tint, roughness,
   predicted normals:
     appearance="shading_embedding": n_i(x) = normalize(MLP([b(x), v_i])),
       `shading_mlp_depth` x `shading_mlp_width` (paper: 3 x 128);
     otherwise Ref-NeRF's image-independent normalize(Linear(b)).
   Both read b through a stop-gradient (`normal_head_geometry_grad`): the
   steep gradient of enc(d') w.r.t. the normals must not reach the geometry.
   With `hull_normal_prior` the head's output is a residual on the ray's hull
   normal: n = normalize(n_hull + normal_residual_scale * head(...)).
3. Everything is volume-rendered per ray. At the expected termination point
   x = o + depth d with rendered predicted normal n: d' = d - 2 (n.d) n.
   With `normal_field` (a model that reflects) n first gains a residual from a
   small hash grid + MLP of its own read at x: n = normalize(n + s acc r(x)).
4. Cone casting (reflections and cast_reflections): K = `num_cone_rays`
   secondary rays, the centre d' plus K-1 on a circle of tangent-plane radius
   r = min(pixel radius + roughness, max_lobe_radius) (~1/kappa), rotated by a
   random angle in training and fixed at test. Each secondary ray is a cone of
   radius r per unit distance, so the grid features along it are blurred by
   Zip-NeRF's erf down-weighting of its footprint.
   Cone origin (`cone_origin`, the paper only says it is moved along d'):
     "footprint": the apex is moved back along -d' by footprint / r, where
       footprint = pixel radius * depth, so the secondary cone has the primary
       pixel's footprint at x (its first sample starts `secondary_near` past x);
     "surface": the apex is x itself.
   Secondary samples: `num_secondary_samples` stratified in the same spacing
   as primary rays, from secondary_near to secondary_far (box: to the box
   exit); density and bottleneck come from the final field (density and the
   origin x stop-gradient unless `secondary_geometry_grad`; the bottlenecks
   stop-gradient unless `secondary_feature_grad`, which then spares the
   backward pass through the grid at every secondary sample); the rendered
   bottlenecks and accumulations are averaged over K and decoded, with the
   encoding of d' and the roughness, into the reflected colour.
5. Colour: specular = beta * reflected + (1 - beta) * view-dependent MLP
   ([b, enc(d'), n.d, roughness], plus enc(d) with `view_mlp_view_direction`),
   beta a rendered learned blend (paper silent; starts at sigmoid(`blend_bias`)
   so the view branch leads early). With `cone_features_in_view_mlp` there is
   no reflection decoder and no blend: the cone's features and accumulation are
   more inputs of the view MLP, specular = view MLP([..., f_ref, acc_ref]);
   rgb = clip(diffuse + tint * specular + (1 - acc) * background).
   reflections=False: the view-dependent MLP on the view direction d only and
   no cone casting (the "no reflections" baseline); cast_reflections=False (a
   diffuse scene): the view MLP on d', no secondary rays.
   appearance="appearance_embedding" (NeRF-W baseline): a per-image code a_i
   is fed to the colour heads (diffuse, view MLP, reflection decoder), never
   to density; predicted normals are Ref-NeRF's. "none": no per-image input.
Novel views (image_ids -1 or absent) use `reference_image`'s embedding.
Out-of-range image ids are clipped (they cannot be checked under jit).
"""
import dataclasses
import logging

import gin
import jax
import jax.numpy as jnp
from flax import nnx

from nerfcast import coord
from nerfcast import field as field_lib
from nerfcast import grid as grid_lib
from nerfcast import math as nmath
from nerfcast import ref_utils
from nerfcast import render
from nerfcast import stepfun

logger = logging.getLogger(__name__)

APPEARANCE_MODES = ('shading_embedding', 'appearance_embedding', 'none')


@gin.configurable
@dataclasses.dataclass(frozen=True)
class NerfCastConfig:
  """All model and loss knobs. Defaults are a tiny CPU model."""
  # Sampling: proposal levels then the final one.
  num_samples: tuple = (32, 32, 16)
  ray_spacing: str = 'auto'  # 'auto': linear in the box, inverse under contraction.
  resample_padding: float = 0.01
  single_jitter: bool = True
  num_multisamples: int = 6
  multisample_radius_scale: float = 0.7071
  multisample_std_scale: float = 0.5
  # Scene space.
  bounded_box: bool = False
  box_min: tuple = (-1., -1., -1.)
  box_max: tuple = (1., 1., 1.)
  background_rgb: tuple = (0., 0., 0.)
  # Final field grid and MLP.
  grid_levels: int = 6
  grid_features: int = 2
  grid_log2_table: int = 12
  grid_base_resolution: int = 8
  grid_max_resolution: int = 128
  density_width: int = 32
  bottleneck_width: int = 16
  density_activation: str = 'softplus'
  density_bias: float = -1.
  # Proposal grids (one per proposal level).
  prop_grid_levels: int = 4
  prop_grid_features: int = 2
  prop_grid_log2_table: int = 12
  prop_grid_max_resolution: int = 64
  prop_mlp_width: int = 16
  # Appearance heads.
  color_width: int = 32
  color_depth: int = 2
  dir_enc_degree: int = 4
  roughness_bias: float = -1.
  appearance: str = 'shading_embedding'
  per_image_embeddings: bool = True
  shading_embedding_dim: int = 8
  shading_mlp_width: int = 32  # paper: 128
  shading_mlp_depth: int = 3
  appearance_embedding_dim: int = 8
  # Reflections / cone casting.
  reflections: bool = True
  cast_reflections: bool = True
  num_cone_rays: int = 5
  num_secondary_samples: int = 16
  secondary_num_multisamples: int = 1  # the erf blur already carries the cone footprint
  secondary_near: float = 0.02
  secondary_far: float = 100.
  cone_origin: str = 'footprint'
  max_lobe_radius: float = 1.
  # Secondary rays read the field's density but do not train it (nor move the
  # primary termination point): geometry is learned from the primary rays only,
  # so the reflected branch cannot grow floaters along secondary rays.
  secondary_geometry_grad: bool = False
  # Whether the reflected colour's loss also trains the grid features read along
  # the secondary rays (the paper is silent). Off, the field learns its features
  # from primary rays only and the reflection decoder reads them; the step then
  # skips the grid's backward pass at the K x num_secondary_samples points, most
  # of cone casting's cost on CPU (cpu_small.gin turns it off; see docs/nerfcast.md).
  secondary_feature_grad: bool = True
  # Initial blend beta = sigmoid(blend_bias): the view-dependent branch
  # dominates at first, while the cone features are still garbage.
  blend_bias: float = -2.
  # Predicted / shading normals read the geometry bottleneck b but send it no
  # gradient (they learn through their own heads, the shading codes, the normal
  # tie and d'). With it, the steep gradient of enc(d') w.r.t. the normals
  # flowed through the normal head into b, the final field's MLP and its grid,
  # and wrecked the geometry: shiny_demo 16px, 100 steps, cast_reflections=False:
  # 10.24 dB with it vs 21.06 dB without (no-reflections baseline 15.30 dB).
  normal_head_geometry_grad: bool = False
  # Whether the normal tie's density term (normal_density_weight) trains the
  # geometry. Its gradient is a second derivative of the field (the density
  # normals are a vjp), the most costly backward pass of the step; off, the
  # density normals are targets only (as for the orientation loss on
  # normals_pred) and the step skips it.
  density_normal_grad: bool = True
  # Loss weights (nerfcast.losses).
  charbonnier_eps: float = 1e-3
  rgb_weight: float = 1.
  interlevel_weight: float = 1.
  distortion_weight: float = 0.01
  normal_pred_weight: float = 1e-3
  normal_density_weight: float = 1e-4
  orientation_weight: float = 0.1
  # Predicted / shading normals start from the visual hull (rays['hull_normals'], the smoothed
  # hull of the masks where the ray enters it): n = normalize(n_hull + normal_residual_scale *
  # head output), the head's output a residual that the tie, the orientation loss and d' shape.
  # Learned from scratch in a few hundred steps, the normals collapsed to one direction (the
  # colour loss through d' pulls them there while they are noise) and cone casting lost to
  # no_reflections; from the hull (10 degrees median error on mirror_demo) full leads it on
  # shiny_demo by 3.6 dB at 650 steps and 2.5-3.3 dB at equal time (docs/nerfcast.md, "Normals
  # from the hull"). Scenes without a hull skip it (nerfcast.train). The rays' hull normals are
  # the soft hull's where they cross it (nerfcast.data.DataConfig.soft_hull_normals: 2 degrees
  # median error on mirror_demo, the carved hull's 8).
  hull_normal_prior: bool = False
  normal_residual_scale: float = 0.1
  # The view MLP also reads enc(d), the viewing direction, beside enc(d'): the reflected
  # direction alone loses d except through n.d, and the small MLP cannot recover it from b
  # (mirror_demo, hull normals: 25.6 dB with d, 24.3 dB without, at 650 steps).
  view_mlp_view_direction: bool = False
  # The cone's features and accumulation as more inputs of the view MLP, specular = view MLP([b,
  # enc(d'), n.d, roughness, (enc(d)), f_ref, acc_ref]), instead of a separate reflection decoder
  # (which reads neither b nor d) blended with it. A ray whose cone finds nothing (most of an
  # object's reflections leave it) then gets the view MLP's colour, not a blend with a weaker
  # decoder's (docs/nerfcast.md, "One cone ray, read by the view MLP").
  cone_features_in_view_mlp: bool = False
  # A shading-normal residual with a field of its own: a small hash grid and MLP read once per ray
  # at its expected termination point x, n = normalize(n + normal_field_scale * acc * MLP(grid(x))),
  # for d' and n.d. It starts at zero (zero output layer) and learns from the colour alone, not
  # from the geometry's bottleneck, which the normal head reads as a linear map behind a
  # stop-gradient. A perfect mirror turns d' by twice the normal's error: with the hull's normals
  # (8.5 degrees median on mirror_demo) full ended 25.5 dB, with datagen's exact normals 31.2 dB,
  # with this field 26.8 dB at 650 steps (docs/nerfcast.md, "A normal field"). Only a model that
  # reflects (reflections) builds it. True or False is kept as named; "auto" (cpu_small.gin) leaves
  # the choice to nerfcast.skips, which leaves it out unless the training images are lit alike
  # (images lit differently, or harmonized by relight, disagree, and the field fitted their
  # disagreements); a model built with "auto" unresolved has it.
  normal_field: bool | str = False
  normal_field_scale: float = 0.3
  normal_field_levels: int = 6
  normal_field_max_resolution: int = 128
  normal_field_log2_table: int = 14
  normal_field_width: int = 32
  orientation_target: str = 'normals_pred'
  mask_weight: float = 0.1

  def __post_init__(self):
    if self.appearance not in APPEARANCE_MODES:
      raise ValueError(f'NerfCastConfig.appearance={self.appearance!r}; expected one of {APPEARANCE_MODES}')
    if len(self.num_samples) < 1:
      raise ValueError('NerfCastConfig.num_samples needs at least the final level')
    if self.cone_origin not in ('footprint', 'surface'):
      raise ValueError(f'NerfCastConfig.cone_origin={self.cone_origin!r}; expected "footprint" or "surface"')
    if self.orientation_target not in ('normals_pred', 'normals'):
      raise ValueError(f'NerfCastConfig.orientation_target={self.orientation_target!r}')
    if self.num_cone_rays < 1:
      raise ValueError('NerfCastConfig.num_cone_rays must be >= 1')
    if self.normal_field not in (True, False, 'auto'):
      raise ValueError(f'NerfCastConfig.normal_field={self.normal_field!r}; expected True, False or "auto"')

  @property
  def spacing(self):
    if self.ray_spacing == 'auto':
      return 'linear' if self.bounded_box else 'inverse'
    return self.ray_spacing

  @property
  def casts_cones(self):
    return self.reflections and self.cast_reflections

  @property
  def view_mlp_reads_cones(self):
    """Whether the cone's features and accumulation are inputs of the view MLP."""
    return self.casts_cones and self.cone_features_in_view_mlp

  @property
  def reflection_decoder(self):
    """Whether the cones have their own decoder, blended with the view MLP by beta."""
    return self.casts_cones and not self.cone_features_in_view_mlp

  @property
  def uses_normal_field(self):
    """Whether the shading normals get the normal field's residual (only d' and n.d read them)."""
    return self.reflections and self.normal_field in (True, 'auto')

  @property
  def view_mlp_reads_d(self):
    """Whether the view MLP reads enc(d) beside enc(d') (without reflections it reads d alone)."""
    return self.reflections and self.view_mlp_view_direction


def _dir_enc_dim(deg):
  return 3 + 6 * deg


class NerfCastModel(nnx.Module):
  """Proposal fields + final field + appearance heads (see module docstring)."""

  def __init__(self, config: NerfCastConfig, num_images: int, reference_image: int, *,
               rngs: nnx.Rngs):
    c = config
    if num_images < 1 or not 0 <= reference_image < num_images:
      raise ValueError(f'NerfCastModel: reference_image={reference_image} not in [0, {num_images})')
    self.config = c
    self.num_images = num_images
    self.reference_image = reference_image
    self.space = field_lib.SceneSpace(c.bounded_box, tuple(c.box_min), tuple(c.box_max))
    self._log_choices()
    prop_grid = dict(num_levels=c.prop_grid_levels, features_per_level=c.prop_grid_features,
                     log2_table_size=c.prop_grid_log2_table, base_resolution=c.grid_base_resolution,
                     max_resolution=c.prop_grid_max_resolution)
    self.proposals = nnx.List([field_lib.ProposalField(prop_grid, c.prop_mlp_width, rngs=rngs)
                               for _ in c.num_samples[:-1]])
    final_grid = dict(num_levels=c.grid_levels, features_per_level=c.grid_features,
                      log2_table_size=c.grid_log2_table, base_resolution=c.grid_base_resolution,
                      max_resolution=c.grid_max_resolution)
    self.field = field_lib.FinalField(final_grid, c.density_width, c.bottleneck_width, rngs=rngs)
    b = c.bottleneck_width
    # Per-image codes. Without per-image embeddings one shared vector remains
    # (shading) or none at all (appearance).
    self.use_shading = c.appearance == 'shading_embedding'
    self.use_appearance = c.appearance == 'appearance_embedding' and c.per_image_embeddings
    n_codes = num_images if c.per_image_embeddings else 1
    if self.use_shading:
      self.shading_codes = nnx.Param(
          0.1 * jax.random.normal(rngs.params(), (n_codes, c.shading_embedding_dim), jnp.float32))
      self.shading_mlp = field_lib.MLP(b + c.shading_embedding_dim, c.shading_mlp_width,
                                       c.shading_mlp_depth, 3, rngs=rngs)
    else:
      self.normal_head = field_lib.Dense(b, 3, rngs=rngs)
    app = c.appearance_embedding_dim if self.use_appearance else 0
    self.app_dim = app
    if self.use_appearance:
      self.appearance_codes = nnx.Param(
          0.1 * jax.random.normal(rngs.params(), (num_images, app), jnp.float32))
    self.diffuse_head = field_lib.Dense(b + app, 3, rngs=rngs)
    self.tint_head = field_lib.Dense(b, 3, rngs=rngs)
    self.roughness_head = field_lib.Dense(b, 1, rngs=rngs, bias_init=c.roughness_bias)
    enc = _dir_enc_dim(c.dir_enc_degree)
    view_dirs = 2 * enc if c.view_mlp_reads_d else enc
    cone_in = b + 1 if c.view_mlp_reads_cones else 0
    self.view_mlp = field_lib.MLP(b + view_dirs + 2 + cone_in + app, c.color_width, c.color_depth, 3, rngs=rngs)
    if c.reflection_decoder:
      self.blend_head = field_lib.Dense(b, 1, rngs=rngs, bias_init=c.blend_bias)
      self.reflection_mlp = field_lib.MLP(b + 1 + enc + 1 + app, c.color_width, c.color_depth, 3,
                                          rngs=rngs)
    if c.uses_normal_field:  # built last: every other parameter's init is the same with or without it
      self.normal_grid = grid_lib.HashGrid(
          num_levels=c.normal_field_levels, features_per_level=2, log2_table_size=c.normal_field_log2_table,
          base_resolution=c.grid_base_resolution, max_resolution=c.normal_field_max_resolution, rngs=rngs)
      self.normal_field_mlp = field_lib.MLP(self.normal_grid.num_features, c.normal_field_width, 1, 3,
                                            rngs=rngs)
      # Zero residual at first: the rendered (hull) normals lead until the colour moves it.
      self.normal_field_mlp.out.kernel[...] = jnp.zeros_like(self.normal_field_mlp.out.kernel[...])

  def _log_choices(self):
    c = self.config
    if c.bounded_box:
      logger.info('nerfcast model: bounded object box %s..%s (masks); scene contraction skipped',
                  c.box_min, c.box_max)
    else:
      logger.info('nerfcast model: no masks, scene contraction; bounded box skipped')
    if not c.reflections:
      logger.info('nerfcast model: reflections off: view-dependent MLP only, cone casting skipped')
    elif not c.cast_reflections:
      logger.info('nerfcast model: diffuse scene: secondary cone casting skipped')
    if not c.per_image_embeddings:
      logger.info('nerfcast model: inputs lit alike: per-image embeddings skipped')
    if c.appearance == 'none':
      logger.info('nerfcast model: appearance="none": no per-image embeddings')

  # ---------------------------------------------------------------- helpers
  def _codes(self, table, image_ids):
    ids = image_ids if self.config.per_image_embeddings else jnp.zeros_like(image_ids)
    return jnp.take(table[...], ids, axis=0, mode='clip')

  def _grid_inputs(self, means, stds):
    return self.space.to_grid(means, stds)

  def _final_raw(self, centers, offsets, stds, compute_dtype):
    gx, gs = self._grid_inputs(centers[..., None, :] + offsets, stds)
    return self.field(gx, gs, compute_dtype)

  def _density(self, raw, centers):
    c = self.config
    return field_lib.density_activation(raw, c.density_activation, c.density_bias) * \
        self.space.density_mask(centers)

  def _near_far(self, rays):
    near = rays['near'].astype(jnp.float32)
    far = rays['far'].astype(jnp.float32)
    if self.config.bounded_box:
      t_in, t_out = coord.intersect_box(rays['origins'], rays['directions'],
                                        self.config.box_min, self.config.box_max)
      near = jnp.maximum(near, t_in)
      far = jnp.minimum(far, t_out)
    far = jnp.maximum(far, near)  # rays missing the box: zero-length, empty
    return near, far

  def _draw_noise(self, rng, num_rays):
    """All training noise from ONE uniform draw (each threefry call costs compile time)."""
    c = self.config
    sizes = {}
    for level, n in enumerate(c.num_samples):
      sizes[f'jitter{level}'] = 1 if c.single_jitter else n
      sizes[f'rotation{level}'] = n
    if c.casts_cones:
      sizes['cone_rotation'] = 1
      sizes['cone_jitter'] = c.num_cone_rays * c.num_secondary_samples
    u = jax.random.uniform(rng, (num_rays, sum(sizes.values())), jnp.float32)
    out, start = {}, 0
    for name, size in sizes.items():
      out[name] = u[:, start:start + size]
      start += size
    for name in out:
      if 'rotation' in name:
        out[name] = out[name] * (2. * jnp.pi)
    return out

  # ---------------------------------------------------------------- forward
  def __call__(self, rays, *, rng=None, train=False, compute_dtype=jnp.float32):
    c = self.config
    cd = compute_dtype
    origins = rays['origins'].astype(jnp.float32)
    dirs = rays['directions'].astype(jnp.float32)
    radii = rays['radii'].astype(jnp.float32)
    num_rays = origins.shape[0]
    ids = rays.get('image_ids')
    if ids is None:
      ids = jnp.full((num_rays,), -1, jnp.int32)
    ids = jnp.where(ids < 0, self.reference_image, ids).astype(jnp.int32)
    near, far = self._near_far(rays)
    noise = self._draw_noise(rng, num_rays) if (train and rng is not None) else None

    sdist = jnp.broadcast_to(jnp.array([0., 1.], jnp.float32), (num_rays, 2))
    weights = jnp.ones((num_rays, 1), jnp.float32)
    history = []
    for level, n in enumerate(c.num_samples):
      sdist = jax.lax.stop_gradient(stepfun.sample_intervals(
          None, sdist, weights, n, c.single_jitter, c.resample_padding,
          jitter=None if noise is None else noise[f'jitter{level}']))
      tdist = coord.s_to_t(sdist, near, far, c.spacing)
      means, stds = coord.multisample(origins, dirs, radii, tdist, c.num_multisamples,
                                      c.multisample_radius_scale, c.multisample_std_scale,
                                      None if noise is None else noise[f'rotation{level}'])
      centers = jnp.mean(means, axis=-2)  # [R, N, 3]
      if level < len(c.num_samples) - 1:
        gx, gs = self._grid_inputs(means, stds)
        raw = self.proposals[level](gx, gs, cd)
        weights, _, _ = render.compute_alpha_weights(self._density(raw, centers), tdist, dirs)
        history.append(dict(sdist=sdist, tdist=tdist, weights=weights))
        continue
      offsets = means - centers[..., None, :]
      # Density normals: gradient of the raw density w.r.t. each sample's centre.
      raw_fn = lambda x: self._final_raw(x, offsets, stds, cd)
      (raw, bottleneck), vjp_fn = jax.vjp(raw_fn, centers)
      grad_raw, = vjp_fn((jnp.ones_like(raw), jnp.zeros_like(bottleneck)))
      normals = -nmath.safe_normalize(grad_raw.astype(jnp.float32))
      if not c.density_normal_grad:
        normals = jax.lax.stop_gradient(normals)
      density = self._density(raw, centers)
      weights, _, _ = render.compute_alpha_weights(density, tdist, dirs)
    final = self._shade(rays, ids, origins, dirs, radii, near, far, tdist, weights, bottleneck,
                        normals, noise, cd)
    history.append(dict(sdist=sdist, tdist=tdist, weights=weights, normals=normals,
                        normals_pred=final.pop('normals_pred_samples')))
    final['ray_history'] = history
    final['directions'] = dirs
    return final

  def _shade(self, rays, ids, origins, dirs, radii, near, far, tdist, weights, bottleneck, normals,
             noise, cd):
    c = self.config
    acc = jnp.sum(weights, -1)
    depth = render.expected_depth(weights, tdist)
    app = self._codes(self.appearance_codes, ids) if self.use_appearance else None
    b = bottleneck
    n_samples = b.shape[1]

    def with_app(x, per_sample):
      if app is None:
        return x
      a = app[:, None, :] if per_sample else app
      a = jnp.broadcast_to(a, x.shape[:-1] + (a.shape[-1],)).astype(x.dtype)
      return jnp.concatenate([x, a], -1)

    b_normals = b if c.normal_head_geometry_grad else jax.lax.stop_gradient(b)
    if self.use_shading:
      v = self._codes(self.shading_codes, ids).astype(cd)
      v = jnp.broadcast_to(v[:, None, :], (b.shape[0], n_samples, v.shape[-1]))
      raw_n = self.shading_mlp(jnp.concatenate([b_normals, v], -1), cd).astype(jnp.float32)
    else:
      raw_n = self.normal_head(b_normals, cd).astype(jnp.float32)
    if c.hull_normal_prior:
      if 'hull_normals' not in rays:
        raise ValueError("NerfCastConfig.hull_normal_prior needs rays['hull_normals'] "
                         "(nerfcast.data.SceneData.set_hull_normals(True))")
      raw_n = rays['hull_normals'].astype(jnp.float32)[:, None, :] + c.normal_residual_scale * raw_n
    normals_pred = nmath.safe_normalize(raw_n)
    diffuse = jax.nn.sigmoid(self.diffuse_head(with_app(b, True), cd).astype(jnp.float32))
    tint = jax.nn.sigmoid(self.tint_head(b, cd).astype(jnp.float32))
    roughness = jax.nn.softplus(self.roughness_head(b, cd).astype(jnp.float32))

    r_diffuse = render.expected(weights, diffuse)
    r_tint = render.expected(weights, tint)
    r_b = render.expected(weights, b)
    r_rough = render.expected(weights, roughness) / jnp.maximum(acc, 1e-6)[:, None]
    r_normals = render.expected_normal(weights, normals)
    r_npred = render.expected_normal(weights, normals_pred)

    x_bar = origins + depth[:, None] * dirs  # expected termination point
    footprint = radii * depth[:, None]  # the pixel cone's radius there
    if c.uses_normal_field:
      r_npred = self._normal_field(r_npred, x_bar, footprint, acc, cd)
    # Empty rays have a zero normal: their reflection is the view direction itself.
    refl = nmath.safe_normalize(ref_utils.reflect(dirs, r_npred))
    view_dir = refl if c.reflections else dirs
    n_dot_d = nmath.dot(r_npred, dirs)
    enc = nmath.pos_enc(view_dir, 0, c.dir_enc_degree)
    view_in = jnp.concatenate([r_b, enc, n_dot_d, r_rough], -1)
    if c.view_mlp_reads_d:
      view_in = jnp.concatenate([view_in, nmath.pos_enc(dirs, 0, c.dir_enc_degree)], -1)
    out = {}
    if c.casts_cones:
      lobe = jnp.minimum(radii + r_rough, c.max_lobe_radius)
      if not c.secondary_geometry_grad:
        x_bar = jax.lax.stop_gradient(x_bar)
      f_ref, acc_ref = self._cast_cones(x_bar, refl, lobe, footprint, noise, cd)
      out.update(secondary_acc=acc_ref[:, 0])
      if c.view_mlp_reads_cones:
        view_in = jnp.concatenate([view_in, f_ref.astype(view_in.dtype), acc_ref], -1)
    c_view = jax.nn.sigmoid(self.view_mlp(with_app(view_in, False), cd).astype(jnp.float32))
    if c.reflection_decoder:
      ref_in = jnp.concatenate([f_ref, acc_ref, enc, r_rough], -1)
      c_ref = jax.nn.sigmoid(self.reflection_mlp(with_app(ref_in, False), cd).astype(jnp.float32))
      beta = jax.nn.sigmoid(self.blend_head(r_b, cd).astype(jnp.float32))
      specular = beta * c_ref + (1. - beta) * c_view
      out.update(reflected_rgb=c_ref, blend=beta[:, 0])
    else:
      specular = c_view
    if 'background' in rays:
      bg = rays['background'].astype(jnp.float32)
    else:
      bg = jnp.asarray(c.background_rgb, jnp.float32)
    rgb = render.composite_background(r_diffuse + r_tint * specular, acc, bg)
    out.update(
        rgb=jnp.clip(rgb, 0., 1.), acc=acc, depth=depth, normals=r_normals, normals_pred=r_npred,
        roughness=r_rough[:, 0], diffuse=r_diffuse, tint=r_tint, specular=specular,
        reflected_dirs=refl, normals_pred_samples=normals_pred)
    return out

  def _normal_field(self, normals, x_bar, footprint, acc, cd):
    """Rendered normals [R, 3] plus the normal field's residual at each ray's expected termination
    point x_bar [R, 3] (the pixel's footprint [R, 1] there as the grid's std), scaled by acc so that
    an empty ray keeps its zero normal. -> unit normals [R, 3]."""
    gx, gs = self._grid_inputs(jax.lax.stop_gradient(x_bar)[:, None, :], footprint[:, None, :])
    residual = self.normal_field_mlp(self.normal_grid(gx, gs, cd), cd).astype(jnp.float32)
    scale = self.config.normal_field_scale * jax.lax.stop_gradient(acc)[:, None]
    return nmath.safe_normalize(normals + scale * residual)

  def _cast_cones(self, x_bar, refl, lobe, footprint, noise, cd):
    """Secondary cone from x_bar along refl. -> averaged features [R, B], accumulation [R, 1]."""
    c = self.config
    k = c.num_cone_rays
    offset = None if noise is None else noise['cone_rotation']
    cone_dirs = ref_utils.cone_directions(refl, lobe, k, offset)  # [R, K, 3]
    if c.cone_origin == 'footprint':
      shift = jnp.minimum(footprint / lobe, 1e3)
    else:
      shift = jnp.zeros_like(lobe)
    apex = x_bar - shift * refl  # [R, 3]
    apex_k = jnp.broadcast_to(apex[:, None, :], cone_dirs.shape)
    near = jnp.broadcast_to((shift + c.secondary_near)[:, None, :], cone_dirs.shape[:-1] + (1,))
    if c.bounded_box:
      _, t_out = coord.intersect_box(apex_k.reshape(-1, 3), cone_dirs.reshape(-1, 3),
                                     c.box_min, c.box_max)
      far = t_out.reshape(near.shape)
    else:
      far = near - c.secondary_near + c.secondary_far
    far = jnp.maximum(far, near)
    n = c.num_secondary_samples
    sdist = jnp.broadcast_to(jnp.linspace(0., 1., n + 1), near.shape[:-1] + (n + 1,))
    if noise is not None:
      jitter = (noise['cone_jitter'].reshape(near.shape[:-1] + (n,)) - 0.5) / n
      sdist = jnp.concatenate([sdist[..., :1], jnp.clip(sdist[..., 1:-1] + 0.5 * (
          jitter[..., 1:] + jitter[..., :-1]), 0., 1.), sdist[..., -1:]], -1)
      sdist = jnp.sort(sdist, -1)
    tdist = coord.s_to_t(sdist, near, far, c.spacing)  # [R, K, n+1]
    radii = jnp.broadcast_to(lobe[:, None, :], near.shape)
    means, stds = coord.multisample(apex_k, cone_dirs, radii, tdist, c.secondary_num_multisamples,
                                    c.multisample_radius_scale, c.multisample_std_scale)
    gx, gs = self._grid_inputs(means, stds)
    raw, b = self.field(gx, gs, cd)
    if not c.secondary_feature_grad:
      b = jax.lax.stop_gradient(b)
    if not c.secondary_geometry_grad:
      raw = jax.lax.stop_gradient(raw)
    density = self._density(raw, jnp.mean(means, -2))
    weights, _, _ = render.compute_alpha_weights(density, tdist, cone_dirs)
    feats = render.expected(weights, b)  # [R, K, B]
    acc = jnp.sum(weights, -1, keepdims=True)  # [R, K, 1]
    return jnp.mean(feats, axis=1), jnp.mean(acc, axis=1)
