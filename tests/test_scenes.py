"""Tests of scenes.py: rig geometry, rendering, GT, motion, can_bus, determinism, statistics."""
import collections
import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial import ConvexHull

import render
import scenes
from nuscenes_metrics import (CLASS_ATTRIBUTES, CLASS_NAMES, boxes_from_global, matrix_to_quat,
                              quat_to_matrix, quaternion_yaw)

# The static lidar2img at 1600x900, rows 1-3 per camera (derived from the scene-0061 calibration, no ego-motion term).
SPEC_LIDAR2IMG = {
    'CAM_FRONT': [[1263.4307, 820.5382, 23.7570, -604.4696], [6.7408, 514.9645, -1257.0433, -784.6231],
                  [-0.003614, 0.999821, 0.018568, -0.759002]],
    'CAM_FRONT_RIGHT': [[1369.4029, -605.3439, -29.0417, -317.8010], [399.8992, 303.8707, -1258.1080, -796.3740],
                        [0.834007, 0.551734, 0.004642, -0.751593]],
    'CAM_FRONT_LEFT': [[51.6374, 1516.1824, 36.3779, -856.1566], [-389.7906, 305.2261, -1266.7153, -776.2600],
                       [-0.819592, 0.572833, 0.011495, -0.736595]],
    'CAM_BACK': [[-813.0044, -825.3892, -14.1522, -757.1739], [5.7237, -475.7160, -812.7795, -662.5251],
                 [-0.004620, -0.999961, -0.007514, -0.910892]],
    'CAM_BACK_LEFT': [[-1149.5312, 940.9328, 8.0568, -646.5529], [-442.2503, -114.5805, -1270.2413, -519.6060],
                      [-0.948200, -0.316321, -0.029278, -0.434085]],
    'CAM_BACK_RIGHT': [[304.5489, -1463.4314, -60.4199, -50.9686], [461.3284, -128.1030, -1268.2026, -559.1648],
                       [0.934125, -0.356419, -0.019397, -0.428484]],
}


def one_frame_world(labels, centres_xy, sizes, yaws, ego_xy=(0.0, 0.0), ego_yaw=0.0):
    """A hand-made one-keyframe World (global frame; the ego at ego_xy with heading ego_yaw)."""
    n = len(labels)
    ego = scenes.EgoTrack(xy=np.array([ego_xy], float), yaw=np.array([ego_yaw]), speed=np.zeros(1),
                          yaw_rate=np.zeros(1), accel=np.zeros(1))
    return scenes.World(ego=ego, labels=np.array(labels, np.int64), size=np.array(sizes, float).reshape(n, 3),
                        yaw=np.array(yaws, float), velocity=np.zeros((n, 2)),
                        xy0=np.array(centres_xy, float).reshape(n, 2), attrs=('',) * n, brightness=np.ones(n))


def global_to_lidar(p, ego2global):
    """(P, 3) global points -> lidar frame, through the inverse of ego2global·lidar2ego."""
    l2g = ego2global @ scenes.LIDAR2EGO
    return (np.asarray(p) - l2g[:3, 3]) @ l2g[:3, :3]


def box_corners_global(centre, size, yaw):
    """(8, 3) corners of a flat box: length l along the heading, width w across, height h."""
    w, l, h = size
    c, s = math.cos(yaw), math.sin(yaw)
    out = []
    for a in (-0.5, 0.5):
        for b in (-0.5, 0.5):
            for z in (-0.5, 0.5):
                out.append([centre[0] + a * l * c - b * w * s, centre[1] + a * l * s + b * w * c, centre[2] + z * h])
    return np.array(out)


@pytest.fixture(scope='module')
def ds():
    return scenes.SyntheticScenes('train', num_scenes=3, frames_per_scene=6, seed=0, scale=0.2)


# ---------------------------------------------------------------------------------------------------
# Rig and projection


def test_image_sizes():
    assert scenes.image_sizes(0.2) == ((180, 320), (192, 320))
    assert scenes.image_sizes(0.5) == ((450, 800), (480, 800))
    assert scenes.image_sizes(1.0) == ((900, 1600), (928, 1600))
    for bad in (0, -0.5, 1e-4, float('nan'), float('inf')):
        with pytest.raises(ValueError, match='scale'):
            scenes.image_sizes(bad)
    with pytest.raises(TypeError, match='scale'):
        scenes.image_sizes('0.2')


def test_a_crop_cuts_the_top_rows_and_moves_the_projection_with_them():
    """crop_top k: (h - k, w) rendered, padded as any size; lidar2img and K are the uncropped ones with v - k (a
    point's pixel row drops by k, its column stays); the cropped render shows the uncropped one's rows k.. (the
    ray caster's object ids; the shading noise is drawn for the smaller image); bad crops are one ValueError."""
    assert scenes.image_sizes(0.3, 78) == ((192, 480), (192, 480))
    assert scenes.image_sizes(0.2, 20) == ((160, 320), (160, 320))
    assert scenes.image_sizes(0.2, 0) == scenes.image_sizes(0.2)
    for bad in (-1, 180, 2.5, True):
        with pytest.raises(ValueError, match='crop_top'):
            scenes.image_sizes(0.2, bad)
    pts = np.array([[0.0, 20.0, -0.94], [5.0, 12.0, 1.0], [-3.0, -15.0, 0.0]])
    (uv0, d0), (uv1, d1) = (scenes.project_points(pts, scenes.build_lidar2img(0.2, k)) for k in (0, 20))
    np.testing.assert_allclose(d1, d0, atol=1e-9)
    np.testing.assert_allclose(uv1, uv0 - np.array([0.0, 20.0]), atol=1e-9, equal_nan=True)
    np.testing.assert_allclose(scenes.intrinsics(0.2, 20)[:, 1, 2], scenes.intrinsics(0.2)[:, 1, 2] - 20, atol=1e-12)
    full, cut = scenes.SyntheticScenes('train', 1, 2, scale=0.2), scenes.SyntheticScenes('train', 1, 2, scale=0.2,
                                                                                            crop_top=20)
    world = full.world(0)
    ids0, _, _ = full.renderer.raycast(world, 1)
    ids1, _, _ = cut.renderer.raycast(world, 1)
    assert ids1.shape[1:3] == (160, 320) and (ids1 != ids0[:, 20:]).mean() < 1e-3   # float rounding at edges
    img = cut.sample(1, normalize=False)['img']
    assert tuple(img.shape) == (6, 3, 160, 320) and cut.valid_shape == (160, 320)
    np.testing.assert_array_equal(cut.sample(1, render=False)['lidar2img'].numpy(), scenes.build_lidar2img(0.2, 20))


def test_lidar2img_matches_spec_table():
    L = scenes.build_lidar2img(1.0)
    for i, name in enumerate(scenes.CAMERA_NAMES):
        rows = np.array(SPEC_LIDAR2IMG[name])
        np.testing.assert_allclose(L[i, :2], rows[:2], atol=1e-4)
        np.testing.assert_allclose(L[i, 2], rows[2], atol=1e-6)
        np.testing.assert_array_equal(L[i, 3], [0, 0, 0, 1])
    # Projection fixture (tiny, s = 0.5, padded 480x800).
    uv, depth, mask = scenes.project_points([[0.0, 20.0, -0.94]], scenes.build_lidar2img(0.5), (480, 800))
    np.testing.assert_allclose(uv[0, 0], [410.614, 278.260], atol=1e-3)
    np.testing.assert_allclose(depth[0, 0], 19.220, atol=1e-3)
    assert mask[:, 0].tolist() == [True, False, False, False, False, False]
    assert uv[1, 0, 0] < 0 and uv[2, 0, 0] > 800


def test_lidar2img_is_resize_K_lidar2cam():
    s = 0.2
    for i, cam in enumerate(scenes.CAMERAS):
        cam2ego = np.eye(4)
        cam2ego[:3, :3] = quat_to_matrix(cam.rotation)
        cam2ego[:3, 3] = cam.translation
        lidar2cam = np.linalg.inv(cam2ego) @ scenes.LIDAR2EGO
        K = np.eye(4)
        K[0, 0] = K[1, 1] = cam.f
        K[0, 2], K[1, 2] = cam.cx, cam.cy
        expected = np.diag([s, s, 1, 1]) @ K @ lidar2cam
        np.testing.assert_allclose(scenes.build_lidar2img(s)[i], expected, rtol=0, atol=1e-9)


def test_point_ahead_inside_front_behind_not():
    L = scenes.build_lidar2img(0.2)
    ahead, behind = [0.0, 20.0, -0.94], [0.0, -20.0, -0.94]  # lidar +y is forward
    _, depth, mask = scenes.project_points([ahead, behind], L, (192, 320))
    assert mask[0, 0] and depth[0, 0] > 0  # CAM_FRONT sees the point ahead
    assert not mask[0, 1] and depth[0, 1] < 0  # ... not the one behind (negative depth)
    assert mask[3, 1] and not mask[3, 0]  # CAM_BACK the other way round


# ---------------------------------------------------------------------------------------------------
# Rendering


def test_box_pixels_fill_the_projected_corners():
    """The rendered silhouette = the convex hull of the projected corners (independent projection)."""
    r = scenes.renderer(0.2)
    centre, size, yaw = (12.0, 6.0), (1.95, 4.62, 1.73), 0.7  # seen by CAM_FRONT and CAM_FRONT_LEFT
    world = one_frame_world([0], [centre], [size], [yaw])
    ids, _, _ = r.raycast(world, 0)
    corners = box_corners_global((*centre, size[2] / 2), size, yaw)
    uv, depth = scenes.project_points(global_to_lidar(corners, np.eye(4)), scenes.build_lidar2img(0.2))
    u, v = np.meshgrid(np.arange(r.w), np.arange(r.h))
    pix = np.stack([u.ravel(), v.ravel()], 1)
    shown = 0
    for c in range(6):
        mask = ids[c].ravel() == 0
        if (depth[c] < 0).all():
            assert not mask.any()  # behind this camera
            continue
        if not (depth[c] > 0).all():
            continue  # crosses this camera's plane: the clipped case, covered by the culling test
        hull = ConvexHull(uv[c])
        signed = (pix @ hull.equations[:, :2].T + hull.equations[:, 2]).max(1)  # > 0 outside, unit normals
        inside, outside = signed < -0.01, signed > 0.01
        assert mask[inside].all() and not mask[outside].any()
        shown += inside.sum() > 100
    assert shown == 2

def test_hit_points_reproject_through_lidar2img():
    """Each box pixel's 3D hit point lies on the box surface and projects back onto that pixel."""
    r = scenes.renderer(0.2)
    centre, size, yaw = (-3.0, 9.0), (2.51, 6.93, 2.84), -2.2
    world = one_frame_world([1], [centre], [size], [yaw], ego_xy=(-10.0, 4.0), ego_yaw=0.4)
    ids, _, depth = r.raycast(world, 0)
    e2g = scenes.ego2global_matrix(world.ego.xy[0], world.ego.yaw[0])
    L = scenes.build_lidar2img(0.2)
    checked = 0
    for c in range(6):
        v, u = np.nonzero(ids[c] == 0)
        if len(u) == 0:
            continue
        sel = np.linspace(0, len(u) - 1, min(len(u), 50)).astype(int)
        u, v = u[sel], v[sel]
        cam = scenes.CAMERAS[c]
        f, cx, cy = 0.2 * cam.f, 0.2 * cam.cx, 0.2 * cam.cy
        z = depth[c, v, u].astype(np.float64)
        p_cam = np.stack([(u - cx) / f * z, (v - cy) / f * z, z], 1)
        cam2ego = np.eye(4)
        cam2ego[:3, :3], cam2ego[:3, 3] = quat_to_matrix(cam.rotation), cam.translation
        p_g = p_cam @ (e2g @ cam2ego)[:3, :3].T + (e2g @ cam2ego)[:3, 3]
        uv, _ = scenes.project_points(global_to_lidar(p_g, e2g), L)
        np.testing.assert_allclose(uv[c], np.stack([u, v], 1), atol=0.02)
        # On the surface: inside the box, and on one of its faces.
        d = p_g - np.array([*centre, size[2] / 2])
        local = np.stack([d[:, 0] * math.cos(yaw) + d[:, 1] * math.sin(yaw),
                          -d[:, 0] * math.sin(yaw) + d[:, 1] * math.cos(yaw), d[:, 2]], 1)
        excess = np.abs(local) - np.array([size[1], size[0], size[2]]) / 2
        assert (excess < 2e-3).all() and (np.abs(excess).min(1) < 2e-3).all()
        checked += len(u)
    assert checked > 50


def test_culling_equals_brute_force_and_num_pts():
    """Screen-space culling (near-plane clipping included) changes nothing: same ids, faces as brute force.

    Includes boxes right beside the ego that cross the near plane of several cameras."""
    ds = scenes.SyntheticScenes('val', num_scenes=2, frames_per_scene=3, seed=4, scale=0.08)
    r = ds.renderer
    for i in (0, 4):
        scene, frame = divmod(i, 3)
        world = ds.world(scene)
        fast, slow = r.raycast(world, frame), r.raycast(world, frame, cull=False)
        np.testing.assert_array_equal(fast[0], slow[0])
        np.testing.assert_array_equal(fast[1], slow[1])
        d = ds.frame_data(i)
        counts = np.bincount(slow[0][slow[0] >= 0], minlength=len(world.yaw))
        np.testing.assert_array_equal(d['num_pts'], counts[d['gt_instance_ids'] - scene * 100000])
    # A bus along the ego's right side (crosses the near plane of FRONT_RIGHT, BACK_RIGHT, ...) and
    # boxes all around it, close.
    world = one_frame_world([3, 0, 0, 8, 5], [(1.0, -4.5), (-6.0, 0.0), (8.0, 0.5), (0.5, 3.3), (4.0, -2.6)],
                            [(2.9, 11.0, 3.4), (1.95, 4.6, 1.7), (1.95, 4.6, 1.7), (0.7, 0.7, 1.8), (2.5, 0.5, 1.0)],
                            [0.05, 0.3, -0.2, 1.0, 1.2])
    fast, slow = r.raycast(world, 0), r.raycast(world, 0, cull=False)
    np.testing.assert_array_equal(fast[0], slow[0])
    np.testing.assert_array_equal(fast[1], slow[1])
    assert len(np.unique(fast[0])) == 6  # all five boxes seen, plus background


def test_hidden_box_has_zero_num_pts():
    """A cone right behind a broadside truck is seen by no camera: num_pts = 0 exactly; the truck's > 0."""
    r = scenes.renderer(0.2)
    world = one_frame_world([1, 9], [(20.0, 0.0), (25.0, 0.0)], [(2.5, 10.0, 3.5), (0.41, 0.41, 1.07)],
                            [math.pi / 2, 0.0])
    ids, _, _ = r.raycast(world, 0)
    counts = np.bincount(ids[ids >= 0], minlength=2)
    assert counts[0] > 500 and counts[1] == 0
    world_alone = one_frame_world([9], [(25.0, 0.0)], [(0.41, 0.41, 1.07)], [0.0])
    assert (r.raycast(world_alone, 0)[0] == 0).sum() > 0  # visible once the truck is gone


def test_front_face_shows_heading():
    """A car driving towards the camera shows its front face (face 0), one driving away its back (face 1)."""
    r = scenes.renderer(0.2)
    for yaw, face in ((math.pi, 0), (0.0, 1)):
        world = one_frame_world([0], [(15.0, 0.0)], [(1.95, 4.62, 1.73)], [yaw])
        ids, faces, _ = r.raycast(world, 0)
        seen = faces[0][ids[0] == 0]
        assert np.bincount(seen, minlength=6).argmax() == face
    # Colours: every class differs from the others and its front face differs from its back face.
    pal = render.object_palette(np.arange(10), np.ones(10))
    sides = pal[:, 2]
    dist = np.abs(sides[:, None] - sides[None]).sum(-1) + np.eye(10) * 1e9
    assert dist.min() > 60
    assert (np.abs(pal[:, 0] - pal[:, 1]).sum(-1) > 60).all()


# ---------------------------------------------------------------------------------------------------
# Samples


def test_sample_layout(ds):
    d = ds[7]
    assert d['img'].shape == (6, 3, 192, 320) and d['img'].dtype == torch.float32
    assert d['img_shape'] == (192, 320) and d['valid_shape'] == (180, 320)
    assert (d['img'][:, :, 180:] == 0).all()  # padding = 0 after normalization, as BEVFormer
    assert d['lidar2img'].shape == (6, 4, 4) and d['lidar2ego'].shape == (4, 4) and d['can_bus'].shape == (18,)
    np.testing.assert_array_equal(d['lidar2img'].numpy(), scenes.build_lidar2img(0.2))
    G = len(d['gt_labels'])
    assert d['gt_boxes'].shape == (G, 9) and d['gt_labels'].dtype == torch.int64
    assert len(d['gt_attrs']) == G and d['gt_instance_ids'].shape == (G,) and d['num_pts'].shape == (G,)
    assert d['sample_token'] == 'train-0-0001-01' and d['prev_token'] == 'train-0-0001-00'
    assert d['scene_token'] == 'train-0-0001' and d['frame_idx'] == 1 and d['timestamp'] == 1000.5
    assert ds[6]['prev_token'] == '' and ds[5]['next_token'] == ''
    u8 = ds.sample(7, normalize=False)['img']
    assert u8.dtype == torch.uint8
    assert torch.equal(scenes.normalize_images(u8, (180, 320)), d['img'])
    meta = ds.meta(7)
    assert 'img' not in meta and torch.equal(meta['num_pts'], d['num_pts'])


def test_gt_range_labels_attributes(ds):
    for i in range(len(ds)):
        d = ds.frame_data(i)
        b = d['gt_boxes']
        assert (np.abs(b[:, :2]) < 51.2).all()
        assert (b[:, 3:6] > 0).all()
        for label, attr, v in zip(d['gt_labels'], d['gt_attrs'], np.hypot(b[:, 7], b[:, 8])):
            name = CLASS_NAMES[label]
            assert attr in CLASS_ATTRIBUTES[name] or (attr == '' and not CLASS_ATTRIBUTES[name])
            if attr.endswith('.moving'):
                assert v > 0.2
            if attr in ('vehicle.parked', 'vehicle.stopped', 'pedestrian.standing',
                        'pedestrian.sitting_lying_down', 'cycle.without_rider', ''):
                assert v < 1e-9
            if name in ('motorcycle', 'bicycle') and v > 0.2:
                assert attr == 'cycle.with_rider'
        # Centre heights: the box bottom is on the ground (global z = 0).
        l2g = d['ego2global'] @ d['lidar2ego']
        zg = (b[:, :3] @ l2g[:3, :3].T + l2g[:3, 3])[:, 2]
        np.testing.assert_allclose(zg, b[:, 5] / 2, atol=1e-9)


def test_velocity_is_displacement(ds):
    """Global centre(t+1) - centre(t) = v·Δt, and the lidar-frame velocity is v rotated into lidar axes."""
    moving = 0
    for i in range(len(ds) - 1):
        a, b = ds.frame_data(i), ds.frame_data(i + 1)
        if a['scene_token'] != b['scene_token']:
            continue
        la, lb = a['ego2global'] @ a['lidar2ego'], b['ego2global'] @ b['lidar2ego']
        for k, iid in enumerate(a['gt_instance_ids']):
            j = np.nonzero(b['gt_instance_ids'] == iid)[0]
            if len(j) == 0:
                continue
            ca = la[:3, :3] @ a['gt_boxes'][k, :3] + la[:3, 3]
            cb = lb[:3, :3] @ b['gt_boxes'][j[0], :3] + lb[:3, 3]
            v_global = (cb - ca) / scenes.DT
            assert abs(v_global[2]) < 1e-9
            v_lidar = (la[:3, :3].T @ np.array([v_global[0], v_global[1], 0.0]))[:2]
            np.testing.assert_allclose(a['gt_boxes'][k, 7:9], v_lidar, atol=1e-9)
            np.testing.assert_allclose(b['gt_boxes'][j[0], 3:6], a['gt_boxes'][k, 3:6])  # same object
            assert b['gt_labels'][j[0]] == a['gt_labels'][k]
            moving += np.hypot(*v_global[:2]) > 0.2
    assert moving > 3


def test_can_bus_against_ego_pose(ds):
    for i in range(len(ds)):
        d = ds.frame_data(i)
        cb, e2g = d['can_bus'], d['ego2global']
        np.testing.assert_array_equal(cb[:3], e2g[:3, 3])
        assert e2g[2, 3] == 0 and np.allclose(e2g[2, :3], [0, 0, 1])  # yaw-only pose on the ground
        q = matrix_to_quat(e2g[:3, :3])
        np.testing.assert_allclose(cb[3:7] * np.sign(cb[3]), q, atol=1e-12)
        yaw = float(quaternion_yaw(cb[3:7]))
        assert 0 <= cb[16] < 2 * math.pi and 0 <= cb[17] < 360
        np.testing.assert_allclose([math.cos(cb[16]), math.sin(cb[16])], [math.cos(yaw), math.sin(yaw)], atol=1e-12)
        np.testing.assert_allclose(cb[17], math.degrees(cb[16]), rtol=1e-12)
        np.testing.assert_allclose(cb[[9, 10, 11, 14, 15]], [9.8, 0, 0, 0, 0])
        np.testing.assert_allclose(cb[8], cb[13] * cb[12], rtol=1e-12)  # centripetal term v·ω
        if d['next_token']:  # speed and yaw rate against the motion to the next keyframe
            n = ds.frame_data(i + 1)['can_bus']
            speed = np.hypot(*(n[:2] - cb[:2])) / scenes.DT
            assert abs(speed - 0.5 * (cb[13] + n[13])) < 0.02
            dyaw = (math.degrees(n[16] - cb[16]) + 180) % 360 - 180
            assert abs(math.radians(dyaw) / scenes.DT - 0.5 * (cb[12] + n[12])) < 0.02


def test_determinism_and_disjoint_splits():
    kw = dict(num_scenes=3, frames_per_scene=2, seed=5)
    a, b = scenes.SyntheticScenes('train', **kw), scenes.SyntheticScenes('train', **kw)
    first = b[5]  # scene 2 first, on a fresh dataset
    for i in (5, 0, 5):
        x, y = a[i], (first if i == 5 else b[i])
        assert x.keys() == y.keys()
        for k in x:
            if torch.is_tensor(x[k]):
                assert torch.equal(x[k], y[k]), k
            else:
                assert x[k] == y[k], k
    # Scene content depends only on (split, seed, scene): a longer dataset has the same first scenes.
    longer = scenes.SyntheticScenes('train', num_scenes=6, frames_per_scene=2, seed=5)
    assert torch.equal(longer[3]['img'], a[3]['img'])
    val = scenes.SyntheticScenes('val', **kw)
    other_seed = scenes.SyntheticScenes('train', num_scenes=3, frames_per_scene=2, seed=6)
    tokens = lambda d: {d.frame_data(i)['sample_token'] for i in range(len(d))}
    assert not tokens(a) & tokens(val) and not tokens(a) & tokens(other_seed)
    ego = lambda d: [tuple(d.world(s).ego.xy[0]) for s in range(3)]
    assert not set(ego(a)) & set(ego(val)) and not set(ego(a)) & set(ego(other_seed))
    assert not torch.equal(a[0]['img'], val[0]['img'])


def test_footprints_never_overlap():
    """No two footprints overlap, and none touches the ego (with its margin), at any keyframe.

    Checked independently of the separating-axis test: dense points of each footprint inside the other."""
    def inside(points, centre, yaw, half):
        d = points - centre
        c, s = math.cos(yaw), math.sin(yaw)
        return (np.abs(d @ [c, s]) < half[0]) & (np.abs(d @ [-s, c]) < half[1])

    g = np.linspace(-1, 1, 15)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    for s in range(2):
        ego = scenes.sample_ego(np.random.default_rng([9, s, 0]), 8)
        w = scenes.sample_world(np.random.default_rng([9, s, 1]), ego)
        half = w.size[:, [1, 0]] / 2
        ego_half = np.array([scenes.EGO_LENGTH / 2 + scenes.EGO_MARGIN, scenes.EGO_WIDTH / 2 + scenes.EGO_MARGIN])
        for f in range(len(ego.xy)):
            xy = w.centres(f)[:, :2]
            ego_c = ego.xy[f] + scenes.EGO_CENTER_X * np.array([math.cos(ego.yaw[f]), math.sin(ego.yaw[f])])
            pts = lambda k: xy[k] + (grid * half[k]) @ np.array([[math.cos(w.yaw[k]), math.sin(w.yaw[k])],
                                                                [-math.sin(w.yaw[k]), math.cos(w.yaw[k])]])
            for k in range(len(xy)):
                assert not inside(pts(k), ego_c, ego.yaw[f], ego_half).any()
                near = np.nonzero(np.hypot(*(xy - xy[k]).T) < np.hypot(*half.T) + np.hypot(*half[k]))[0]
                for j in near[near > k]:
                    assert not inside(pts(k), xy[j], w.yaw[j], half[j]).any()
                    assert not inside(pts(j), xy[k], w.yaw[k], half[k]).any()


def test_rects_overlap_against_point_sampling():
    rng = np.random.default_rng(0)
    g = np.linspace(-1, 1, 41)
    grid = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    agree = 0
    for _ in range(300):
        ca, cb = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)
        ya, yb = rng.uniform(-np.pi, np.pi, 2)
        ha, hb = rng.uniform(0.2, 2.5, 2), rng.uniform(0.2, 2.5, 2)
        R = lambda y: np.array([[math.cos(y), math.sin(y)], [-math.sin(y), math.cos(y)]])
        pa, pb = ca + (grid * ha) @ R(ya), cb + (grid * hb) @ R(yb)
        inside = lambda p, c, y, h: ((np.abs((p - c) @ R(y).T) < h).all(1)).any()
        sampled = inside(pa, cb, yb, hb) or inside(pb, ca, ya, ha)
        sat = bool(scenes.rects_overlap(ca, ya, ha, cb, yb, hb))
        assert sat or not sampled  # sampling never finds an overlap the exact test misses
        agree += sat == sampled
    assert agree >= 295  # sampling can only miss slivers thinner than its grid


def test_class_shares_follow_table2():
    """Instance classes over many scenes ∝ the paper's Table 2 counts (binomial 4-sigma per class)."""
    counts = np.zeros(10)
    for s in range(150):
        ego = scenes.sample_ego(np.random.default_rng([7, s, 0]), 2)
        w = scenes.sample_world(np.random.default_rng([7, s, 1]), ego)
        assert w.num_dropped == 0
        counts += np.bincount(w.labels, minlength=10)
    n, p = counts.sum(), scenes.CLASS_PROBS
    assert n > 5000
    assert (np.abs(counts / n - p) < 4 * np.sqrt(p * (1 - p) / n)).all(), counts / n


def test_objects_per_sample_and_persistence():
    ds = scenes.SyntheticScenes('train', num_scenes=4, frames_per_scene=8, seed=1)
    per_sample, changed = [], 0
    for s in range(4):
        ids = [set(ds.frame_data(s * 8 + f)['gt_instance_ids'].tolist()) for f in range(8)]
        per_sample += [len(x) for x in ids]
        changed += ids[0] != ids[-1]
    assert 12 <= np.mean(per_sample) <= 38 and min(per_sample) >= 3
    assert changed >= 2  # objects enter and leave as the ego and they move


def test_gt_json_round_trip(tmp_path, ds):
    path = tmp_path / 'gt.json'
    scenes.write_gt_json(ds, path)
    gt = json.loads(path.read_text())
    assert list(gt) == [ds.frame_data(i)['sample_token'] for i in range(len(ds))]
    d = ds.frame_data(8)
    entry = gt[d['sample_token']]
    np.testing.assert_allclose(entry['ego_translation'], d['ego2global'][:3, 3])
    boxes = entry['boxes']
    assert [b['num_pts'] for b in boxes] == d['num_pts'].tolist()
    assert [b['detection_name'] for b in boxes] == [CLASS_NAMES[k] for k in d['gt_labels']]
    assert [b['attribute_name'] for b in boxes] == d['gt_attrs']
    world = ds.world(d['scene_idx'])
    k = d['gt_instance_ids'] - d['scene_idx'] * 100000
    np.testing.assert_allclose([b['translation'] for b in boxes], world.centres(d['frame_idx'])[k], atol=1e-9)
    back = boxes_from_global([b['translation'] for b in boxes], [b['size'] for b in boxes],
                             [b['rotation'] for b in boxes], [b['velocity'] for b in boxes],
                             d['lidar2ego'], d['ego2global'])
    np.testing.assert_allclose(back[:, :7], d['gt_boxes'][:, :7], atol=1e-9)
    # Velocity: export keeps the xy of R_l2g·(vx, vy, 0), so the lidar tilt (1.4°) costs < 1e-3·|v|
    # both ways (nuscenes_metrics.boxes_from_global); the exported velocity is the world's within that.
    speed = np.hypot(*world.velocity[k].T)
    assert (np.abs(back[:, 7:9] - d['gt_boxes'][:, 7:9]).max(1) <= 1e-3 * speed + 1e-12).all()
    assert (np.abs(np.array([b['velocity'] for b in boxes]) - world.velocity[k]).max(1) <= 1e-3 * speed + 1e-12).all()


def hand_made_frames():
    """Two scenes of frame_data dicts; lidar = ego = global frames (identity), so the ego distance is the lidar
    xy norm."""
    I = np.eye(4)

    def frame(scene, labels, ids, num_pts, xy, v=None):
        boxes = np.zeros((len(labels), 9))
        boxes[:, :2] = xy
        boxes[:, 3:6] = 1.0
        if v is not None:
            boxes[:, 7:9] = v
        return {'gt_labels': np.array(labels), 'gt_instance_ids': np.array(ids), 'num_pts': np.array(num_pts),
                'scene_idx': scene, 'gt_boxes': boxes, 'lidar2ego': I, 'ego2global': I}
    car, cone = CLASS_NAMES.index('car'), CLASS_NAMES.index('traffic_cone')
    return [
        # scene 0: car 1 (5 m/s) seen twice, car 2 never seen, a cone at 35 m (beyond its 30 m range)
        frame(0, [car, car, cone], [1, 2, 3], [10, 0, 5], [(10, 0), (5, 5), (35, 0)], [(3, 4), (0, 0), (0, 0)]),
        frame(0, [car, car], [1, 2], [4, 0], [(49.9, 0), (5, 5)], [(3, 4), (0, 0)]),
        # scene 1: an instance id equal to scene 0's car 1 is another object; a moving car at 50 m (the range is
        # strict); a cone at 0.2 m/s (static: moving is faster than STATIC_SPEED)
        frame(1, [car, cone], [1, 4], [7, 3], [(30, 40), (3, 4)], [(6, 0), (0.2, 0)]),
        frame(1, [], [], [], np.zeros((0, 2))),
    ]


def test_class_counts_of_a_hand_made_split():
    counts = scenes.class_counts(hand_made_frames())
    assert counts['car'] == {'instances': 2, 'boxes': 3, 'evaluated': 2, 'moving': 1, 'static': 0}
    assert counts['traffic_cone'] == {'instances': 2, 'boxes': 2, 'evaluated': 1, 'moving': 0, 'static': 1}
    assert all(counts[c] == {'instances': 0, 'boxes': 0, 'evaluated': 0, 'moving': 0, 'static': 0}
               for c in CLASS_NAMES if c not in ('car', 'traffic_cone'))


def test_moving_and_static_instances_against_the_gt_json(ds):
    """dataset_stats' class_counts (moving and static), recounted through the global-frame GT JSON with the
    devkit's filter written out (distance from ego_translation < class range, num_pts > 0), box by box."""
    from nuscenes_metrics import CLASS_RANGE
    n = 14  # a partial last scene too
    gt = scenes.gt_json(ds)
    want = {(c, m): set() for c in CLASS_NAMES for m in ('moving', 'static')}
    for i in range(n):
        d = ds.frame_data(i)
        entry = gt[d['sample_token']]
        for box, iid in zip(entry['boxes'], d['gt_instance_ids']):
            dx, dy = (box['translation'][k] - entry['ego_translation'][k] for k in (0, 1))
            if math.sqrt(dx * dx + dy * dy) < CLASS_RANGE[box['detection_name']] and box['num_pts'] > 0:
                fast = math.hypot(*box['velocity']) > 0.2
                want[box['detection_name'], 'moving' if fast else 'static'].add(int(iid))
    got = {c: {m: v[m] for m in ('moving', 'static')} for c, v in scenes.dataset_stats(ds, n)['class_counts'].items()}
    assert got == {c: {m: len(want[c, m]) for m in ('moving', 'static')} for c in CLASS_NAMES}
    assert sum(v['moving'] for v in got.values()) > 0 and sum(v['static'] for v in got.values()) > 0


def test_normalize_images():
    x = torch.zeros(2, 3, 4, 5, dtype=torch.uint8)
    x[:, 0], x[:, 1], x[:, 2] = 255, 116, 0
    y = scenes.normalize_images(x)
    assert y.dtype == torch.float32
    np.testing.assert_allclose(y[0, :, 0, 0], [(255 - 123.675) / 58.395, (116 - 116.28) / 57.12, -103.53 / 57.375],
                               rtol=0, atol=1e-6)
    z = scenes.normalize_images(x, valid_shape=(3, 4))
    assert (z[..., 3:, :] == 0).all() and (z[..., :, 4:] == 0).all() and torch.equal(z[..., :3, :4], y[..., :3, :4])
    pad = scenes.normalize_images(torch.from_numpy(scenes.PAD_U8).view(3, 1, 1))
    assert pad.abs().max() < 0.01
    with pytest.raises(TypeError, match='uint8'):
        scenes.normalize_images(torch.zeros(3, 2, 2))
    # out=: written in place, the very values of the allocating form, stale contents overwritten everywhere
    r = torch.randint(0, 256, (2, 3, 6, 7), dtype=torch.uint8)
    out = torch.full((2, 3, 6, 7), float('nan'))
    assert scenes.normalize_images(r, (5, 6), out=out) is out
    ref = (r.float() - torch.tensor(scenes.IMG_MEAN).view(3, 1, 1)) / torch.tensor(scenes.IMG_STD).view(3, 1, 1)
    assert torch.equal(out[..., :5, :6], ref[..., :5, :6]) and (out[..., 5:, :] == 0).all() and (out[..., 6:] == 0).all()
    with pytest.raises(ValueError, match='out must be float32'):
        scenes.normalize_images(r, out=torch.zeros(2, 3, 6, 6))


def test_bad_arguments():
    with pytest.raises(ValueError, match='split'):
        scenes.SyntheticScenes('test', 2, 2)
    with pytest.raises(ValueError, match='num_scenes'):
        scenes.SyntheticScenes('train', 0, 2)
    with pytest.raises(ValueError, match='frames_per_scene'):
        scenes.SyntheticScenes('train', 2, 0)
    with pytest.raises(TypeError, match='num_scenes'):
        scenes.SyntheticScenes('train', 1.5, 2)
    with pytest.raises(ValueError, match='seed'):
        scenes.SyntheticScenes('train', 2, 2, seed=-1)
    for bad in (0.0, -1.0, 1e-4):
        with pytest.raises(ValueError, match='scale'):
            scenes.SyntheticScenes('train', 2, 2, scale=bad)
    ds = scenes.SyntheticScenes('train', 1, 2)
    with pytest.raises(IndexError):
        ds[2]
    assert ds[-1]['sample_token'] == 'train-0-0000-01'


def test_cli(tmp_path, capsys):
    assert scenes.main(['--split', 'test']) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and 'split' in err[0]
    with pytest.raises(SystemExit) as e:
        scenes.main(['--num-scenes', 'x'])
    assert e.value.code == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
    png = tmp_path / 'p.png'
    assert scenes.main(['--num-scenes', '1', '--frames', '1', '--png', str(png), '--scale', '0.05']) == 0
    data = png.read_bytes()
    assert data[:8] == b'\x89PNG\r\n\x1a\n' and int.from_bytes(data[16:20], 'big') == 3 * 80  # cropped to 80x45


def test_gt_json_scores_perfect_predictions_as_one(ds):
    """The GT JSON and result_boxes exports agree: predictions = the visible GT give mAP = NDS = 1."""
    import nuscenes_metrics as nm
    results = {}
    for i in range(len(ds)):
        d = ds.frame_data(i)
        keep = d['num_pts'] > 0
        results[d['sample_token']] = nm.result_boxes(
            d['sample_token'], d['gt_boxes'][keep], np.ones(keep.sum()), d['gt_labels'][keep], d['lidar2ego'],
            d['ego2global'], attributes=[a for a, k in zip(d['gt_attrs'], keep) if k])
    meta = dict(use_camera=True, use_lidar=False, use_radar=False, use_map=False, use_external=False)
    gt = scenes.gt_json(ds)
    m = nm.evaluate(gt, {'meta': meta, 'results': results})
    # Classes left after the evaluator's filters (num_pts > 0, class range from the ego): perfect. The
    # others have no GT and score AP 0 by the devkit rule.
    dist = lambda b, e: np.hypot(*np.subtract(b['translation'][:2], e['ego_translation'][:2]))
    present = {b['detection_name'] for e in gt.values() for b in e['boxes']
               if b['num_pts'] > 0 and dist(b, e) < nm.CLASS_RANGE[b['detection_name']]}
    assert len(present) >= 5
    for c in present:
        assert abs(m['mean_dist_aps'][c] - 1) < 1e-9
        assert m['label_tp_errors'][c]['trans_err'] < 1e-9 and m['label_tp_errors'][c]['scale_err'] < 1e-9


def test_street_layout():
    """With every object on the street (off_street=0), each stands in its zone with its zone's heading.

    The ego stands still at a hand-made pose, so the street is the straight line through it; d and the
    heading relative to the street are computed here from that line alone."""
    yaw0 = 0.4
    tangent = np.array([math.cos(yaw0), math.sin(yaw0)])
    ego = scenes.EgoTrack(xy=np.array([[50.0, -20.0]] * 6), yaw=np.full(6, yaw0), speed=np.zeros(6),
                          yaw_rate=np.zeros(6), accel=np.zeros(6))
    street = scenes.Street(ego, 80.0)
    assert street.length == pytest.approx(160.0)
    xy, heading = street.at(100.0, 2.0)  # 20 m past the ego, 2 m to its left
    np.testing.assert_allclose(xy, ego.xy[0] + 20.0 * tangent + 2.0 * np.array([-tangent[1], tangent[0]]))
    assert heading == pytest.approx(yaw0)
    wrap = lambda a: (a + np.pi) % (2 * np.pi) - np.pi
    T = 5 * scenes.DT
    seen = collections.Counter()
    for s in range(12):
        w = scenes.sample_world(np.random.default_rng([5, s]), ego, off_street=0.0)
        normal = np.array([-tangent[1], tangent[0]])
        d0, vd = (w.xy0 - ego.xy[0]) @ normal, w.velocity @ normal  # lateral offset at t = 0 and its rate
        lo, hi = d0 + np.minimum(vd * T, 0), d0 + np.maximum(vd * T, 0)  # the offsets swept over the scene
        in_zone = lambda k, zones: any(lo[k] <= b and hi[k] >= a for a, b in zones)
        around = lambda centres, tol: [(c - tol, c + tol) for c in centres]
        turn = wrap(w.yaw - yaw0)
        speed = np.hypot(*w.velocity.T)
        moving_dir = np.where(speed > 0, wrap(np.arctan2(w.velocity[:, 1], w.velocity[:, 0]) - w.yaw), 0.0)
        assert np.abs(moving_dir).max() < 1e-9  # everything moves along its heading
        for k, (label, attr) in enumerate(zip(w.labels, w.attrs)):
            name = scenes.CLASS_NAMES[label]
            if name in ('car', 'truck', 'bus', 'trailer', 'construction_vehicle'):
                if attr == 'vehicle.parked':
                    assert speed[k] == 0 and in_zone(k, around([-6.45, 9.95], 0.6)), (name, d0[k])
                    assert min(abs(turn[k]), abs(wrap(turn[k] - np.pi))) < 0.4
                else:  # moving or stopped: in a lane, heading its way (oncoming left of the ego)
                    assert in_zone(k, around([0.0, -3.5, 3.5, 7.0], 1.0)), (name, d0[k])
                    want = 0.0 if (lo[k] + hi[k]) / 2 < 1.75 else np.pi
                    assert abs(wrap(turn[k] - want)) < 0.2, (name, d0[k], turn[k])
                seen['vehicle'] += 1
            elif name == 'barrier':
                assert in_zone(k, around([-4.85, 8.35], 0.5)) and abs(abs(turn[k]) - np.pi / 2) < 0.25
                seen[name] += 1
            elif name == 'pedestrian':
                sidewalk = in_zone(k, [(-10.5, -7.7), (10.2, 13.0)])
                crossing = in_zone(k, [(-5.25, 8.75)]) and abs(abs(turn[k]) - np.pi / 2) < 0.7
                assert sidewalk or (attr == 'pedestrian.moving' and crossing), (attr, d0[k], turn[k])
                seen['crossing'] += crossing and not sidewalk
                seen[name] += 1
    assert seen['vehicle'] > 100 and seen['barrier'] > 20 and seen['pedestrian'] > 5 and seen['crossing'] > 2
    with pytest.raises(ValueError, match='off_street'):
        scenes.sample_world(np.random.default_rng(0), ego, off_street=1.5)
