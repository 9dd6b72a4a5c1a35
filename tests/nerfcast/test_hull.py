"""Visual hull and ray intervals (nerfcast.hull) against analytic spheres and brute-force marching."""
import numpy as np
import pytest

from eval import cameras
from eval.toy_scene import shade_sphere
from eval.scene import Intrinsics
from nerfcast import hull

BOX = (np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 1.0]))
RADIUS = 0.5  # eval.toy_scene's sphere


def _views(n, size=32, seed=0):
  rng = np.random.default_rng(seed)
  focal = size * 1.2
  intr = Intrinsics(focal, focal, size / 2, size / 2, size, size)
  c2ws, masks = [], []
  for _ in range(n):
    v = rng.normal(size=3)
    c2w = cameras.look_at(2.5 * v / np.linalg.norm(v), np.zeros(3))
    c2ws.append(c2w)
    masks.append(shade_sphere(c2w, intr, 0)[1])
  return np.stack(masks), np.repeat(intr.matrix()[None], n, 0), np.stack(c2ws)


@pytest.fixture(scope="module")
def sphere_hull():
  masks, ks, c2ws = _views(16)
  return hull.carve(masks, ks, c2ws, *BOX, resolution=32, margin_px=1.0), (masks, ks, c2ws)


def _centres(res):
  axis = -1.0 + (np.arange(res) + 0.5) * 2.0 / res
  return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1)


def test_hull_holds_the_sphere_and_carves_the_rest(sphere_hull):
  occ, (masks, ks, c2ws) = sphere_hull
  centres = _centres(32).reshape(-1, 3)
  r = np.linalg.norm(centres, axis=-1).reshape(occ.shape)
  voxel = 2.0 / 32
  assert occ[r <= RADIUS + 0.5 * voxel].all(), "a voxel overlapping the object was carved"
  seen_by = sum(_seen(k, c2w, centres, 32) for k, c2w in zip(ks, c2ws)).reshape(occ.shape)
  assert not occ[(r > 1.0) & (seen_by >= 3)].any(), "voxels well outside the sphere, seen by 3 views, were kept"
  sphere_volume = 4 / 3 * np.pi * RADIUS**3
  well_seen = seen_by >= 3
  # 32 px masks: the pixel margins and 16 views' hull keep about 2-3x the sphere (the box is 15x).
  assert np.sum(occ & well_seen) * voxel**3 < 4 * sphere_volume


def _seen(k, c2w, points, size):
  xy, depth = cameras.project_points(k, c2w, points)
  return (depth > 0) & np.all((xy >= 0) & (xy < size), -1)


def test_unseen_voxels_are_kept():
  """A view carves only what it sees: an empty mask carves the voxels whose centres it sees, nothing else."""
  masks, ks, c2ws = _views(1)
  occ = hull.carve(np.zeros_like(masks), ks, c2ws, *BOX, resolution=16)
  seen = _seen(ks[0], c2ws[0], _centres(16).reshape(-1, 3), 32).reshape(occ.shape)
  assert occ[~seen].all()
  assert seen.any() and not occ[seen].any()


def _brute_force(occ, origins, directions, near, far, substeps=40):
  """First and last point of each ray inside an occupied voxel, by dense marching."""
  res = occ.shape[0]
  cell = 2.0 / res
  out = []
  for o, d, n, f in zip(origins, directions, near[:, 0], far[:, 0]):
    t = np.linspace(n, f, int((f - n) / cell * substeps) + 2)
    idx = np.floor((o + t[:, None] * d + 1.0) / cell).astype(int)
    ok = np.all((idx >= 0) & (idx < res), -1)
    hit = np.zeros(len(t), bool)
    hit[ok] = occ[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    out.append((t[hit].min(), t[hit].max()) if hit.any() else None)
  return out


def test_intervals_contain_every_occupied_stretch(sphere_hull):
  occ, (masks, ks, c2ws) = sphere_hull
  rng = np.random.default_rng(1)
  o = rng.normal(size=(300, 3))
  o = 3.0 * o / np.linalg.norm(o, axis=-1, keepdims=True)
  d = -o + rng.normal(size=(300, 3)) * 0.8
  d /= np.linalg.norm(d, axis=-1, keepdims=True)
  near, far = np.full((300, 1), 0.5), np.full((300, 1), 6.0)
  n2, f2 = hull.hull_intervals(hull.grow(occ), *BOX, o, d, near, far)
  truth = _brute_force(occ, o, d, near, far)
  voxel = 2.0 / 32
  misses, slack = 0, []
  for (a, b), tn, tf in zip([(x if x else (None, None)) for x in truth], n2[:, 0], f2[:, 0]):
    if a is None:  # it may still pass within a voxel of the hull: then it keeps a short interval
      misses += tn == tf
      continue
    assert tn <= a + 1e-4 and tf >= b - 1e-4, "the interval cut an occupied stretch"
    slack += [a - tn, tf - b]
  assert 0 < misses < 300
  # Grown by a voxel (up to sqrt(3) voxels along an oblique ray) and padded by a march step; a ray
  # grazing a face may run longer beside it.
  assert np.median(slack) < 2.5 * voxel and np.max(slack) < 8 * voxel


def _every_sample_intervals(grown, origins, directions, near, far):
  """hull_intervals' stated sampling, ray by ray over all its samples (none skipped): the
  samples near + (k + 1/2) * step before far, step half a voxel; the first and last that
  fall in an occupied voxel, widened by a step (never past near, far)."""
  res = grown.shape[0]
  cell = 2.0 / res
  step = 0.5 * cell
  out_near, out_far = near[:, 0].astype(np.float64), near[:, 0].astype(np.float64)
  for r, (o, d, n, f) in enumerate(zip(origins, directions, near[:, 0], far[:, 0])):
    t = n + (np.arange(int(np.ceil((f - n) / step))) + 0.5) * step
    t = t[t < f]
    idx = np.floor((o + t[:, None] * d + 1.0) / cell).astype(int)
    ok = np.all((idx >= 0) & (idx < res), -1)
    hit = np.zeros(len(t), bool)
    hit[ok] = grown[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    if hit.any():
      out_near[r] = max(t[hit][0] - step, n)
      out_far[r] = max(min(t[hit][-1] + step, f), out_near[r])
  return out_near.astype(np.float32)[:, None], out_far.astype(np.float32)[:, None]


def test_intervals_look_at_every_sample_that_can_be_in_the_box(sphere_hull):
  """hull_intervals marches only the samples of each ray's chord through the box: it must give
  what marching all of them gives, for rays along the axes (d = 0 on two axes), on a face's
  plane, from inside the box, starting or ending inside the hull, outside the box, and random."""
  occ, _ = sphere_hull
  grown = hull.grow(occ)
  rng = np.random.default_rng(4)
  o = rng.normal(size=(200, 3))
  o = 3.0 * o / np.linalg.norm(o, axis=-1, keepdims=True)
  d = -o + rng.normal(size=(200, 3)) * 0.6
  axes = np.eye(3)
  o = np.concatenate([o, -2.5 * axes, [[0.1, 0.2, -2.0], [1.0, 0.3, -2.0], [1.5, 0.0, -2.0]],
                      [[0.0, 0.0, 0.0], [0.3, -0.2, 0.1], [0.9, 0.9, 0.9]], 3.0 * axes])
  d = np.concatenate([d, axes, np.tile([[0.0, 0.0, 1.0]], (3, 1)),
                      [[0.3, 0.5, 0.8], [-1.0, 0.0, 0.0], [-1.0, -1.0, -1.0]], axes])
  d /= np.linalg.norm(d, axis=-1, keepdims=True)
  near = np.concatenate([np.full(200, 0.5), np.full(6, 0.5), np.zeros(3), np.full(3, 0.01)])[:, None]
  far = np.concatenate([np.full(200, 6.0), np.full(6, 5.0), np.full(3, 3.0), np.full(3, 5.0)])[:, None]
  near[201, 0], far[202, 0] = 2.4, 2.6  # starts inside the hull / ends inside it
  # A full grid (the first and last samples in the box decide) and sparse random voxels too.
  for grid in (np.ones_like(grown), rng.uniform(size=grown.shape) < 0.002, grown):
    got = hull.hull_intervals(grid, *BOX, o, d, near, far, chunk=64)
    want = _every_sample_intervals(grid, o, d, near, far)
    np.testing.assert_array_equal(got[0], want[0])
    np.testing.assert_array_equal(got[1], want[1])
  hit = got[1][:, 0] > got[0][:, 0]
  assert 20 < hit.sum() < len(hit) - 5  # both kinds of ray are there
  # The axis rays through the centre meet it (also from inside it, or ending inside it), as does
  # the ray at (0.1, 0.2); the rays on the face's plane x = 1, outside the box, and away do not.
  assert hit[200:204].all() and not hit[204:206].any() and hit[206:209].all() and not hit[209:].any()
  assert got[0][201, 0] == np.float32(near[201, 0]) and got[1][202, 0] == np.float32(far[202, 0])


def test_every_object_pixel_of_a_new_view_meets_the_hull(sphere_hull):
  occ, _ = sphere_hull
  masks, ks, c2ws = _views(6, seed=9)  # views the hull was not carved from
  rays = cameras.pixel_rays(ks, c2ws, 32, 32)
  o, d = rays["origins"].reshape(-1, 3), rays["directions"].reshape(-1, 3)
  near, far = hull.hull_intervals(hull.grow(occ), *BOX, o, d, np.full((len(o), 1), 0.1), np.full((len(o), 1), 5.0))
  hit = (far > near)[:, 0]
  assert hit[masks.reshape(-1) > 0.5].all()
  assert hit.mean() < 0.8 * 1.0 and hit.mean() > (masks > 0.5).mean()


def _sphere_and_rays(res, radius, n, seed, spread):
  """A voxelized sphere (centres within radius, res^3) and n rays from 3 units out aimed near
  its centre, narrowed to the grown hull: (occupancy, origins, directions, near, far)."""
  occ = np.linalg.norm(_centres(res), axis=-1) <= radius
  rng = np.random.default_rng(seed)
  o = rng.normal(size=(n, 3))
  o = 3.0 * o / np.linalg.norm(o, axis=-1, keepdims=True)
  d = -o / 3.0 + rng.normal(size=(n, 3)) * spread
  d /= np.linalg.norm(d, axis=-1, keepdims=True)
  near, far = hull.hull_intervals(hull.grow(occ), *BOX, o, d, np.full((n, 1), 0.5), np.full((n, 1), 6.0))
  return occ, o, d, near, far


def test_hull_normals_are_the_spheres_outward_normals_where_rays_enter():
  """A voxelized sphere (centres within radius 0.6, 48^3): each ray's hull normal against the
  analytic normal where the ray meets the sphere; rays that miss it get a zero normal."""
  radius = 0.6
  occ, o, d, near, far = _sphere_and_rays(48, radius, 400, seed=3, spread=0.25)
  normals = hull.hull_normals(occ, *BOX, o, d, near, far)
  b = np.sum(o * d, -1)
  disc = b * b - (np.sum(o * o, -1) - radius**2)
  t = -b - np.sqrt(np.maximum(disc, 0.0))
  truth = (o + t[:, None] * d) / radius
  facing = -np.sum(truth * d, -1)  # cosine of incidence
  inside = (disc > 0) & (facing > 0.3)  # away from the silhouette, where voxels decide
  ang = np.degrees(np.arccos(np.clip(np.sum(normals * truth, -1), -1, 1)))[inside]
  assert inside.sum() > 100
  assert np.median(ang) < 3.0 and np.percentile(ang, 95) < 8.0, (np.median(ang), np.percentile(ang, 95))
  miss = (far <= near)[:, 0]
  assert miss.any() and np.all(normals[miss] == 0)
  unit = np.linalg.norm(normals, axis=-1)
  assert np.allclose(unit[~miss & (disc > 0)], 1.0, atol=1e-5)


def test_hull_normals_march_the_same_samples_from_further_out():
  """A march started a whole number of steps (8 quarter voxels, over one block) before each ray's
  hull interval samples the same points, later in its march: rays whose crossing now lies past
  the first block get the same normals as rays that cross in it."""
  res = 48
  occ, o, d, near, far = _sphere_and_rays(res, 0.6, 300, seed=5, spread=0.2)
  hit = (far > near)[:, 0]
  assert hit.sum() > 100
  near64 = near.astype(np.float64)
  back = 8 * 0.25 * (2.0 / res)
  ref = hull.hull_normals(occ, *BOX, o[hit], d[hit], near64[hit], far[hit])
  out = hull.hull_normals(occ, *BOX, o[hit], d[hit], near64[hit] - back, far[hit])
  crossed = np.linalg.norm(ref, axis=-1) > 0.99  # the others graze the grown hull and never cross
  assert crossed.mean() > 0.8
  np.testing.assert_allclose(out, ref, atol=1e-4)


def _coverage_views(n, size=32, supersample=8, seed=0):
  """n views of the toy sphere as in _views, its masks anti-aliased: each pixel's coverage from
  supersample^2 analytic rays (a finer camera's binary mask, box-averaged)."""
  masks, ks, c2ws = _views(n, size, seed)
  fine = size * supersample
  focal = fine * 1.2
  intr = Intrinsics(focal, focal, fine / 2, fine / 2, fine, fine)
  cover = [shade_sphere(c2w, intr, 0)[1].reshape(size, supersample, size, supersample).mean((1, 3))
           for c2w in c2ws]
  return np.stack(cover), ks, c2ws


def test_soft_hull_is_the_spheres_coverage_level_set():
  """The soft hull of anti-aliased masks: 0 outside the carved hull, in [0, 1], over 1/2 inside the
  sphere and under it a voxel and a half outside (the 24 views' cone intersection bulges a
  little past a sphere between the views)."""
  masks, ks, c2ws = _coverage_views(24)
  occ = hull.carve(masks, ks, c2ws, *BOX, resolution=32, margin_px=1.0)
  soft = hull.soft_hull(masks, ks, c2ws, *BOX, occ)
  assert soft.shape == occ.shape and np.all((soft >= 0) & (soft <= 1)) and np.all(soft[~occ] == 0)
  r = np.linalg.norm(_centres(32), axis=-1)
  voxel = 2.0 / 32
  assert np.all(soft[r < RADIUS - 0.5 * voxel] > 0.5)
  seen_by = sum(_seen(k, c2w, _centres(32).reshape(-1, 3), 32) for k, c2w in zip(ks, c2ws)).reshape(occ.shape)
  assert np.all(soft[(r > RADIUS + 1.5 * voxel) & (seen_by >= 3)] < 0.5)


def test_soft_hull_normals_follow_the_sphere_closer_than_the_carved_hulls():
  """Rays of 4 new views of the toy sphere (24 anti-aliased 32 px masks, 32^3 voxels): the normal
  where each enters the soft hull, against the sphere's where it meets it; the carved hull's
  normals (what hull_normal_prior had before) have several times its error."""
  masks, ks, c2ws = _coverage_views(24)
  occ = hull.carve(masks, ks, c2ws, *BOX, resolution=32, margin_px=1.0)
  soft = hull.soft_hull(masks, ks, c2ws, *BOX, occ)
  _, ks_new, c2ws_new = _views(4, seed=7)
  rays = cameras.pixel_rays(ks_new, c2ws_new, 32, 32)
  o, d = rays["origins"].reshape(-1, 3).astype(np.float64), rays["directions"].reshape(-1, 3).astype(np.float64)
  near, far = hull.hull_intervals(hull.grow(occ), *BOX, o, d, np.full((len(o), 1), 0.5), np.full((len(o), 1), 6.0))
  b = np.sum(o * d, -1)
  disc = b * b - (np.sum(o * o, -1) - RADIUS**2)
  truth = (o + (-b - np.sqrt(np.maximum(disc, 0.0)))[:, None] * d) / RADIUS
  inside = (disc > 0) & (-np.sum(truth * d, -1) > 0.3)  # away from the silhouette
  assert inside.sum() > 500

  def error(normals):
    return np.degrees(np.arccos(np.clip(np.sum(normals * truth, -1), -1, 1)))[inside]

  soft_err = error(hull.hull_normals(soft, *BOX, o, d, near, far, sigma=1.0))
  carved_err = error(hull.hull_normals(occ, *BOX, o, d, near, far, sigma=1.5))
  # Measured: soft 2.25 / 4.73 degrees (median / p90), carved 9.83 / 17.84.
  assert np.median(soft_err) < 3.0 and np.percentile(soft_err, 90) < 6.5
  assert np.median(soft_err) < 0.4 * np.median(carved_err)
