"""Tests of nuscenes_data.py: the synthetic world exported as a nuScenes dataroot and read back, a hand-built
dataroot (cameras firing at other times than the lidar, a second vehicle's rig, an instance annotated once,
a bike rack, a CAN-bus file) checked against values derived here independently (scipy rotations, explicit
chains), every bad input, train.py on a dataroot, and an optional check with nuscenes-devkit 1.2.0
(DEVKIT_PYTHON=<python of a venv with the devkit>): it loads both dataroots, its boxes must equal the reader's
and its DetectionEval must give the project evaluator's numbers.
"""
import io
import json
import math
import os
import shutil
import subprocess

import numpy as np
import pytest
import torch
from PIL import Image
from scipy.spatial.transform import Rotation

import evaluate
import nuscenes_data as nd
import nuscenes_metrics as nm
import scenes
import train

SCALE, FRAMES = 0.1, 3


@pytest.fixture(scope='module')
def export_root(tmp_path_factory):
    """The synthetic world (2 train + 1 val scenes x 3 keyframes at scale 0.1, seed 0) as a v1.0-mini dataroot."""
    root = str(tmp_path_factory.mktemp('export') / 'nuscenes')
    written = nd.export_synthetic(root, 'v1.0-mini', 2, 1, FRAMES, 0, scale=SCALE)
    assert written == {'train': ['scene-0061', 'scene-0553'], 'val': ['scene-0103']}
    return root


def test_split_lists_are_the_devkits():
    lens = {k: len(v) for k, v in nd.SPLITS.items()}
    assert lens == {'mini_train': 8, 'mini_val': 2, 'train': 700, 'val': 150}
    train_set, val_set = set(nd.SPLITS['train']), set(nd.SPLITS['val'])
    assert list(nd.SPLITS['train']) == sorted(train_set) and list(nd.SPLITS['val']) == sorted(val_set)
    assert not train_set & val_set and len(train_set) == 700
    # the mini scenes are trainval scenes: 0553, 0796, 0103 and 0916 are in the official val list
    assert {s for s in nd.SPLITS['mini_train'] + nd.SPLITS['mini_val'] if s in val_set} == \
        {'scene-0553', 'scene-0796', 'scene-0103', 'scene-0916'}
    assert set(nd.SPLITS['mini_train'] + nd.SPLITS['mini_val']) <= train_set | val_set
    assert nd.version_splits('v1.0-mini') == ('mini_train', 'mini_val')
    assert nd.version_splits('v1.0-trainval') == ('train', 'val')
    assert all(c in nd.CATEGORIES for c in nd.EXPORT_CATEGORY.values()) and len(nd.CATEGORIES) == 23
    assert {v for v in nd.CATEGORIES.values() if v} == set(nm.CLASS_NAMES)


#### Round trip: export -> reader == SyntheticScenes ####


def test_export_reads_back_as_the_synthetic_samples(export_root):
    for split, synth, n in (('mini_train', 'train', 2), ('mini_val', 'val', 1)):
        ds = nd.NuScenesDataset(export_root, 'v1.0-mini', split, scale=SCALE)
        sy = scenes.SyntheticScenes(synth, n, FRAMES, 0, scale=SCALE)
        assert len(ds) == len(sy) and ds.can_bus_source == ['can_bus'] * n
        # a scene's samples are consecutive and in time order, as in the synthetic split
        runs = [(i, sum(1 for j in range(len(ds)) if ds.meta(j)['scene_token'] == ds.meta(i)['scene_token']))
                for i in range(len(ds)) if ds.meta(i)['prev_token'] == '']
        assert runs == [(k * FRAMES, FRAMES) for k in range(n)]
        tokens = [ds.meta(i)['sample_token'] for i in range(len(ds))]
        for i in range(len(ds)):
            a, b = ds[i], sy.sample(i, normalize=False)
            u8 = b['img'].numpy()
            b['img'] = scenes.normalize_images(b['img'], b['valid_shape'])  # = sy[i]
            assert list(a) == list(b)
            for k in a:
                if isinstance(b[k], torch.Tensor):
                    assert a[k].dtype == b[k].dtype and a[k].shape == b[k].shape, k
            assert torch.equal(a['gt_labels'], b['gt_labels']) and a['gt_attrs'] == b['gt_attrs']
            assert torch.equal(a['num_pts'], b['num_pts']) and torch.equal(a['gt_instance_ids'], b['gt_instance_ids'])
            assert torch.allclose(a['gt_boxes'], b['gt_boxes'], atol=1e-5, rtol=0)
            for k in ('lidar2img', 'lidar2ego', 'ego2global', 'can_bus'):
                assert torch.allclose(a[k], b[k], rtol=1e-12, atol=1e-9), k
            for k in ('img_shape', 'valid_shape', 'frame_idx', 'scene_idx', 'timestamp', 'scene_description'):
                assert a[k] == b[k], k
            assert len(a['sample_token']) == 32 and a['sample_token'] == tokens[i]
            assert a['prev_token'] == (tokens[i - 1] if b['prev_token'] else '')
            assert a['next_token'] == (tokens[i + 1] if b['next_token'] else '')
            # the images: exactly the JPEG (quality 95, 4:4:4) of the rendered pixels, decoded; ~3 levels from them
            jpg = np.empty_like(u8)
            jpg[:] = scenes.PAD_U8[None, :, None, None]
            for c in range(6):
                buf = io.BytesIO()
                Image.fromarray(u8[c, :, :90, :160].transpose(1, 2, 0).copy()).save(buf, 'JPEG', quality=95,
                                                                                     subsampling=0)
                jpg[c, :, :90, :160] = np.asarray(Image.open(buf)).transpose(2, 0, 1)
            assert torch.equal(a['img'], scenes.normalize_images(jpg, (90, 160)))
            assert (a['img'] - b['img']).abs().mean() < 0.1  # 0.1 = 5.7 levels of 255, the pixel noise's std


def test_export_gt_json_is_the_world_and_scores_as_the_synthetic_gt(export_root):
    ds = nd.NuScenesDataset(export_root, 'v1.0-mini', 'mini_val', scale=SCALE)
    sy = scenes.SyntheticScenes('val', 1, FRAMES, 0, scale=SCALE)
    gt, world = ds.gt_json(), sy.world(0)
    assert list(gt) == [ds.meta(i)['sample_token'] for i in range(len(ds))]
    for f, (tok, entry) in enumerate(gt.items()):
        boxes = entry['boxes']  # every object of the scene, in object order, from the tables
        assert len(boxes) == len(world.labels)
        np.testing.assert_array_equal([b['translation'] for b in boxes], world.centres(f))
        np.testing.assert_allclose([b['velocity'] for b in boxes], world.velocity, atol=1e-9)
        assert [b['num_pts'] for b in boxes] == sy.pixel_counts(f).tolist()
        assert [b['detection_name'] for b in boxes] == [nm.CLASS_NAMES[c] for c in world.labels]
        assert entry['ego_translation'] == [*world.ego.xy[f], 0.0]
    # the same noisy predictions score the same against either GT (velocity and heading differ by the re-export
    # of the synthetic GT through the tilted lidar, O(1e-3))
    rng = np.random.default_rng(0)
    res_ds, res_sy = {}, {}
    for i in range(len(ds)):
        d = sy.frame_data(i)
        boxes = d['gt_boxes'] + rng.normal(0, 0.3, d['gt_boxes'].shape) * [1, 1, 1, 0, 0, 0, 1, 1, 1]
        scores = rng.uniform(0, 1, len(boxes))
        for res, tok in ((res_sy, d['sample_token']), (res_ds, ds.meta(i)['sample_token'])):
            res[tok] = nm.result_boxes(tok, boxes, scores, d['gt_labels'], d['lidar2ego'], d['ego2global'])
    m_ds = nm.evaluate(gt, {'meta': evaluate.META, 'results': res_ds})
    m_sy = nm.evaluate(scenes.gt_json(sy), {'meta': evaluate.META, 'results': res_sy})
    assert m_ds['label_aps'] == m_sy['label_aps']
    for k in ('trans_err', 'scale_err', 'orient_err', 'vel_err', 'attr_err'):
        assert m_ds['tp_errors'][k] == pytest.approx(m_sy['tp_errors'][k], abs=2e-3), k


def test_can_bus_from_ego_poses_without_the_can_files(export_root, tmp_path):
    root = tmp_path / 'nocan'
    shutil.copytree(export_root, root)
    shutil.rmtree(root / 'can_bus')
    ds = nd.NuScenesDataset(str(root), 'v1.0-mini', 'mini_train', scale=SCALE)
    sy = scenes.SyntheticScenes('train', 2, FRAMES, 0, scale=SCALE)
    assert ds.can_bus_source == ['ego_pose', 'ego_pose']
    for i in range(len(ds)):
        a, b = ds.can_bus(i), sy.frame_data(i)['can_bus']
        np.testing.assert_allclose(a[[0, 1, 2, 3, 4, 5, 6, 9, 16, 17]], b[[0, 1, 2, 3, 4, 5, 6, 9, 16, 17]], atol=1e-9)
        # finite differences of the 2 Hz poses: speed and yaw rate within the curvature of the drive
        # (one-sided at the scene ends: off by up to a·Δt/2 = 0.125 m/s)
        assert abs(a[13] - b[13]) < 0.15 + 0.02 * abs(b[13]) and abs(a[12] - b[12]) < 0.05


def test_training_gt_sets_a_nan_velocity_to_zero_and_keeps_the_box():
    boxes = torch.tensor([[1.0, 2, -1, 2, 4, 1.5, 0.3, float('nan'), float('nan')],
                          [5.0, 6, -1, 2, 4, 1.5, 0.1, 1.0, -2.0], [9.0, 9, -1, 1, 1, 1, 0.0, 3.0, 3.0]])
    sample = {'gt_boxes': boxes, 'gt_labels': torch.tensor([0, 1, 2]), 'num_pts': torch.tensor([3, 1, 0])}
    got, labels = train.training_gt(sample, 'cpu')
    assert labels.tolist() == [0, 1] and torch.equal(got[1], boxes[1])
    assert torch.equal(got[0, :7], boxes[0, :7]) and got[0, 7:].tolist() == [0.0, 0.0]
    assert torch.isnan(sample['gt_boxes'][0, 7:]).all()  # the (cached) sample itself is left as it was


#### A hand-built dataroot with values derived independently ####

T0 = 1_532_402_927_647_951                        # µs
CAM_LAG_MS = (35.5, 27.6, 43.1, 10.4, 0.5, 20.1)  # each camera fires this long before the lidar
STORED = (180, 320)                               # stored image (h, w); read at SCALE -> (90, 160)
COLOURS = [(200, 30, 30), (30, 200, 30), (30, 30, 200), (200, 200, 30), (30, 200, 200), (200, 30, 200)]
N015_LIDAR = ((0.943713, 0.0, 1.84023), (0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
                                         -0.7063073142877817))
N008_LIDAR = ((0.985793, 0.0, 1.84019), (0.706749235646644, -0.015300993788500868, 0.01739745181256607,
                                         -0.7070846669051719))
# scene name -> (log, lidar calibration, camera yaw offset, focal factor, ego p0, heading, speed, yaw rate,
# sample times s); scene-0916 is a second vehicle (the Boston lidar, cameras turned by 2 degrees)
SCENES = {'scene-0103': ('n015', N015_LIDAR, 0.0, 1.0, (600.0, 1600.0), 0.5, 9.0, 0.5, (0.0, 0.5, 2.6)),
          'scene-0916': ('n008', N008_LIDAR, 2.0, 1.02, (300.0, 900.0), -2.0, 4.0, -0.2, (0.0, 0.5))}
# instance -> (scene, category, attribute, size, frames, centre at t = 0, velocity, box (yaw, pitch), points)
INSTANCES = {
    'c2': ('scene-0916', 'vehicle.car', 'vehicle.parked', (1.9, 4.4, 1.5), (0, 1),
           (310, 905, 0.8), (0, 0, 0), (0.2, 0), 7),
    't1': ('scene-0103', 'vehicle.truck', '', (2.5, 7.0, 3.0), (0, 2),
           (590, 1610, 1.5), (2, 1, 0), (2.0, 0), 30),
    'r1': ('scene-0103', 'static_object.bicycle_rack', '', (3.0, 6.0, 2.0), (0, 1),
           (605, 1590, 1.0), (0, 0, 0), (0.3, 0), 9),
    'c1': ('scene-0103', 'vehicle.car', 'vehicle.moving', (1.9, 4.5, 1.6), (0, 1, 2),
           (610, 1605, 0.8), (3, -1, 0.4), (1.0, 0.03), 12),
    'p1': ('scene-0103', 'human.pedestrian.adult', 'pedestrian.standing', (0.7, 0.7, 1.8), (1,),
           (598, 1598, 0.9), (0, 0, 0), (-0.5, 0), 4),
    'b1': ('scene-0103', 'vehicle.bicycle', 'cycle.without_rider', (0.6, 1.7, 1.2), (0, 1),
           (606, 1591, 0.6), (0, 0, 0), (0.3, 0), 5),
    'm1': ('scene-0103', 'vehicle.motorcycle', 'cycle.with_rider', (0.8, 2.1, 1.5), (0,),
           (615, 1585, 0.7), (0, 0, 0), (-1.0, 0), 6),
    'a1': ('scene-0103', 'animal', '', (0.3, 0.6, 0.4), (0,),
           (603, 1603, 0.2), (0, 0, 0), (0.0, 0), 2),
    'f1': ('scene-0103', 'vehicle.car', 'vehicle.parked', (1.9, 4.5, 1.6), (0,),
           (660, 1640, 0.8), (0, 0, 0), (0.0, 0), 3),
    'x1': ('scene-0103', 'movable_object.barrier', '', (2.5, 0.5, 1.0), (1,),
           (596, 1606, 0.5), (0, 0, 0), (0.7, 0), 0),
    'b2': ('scene-0103', 'vehicle.bicycle', 'cycle.with_rider', (0.6, 1.7, 1.2), (1, 2),
           (612, 1598, 0.6), (1, 0.5, 0), (0.4, 0), 8),
}
# scene-0916's CAN-bus pose messages: (utime offset µs, value); scene-0103 has none (ego-pose path)
CAN_0916 = ((10_000, 1.0), (495_000, 2.0), (520_000, 3.0))


def R(q):
    """(w, x, y, z) -> rotation matrix, by scipy (independent of the project's quaternion code)."""
    return Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()


def Q(rot):
    x, y, z, w = Rotation.from_matrix(rot).as_quat()
    return [float(w), float(x), float(y), float(z)]


def ego_pose(scene, t):
    """The ego -> global pose (R, t) of a scene at time t (s): constant speed and yaw rate, a small roll/pitch."""
    _, _, _, _, p0, yaw0, v, w, _ = SCENES[scene]
    yaw = yaw0 + w * t
    rot = Rotation.from_euler('ZYX', [yaw, 0.01, -0.005]).as_matrix()
    return rot, np.array([p0[0] + v * t * math.cos(yaw0), p0[1] + v * t * math.sin(yaw0), 0.0])


def camera_calib(scene, c):
    """(R cam->ego, t, K for the stored size) of camera c in a scene's rig."""
    cam = scenes.CAMERAS[c]
    _, _, dyaw, focal, *_ = SCENES[scene]
    turn = Rotation.from_euler('z', dyaw, degrees=True).as_matrix()
    K = np.array([[cam.f * focal, 0, cam.cx], [0, cam.f * focal, cam.cy], [0, 0, 1]]) * [[0.2], [0.2], [1]]
    return turn @ R(cam.rotation), turn @ np.array(cam.translation) + [0.05 * dyaw, 0, 0], K


def box_at(inst, t):
    scene, cat, attr, size, frames, c0, v, (yaw, pitch), pts = INSTANCES[inst]
    return np.array(c0, float) + np.array(v, float) * t, Rotation.from_euler('ZY', [yaw, pitch]).as_matrix()


def jpeg(colour):
    buf = io.BytesIO()
    Image.new('RGB', STORED[::-1], colour).save(buf, 'JPEG', quality=95, subsampling=0)
    return buf.getvalue()


def build_handmade(root, edit=None):
    """Write the hand-built v1.0-mini dataroot; edit(tables) may break it first. Table order is shuffled."""
    tok = lambda *p: nd.token('hand', *p)
    T = {name: [] for name in nd.SCHEMA}
    T['category'] = [dict(token=tok('cat', n), name=n, description='') for n in nd.CATEGORIES]
    T['attribute'] = [dict(token=tok('attr', n), name=n, description='') for n in nm.ATTRIBUTE_NAMES]
    T['visibility'] = [dict(token=t, level=l, description='') for t, l in nd.VISIBILITY]
    channels = (nd.LIDAR,) + scenes.CAMERA_NAMES
    T['sensor'] = [dict(token=tok('sensor', ch), channel=ch, modality='lidar' if ch == nd.LIDAR else 'camera')
                   for ch in channels]
    images = [jpeg(c) for c in COLOURS]
    for scene, (log, lidar, _, _, _, _, _, _, times) in reversed(SCENES.items()):  # scene-0916 first in the table
        T['log'].append(dict(token=tok('log', scene), logfile=f'{log}-{scene}', vehicle=log, date_captured='',
                             location='singapore-onenorth'))
        T['calibrated_sensor'].append(dict(token=tok('cs', scene, nd.LIDAR), sensor_token=tok('sensor', nd.LIDAR),
                                           translation=list(lidar[0]), rotation=list(lidar[1]), camera_intrinsic=[]))
        for c, ch in enumerate(scenes.CAMERA_NAMES):
            rot, t, K = camera_calib(scene, c)
            T['calibrated_sensor'].append(dict(token=tok('cs', scene, ch), sensor_token=tok('sensor', ch),
                                               translation=t.tolist(), rotation=Q(rot), camera_intrinsic=K.tolist()))
        samples = [tok('sample', scene, k) for k in range(len(times))]
        T['scene'].append(dict(token=tok('scene', scene), name=scene, description='', log_token=tok('log', scene),
                               nbr_samples=len(times), first_sample_token=samples[0], last_sample_token=samples[-1]))
        for k, ts in enumerate(times):
            us = T0 + int(round(ts * 1e6))
            T['sample'].append(dict(token=samples[k], timestamp=us, scene_token=tok('scene', scene),
                                    prev=samples[k - 1] if k else '',
                                    next=samples[k + 1] if k + 1 < len(times) else ''))
            for ch in reversed(channels):  # cameras in reverse order, the lidar last
                c = scenes.CAMERA_NAMES.index(ch) if ch != nd.LIDAR else None
                t_us = us - (int(CAM_LAG_MS[c] * 1000) if c is not None else 0)
                rot, trans = ego_pose(scene, (t_us - T0) / 1e6)
                sd = tok('sd', scene, k, ch)
                T['ego_pose'].append(dict(token=sd, timestamp=t_us, translation=trans.tolist(), rotation=Q(rot)))
                fname = f'samples/{ch}/{log}__{ch}__{t_us}.' + ('pcd.bin' if c is None else 'jpg')
                T['sample_data'].append(dict(
                    token=sd, sample_token=samples[k], ego_pose_token=sd, calibrated_sensor_token=tok('cs', scene, ch),
                    timestamp=t_us, filename=fname, fileformat='pcd' if c is None else 'jpg',
                    width=0 if c is None else STORED[1], height=0 if c is None else STORED[0], is_key_frame=True,
                    prev='', next=''))
                if c is not None:
                    os.makedirs(os.path.join(root, 'samples', ch), exist_ok=True)
                    with open(os.path.join(root, fname), 'wb') as f:
                        f.write(images[c])
            # a sweep before the keyframe: no file, a wrong pose; the reader must not take it
            T['ego_pose'].append(dict(token=tok('sweep', scene, k), timestamp=us - 50_000, translation=[0, 0, 0],
                                      rotation=[1, 0, 0, 0]))
            T['sample_data'].append(dict(
                token=tok('sweep', scene, k), sample_token=samples[k], ego_pose_token=tok('sweep', scene, k),
                calibrated_sensor_token=tok('cs', scene, 'CAM_FRONT'), timestamp=us - 50_000,
                filename='sweeps/CAM_FRONT/missing.jpg', fileformat='jpg', width=STORED[1], height=STORED[0],
                is_key_frame=False, prev='', next=''))
    for inst, (scene, cat, attr, size, frames, _, _, _, pts) in INSTANCES.items():
        anns = [tok('ann', inst, k) for k in frames]
        T['instance'].append(dict(token=tok('inst', inst), category_token=tok('cat', cat), nbr_annotations=len(anns),
                                  first_annotation_token=anns[0], last_annotation_token=anns[-1]))
        for j, k in enumerate(frames):
            centre, rot = box_at(inst, SCENES[scene][-1][k])
            T['sample_annotation'].append(dict(
                token=anns[j], sample_token=tok('sample', scene, k), instance_token=tok('inst', inst),
                attribute_tokens=[tok('attr', attr)] if attr else [], visibility_token='4', translation=centre.tolist(),
                size=list(size), rotation=Q(rot), num_lidar_pts=pts, num_radar_pts=1 if pts else 0,
                prev=anns[j - 1] if j else '', next=anns[j + 1] if j + 1 < len(anns) else ''))
    T['sample'].reverse()
    T['map'] = [dict(token='map0', log_tokens=[r['token'] for r in T['log']], category='semantic_prior',
                     filename='maps/map0.png')]
    os.makedirs(os.path.join(root, 'maps'), exist_ok=True)
    Image.new('RGB', (1, 1)).save(os.path.join(root, 'maps', 'map0.png'))
    os.makedirs(os.path.join(root, 'can_bus'), exist_ok=True)
    with open(os.path.join(root, 'can_bus', 'scene-0916_pose.json'), 'w') as f:
        json.dump([{'utime': T0 + dt, 'pos': [0, 0, 0], 'orientation': [1, 0, 0, 0], 'accel': [v, v + 0.1, 9.7],
                    'rotation_rate': [0, 0, v / 10], 'vel': [v * 3, 0, 0]} for dt, v in reversed(CAN_0916)], f)
    if edit:
        edit(T)
    os.makedirs(os.path.join(root, 'v1.0-mini'), exist_ok=True)
    for name, records in T.items():
        with open(os.path.join(root, 'v1.0-mini', f'{name}.json'), 'w') as f:
            json.dump(records, f)
    return str(root)


@pytest.fixture(scope='module')
def hand_root(tmp_path_factory):
    return build_handmade(str(tmp_path_factory.mktemp('hand') / 'nuscenes'))


def frames_of(scene):
    """[(scene, k, lidar time s)] of a scene's samples."""
    return [(scene, k, t) for k, t in enumerate(SCENES[scene][-1])]


def lidar_pose(scene, t):
    """(R, t) lidar -> global at lidar time t: ego pose at t, then the scene's lidar calibration."""
    Re, te = ego_pose(scene, t)
    (tl, ql) = SCENES[scene][1]
    return Re @ R(ql), Re @ np.array(tl) + te


def test_handmade_lidar2img_takes_each_cameras_own_pose(hand_root):
    ds = nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE)
    assert [s['name'] for s in ds.scenes] == ['scene-0103', 'scene-0916'] and len(ds) == 5
    shared_err = []
    for i, (scene, k, t) in enumerate(frames_of('scene-0103') + frames_of('scene-0916')):
        l2i = ds.meta(i)['lidar2img'].numpy()
        Rl, tl = lidar_pose(scene, t)
        for c in range(6):
            Rc, tc, K = camera_calib(scene, c)
            t_cam = t - (int(CAM_LAG_MS[c] * 1000)) / 1e6
            Re, te = ego_pose(scene, t_cam)
            p_cam = np.array([1.0, 0.5, 10.0])                    # a point 10 m in front of camera c when it fires
            X = Re @ (Rc @ p_cam + tc) + te                        # ... in the global frame
            want = 0.5 * (K @ p_cam)[:2] / p_cam[2]                # its pixel in the 160x90 image
            p_l = Rl.T @ (X - tl)                                  # the same point in the lidar frame
            h = l2i[c] @ np.append(p_l, 1.0)
            np.testing.assert_allclose(h[:2] / h[2], want, atol=1e-6)
            # the bug the issue names: one ego pose (the lidar's) for every camera
            Re_l, te_l = ego_pose(scene, t)
            p_shared = Rc.T @ (Re_l.T @ (X - te_l) - tc)
            shared_err.append(np.abs(0.5 * (K @ p_shared)[:2] / p_shared[2] - want).max())
    assert max(shared_err) > 1.0, shared_err  # the data exercises it: >= 1 px off at 160 x 90


def expected_box(inst, scene, k):
    """The lidar-frame (cx, cy, cz, w, l, h, yaw, vx, vy) of an annotation, by the devkit's rules, derived here."""
    _, _, _, size, frames, _, _, _, _ = INSTANCES[inst]
    times = SCENES[scene][-1]
    t = times[k]
    centre, rot = box_at(inst, t)
    Rl, tl = lidar_pose(scene, t)
    c_l = Rl.T @ (centre - tl)
    r_l = Rl.T @ rot
    j = frames.index(k)
    lo, hi = frames[max(j - 1, 0)], frames[min(j + 1, len(frames) - 1)]
    dt = times[hi] - times[lo]
    limit = 3.0 if 0 < j < len(frames) - 1 else 1.5
    if lo == hi or dt > limit:
        v = np.full(2, np.nan)
    else:
        vg = (box_at(inst, times[hi])[0] - box_at(inst, times[lo])[0]) / dt
        v = (Rl.T @ np.array([vg[0], vg[1], 0.0]))[:2]       # z dropped before the rotation
    return [*c_l, *size, math.atan2(r_l[1, 0], r_l[0, 0]), *v]


def test_handmade_gt_boxes_yaw_velocity_and_ids(hand_root):
    ds = nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE)
    inst_order = [i for i in INSTANCES]  # the instance table order: ids rank instances within their scene
    for i, (scene, k, t) in enumerate(frames_of('scene-0103') + frames_of('scene-0916')):
        d = ds.frame_data(i)
        want = [inst for inst, v in INSTANCES.items() if v[0] == scene and k in v[4]
                and nd.CATEGORIES[v[1]] is not None]
        want_boxes = [expected_box(inst, scene, k) for inst in want]
        kept = [n for n, b in zip(want, want_boxes) if abs(b[0]) < 51.2 and abs(b[1]) < 51.2]
        assert 'f1' not in kept and ('f1' in want) == (scene == 'scene-0103' and k == 0)  # cropped at 51.2 m
        assert len(d['gt_boxes']) == len(kept)
        want_kept = np.array([b for n, b in zip(want, want_boxes) if n in kept])
        np.testing.assert_allclose(d['gt_boxes'][:, :7], want_kept[:, :7], atol=1e-9)
        # box_velocity's Δt = 1e-6·t_last - 1e-6·t_first (devkit): at t ≈ 1.5e9 s that rounds to ~2e-7 s
        np.testing.assert_allclose(d['gt_boxes'][:, 7:], want_kept[:, 7:], atol=1e-5)  # NaN where NaN
        assert d['gt_labels'].tolist() == [nm.CLASS_NAMES.index(nd.CATEGORIES[INSTANCES[n][1]]) for n in kept]
        assert d['gt_attrs'] == [INSTANCES[n][2] for n in kept]
        assert d['num_pts'].tolist() == [INSTANCES[n][8] + (1 if INSTANCES[n][8] else 0) for n in kept]
        scene_insts = [n for n in inst_order if INSTANCES[n][0] == scene]
        si = list(SCENES).index(scene)
        assert d['gt_instance_ids'].tolist() == [si * 100000 + scene_insts.index(n) for n in kept]
        assert d['timestamp'] == (T0 + int(round(t * 1e6))) / 1e6 and d['frame_idx'] == k and d['scene_idx'] == si
    # the heading is quaternion_yaw's (angle of the length axis), not yaw_pitch_roll's: they differ here
    d = ds.frame_data(0)
    r_l = lidar_pose('scene-0103', 0.0)[0].T @ box_at('c1', 0.0)[1]
    want_yaw = math.atan2(r_l[1, 0], r_l[0, 0])
    w, x, y, z = Q(r_l)
    yaw_ypr = math.atan2(2 * (w * z - x * y), 1 - 2 * (y * y + z * z))
    assert abs(d['gt_boxes'][1, 6] - want_yaw) < 1e-12 and abs(yaw_ypr - want_yaw) > 5e-5
    # velocity (checked above against expected_box, which applies the time limits): NaN for t1 at both of its
    # frames (2.6 s one-sided), c1 centred at frame 1 (2.6 s <= 3 s) but NaN at frame 2 (2.1 s > 1.5 s), p1 (once)
    v = [ds.frame_data(j)['gt_boxes'][:, 7] for j in range(3)]
    assert np.isnan(v[0][0]) and np.isfinite(v[0][1]) and np.isfinite(v[1][0]) and np.isnan(v[1][1])
    assert np.isnan(v[2]).all()


def test_handmade_images_camera_order_and_can_bus(hand_root):
    ds = nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE)
    s = ds.sample(3, normalize=False)
    img = s['img'].numpy()
    assert img.shape == (6, 3, 96, 160) and s['valid_shape'] == (90, 160) and s['img_shape'] == (96, 160)
    for c in range(6):
        assert np.abs(img[c, :, :90].reshape(3, -1).mean(1) - COLOURS[c]).max() < 3, c
        assert (img[c, :, 90:] == scenes.PAD_U8[:, None, None]).all()
    x = ds[3]['img']
    assert torch.equal(x, scenes.normalize_images(s['img'], (90, 160))) and (x[:, :, 90:] == 0).all()
    assert ds.can_bus_source == ['ego_pose', 'can_bus']
    # scene-0103: from the keyframe LIDAR_TOP ego poses (centred differences, one-sided at the ends)
    times = SCENES['scene-0103'][-1]
    poses = [ego_pose('scene-0103', t) for t in times]
    yaws = [math.atan2(r[1, 0], r[0, 0]) for r, _ in poses]
    speeds, rates = [], []
    for k in range(3):
        lo, hi = max(k - 1, 0), min(k + 1, 2)
        dt = times[hi] - times[lo]
        vel = (poses[hi][1] - poses[lo][1]) / dt
        speeds.append(vel[0] * math.cos(yaws[k]) + vel[1] * math.sin(yaws[k]))
        rates.append((yaws[hi] - yaws[lo]) / dt)
    for k in range(3):
        lo, hi = max(k - 1, 0), min(k + 1, 2)
        accel = (speeds[hi] - speeds[lo]) / (times[hi] - times[lo])
        cb = ds.can_bus(k)
        deg = math.degrees(yaws[k]) % 360
        want = [*poses[k][1], *Q(poses[k][0]), accel, speeds[k] * rates[k], 9.8, 0, 0, rates[k], speeds[k], 0, 0,
                math.radians(deg), deg]
        np.testing.assert_allclose(cb[[0, 1, 2] + list(range(7, 18))], np.array(want)[[0, 1, 2] + list(range(7, 18))],
                                   atol=1e-9)
        assert abs(abs(np.dot(cb[3:7], want[3:7])) - 1) < 1e-12  # the same rotation
    # scene-0916: the last CAN message at or before the sample (the first where none is)
    for k, v in ((0, 1.0), (1, 2.0)):
        cb = ds.can_bus(3 + k)
        np.testing.assert_allclose(cb[7:16], [v, v + 0.1, 9.7, 0, 0, v / 10, v * 3, 0, 0])


def bilinear_resize_ref(x, h, w):
    """Explicit bilinear resize of x (3, H0, W0) to (3, h, w), pixel by pixel: source centre (i + ½)·H0/h − ½,
    clamped at 0, its two neighbours (the upper one clamped to the image), no antialiasing: cv2.INTER_LINEAR."""
    _, H0, W0 = x.shape
    out = np.zeros((3, h, w))
    for i in range(h):
        sy = max((i + 0.5) * H0 / h - 0.5, 0.0)
        y0 = int(math.floor(sy))
        y1, ly = min(y0 + 1, H0 - 1), sy - y0
        for j in range(w):
            sx = max((j + 0.5) * W0 / w - 0.5, 0.0)
            x0 = int(math.floor(sx))
            x1, lx = min(x0 + 1, W0 - 1), sx - x0
            out[:, i, j] = ((1 - ly) * ((1 - lx) * x[:, y0, x0] + lx * x[:, y0, x1])
                            + ly * ((1 - lx) * x[:, y1, x0] + lx * x[:, y1, x1]))
    return out


def test_images_are_the_official_test_pipelines_decode_normalize_resize_pad(tmp_path):
    """sample(i)['img']: the JPEG as float32 RGB, normalized, resized bilinearly without antialiasing (the mean of
    each 2×2 block at 0.5), zero-padded; normalize=False the same resize of the raw values rounded to uint8 and
    padded with PAD_U8. At ratio 0.5 (scale 0.1 of the 320×180 files) and a non-integer one (scale 0.07: 112×63)."""
    root = build_handmade(str(tmp_path / 'nuscenes'))
    ds = nd.NuScenesDataset(root, 'v1.0-mini', 'mini_val', scale=SCALE)
    rng = np.random.default_rng(0)
    for c, sd in enumerate(ds.samples[3]['cams']):  # textured images in place of the flat ones
        Image.fromarray(rng.integers(0, 256, (*STORED, 3), dtype=np.uint8)).save(
            os.path.join(root, sd['filename']), 'JPEG', quality=95)
    mean, std = np.array(scenes.IMG_MEAN)[:, None, None], np.array(scenes.IMG_STD)[:, None, None]
    for scale, (h, w) in ((0.1, (90, 160)), (0.07, (63, 112))):
        ds = nd.NuScenesDataset(root, 'v1.0-mini', 'mini_val', scale=scale)
        assert ds.valid_shape == (h, w)
        img, raw = ds.sample(3)['img'].numpy(), ds.sample(3, normalize=False)['img'].numpy()
        for c in (0, 4):
            decoded = np.asarray(Image.open(os.path.join(root, ds.samples[3]['cams'][c]['filename'])).convert('RGB'))
            x = decoded.transpose(2, 0, 1).astype(np.float64)
            want = bilinear_resize_ref((x - mean) / std, h, w)
            assert np.abs(img[c, :, :h, :w] - want).max() < 2e-4, (scale, c)  # float32 source coordinates
            assert (img[c, :, h:] == 0).all() and (img[c, :, :, w:] == 0).all()
            want_u8 = np.clip(np.round(bilinear_resize_ref(x, h, w)), 0, 255)
            d = np.abs(raw[c, :, :h, :w].astype(np.float64) - want_u8)
            assert d.max() <= 1 and (d > 0).mean() < 0.01, (scale, c)   # .5 ties may round either way
            assert (raw[c, :, h:] == scenes.PAD_U8[:, None, None]).all()
        if scale == 0.1:  # the mean of each 2×2 block
            block = (x[:, 0:2, 0:2].mean((1, 2)) - mean[:, 0, 0]) / std[:, 0, 0]
            assert np.abs(img[4, :, 0, 0] - block).max() < 1e-5


def test_a_crop_cuts_the_resized_images_top_rows_and_moves_lidar2img(hand_root):
    """crop_top k: the resized image's rows k.., its lidar2img the uncropped one times scenes.crop_matrix(k)."""
    full = nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE)
    cut = nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE, crop_top=10)
    h, w = full.valid_shape
    assert cut.valid_shape == (h - 10, w) and cut.img_shape == scenes.image_sizes(SCALE, 10)[1]
    a, b = full.sample(3), cut.sample(3)
    torch.testing.assert_close(b['img'][:, :, :h - 10, :w], a['img'][:, :, 10:h, :w], rtol=0, atol=0)
    want = a['lidar2img'].numpy().copy()
    want[:, 1] -= 10 * want[:, 2]                                              # v' = v - 10: row 1 minus 10 × depth
    np.testing.assert_allclose(b['lidar2img'].numpy(), want, atol=1e-9)


def test_official_can_bus_rule_reads_the_message_after_the_sample(hand_root, tmp_path):
    """official_can_bus (for official weights): can_bus 7:16 from the first CAN pose message after the sample, the
    last one if none is later, zeros for a scene without CAN data; every other entry as the default reading."""
    ds, off = (nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE, official_can_bus=q)
               for q in (False, True))
    for i in range(5):
        a, b = ds.can_bus(i), off.can_bus(i)
        np.testing.assert_array_equal(a[:7], b[:7])
        np.testing.assert_array_equal(a[16:], b[16:])
    for i in range(3):                                        # scene-0103 has no CAN file
        assert (off.can_bus(i)[7:16] == 0).all() and (ds.can_bus(i)[7:16] != 0).any()
    for k, v in ((0, 1.0), (1, 3.0)):                         # messages at +10, +495, +520 ms; samples at 0, +500
        np.testing.assert_allclose(off.can_bus(3 + k)[7:16], [v, v + 0.1, 9.7, 0, 0, v / 10, v * 3, 0, 0])
    early = tmp_path / 'can_bus'                              # every message before the scene's last sample
    early.mkdir()
    (early / 'scene-0916_pose.json').write_text(json.dumps(
        [{'utime': T0 + dt, 'pos': [0, 0, 0], 'orientation': [1, 0, 0, 0], 'accel': [v, 0, 0], 'rotation_rate': [0, 0, 0],
          'vel': [0, 0, 0]} for dt, v in ((10_000, 1.0), (20_000, 2.0))]))
    off = nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE, can_bus_root=str(early),
                             official_can_bus=True)
    assert off.can_bus(4)[7] == 2.0 and off.can_bus(3)[7] == 1.0


def test_handmade_gt_json_drops_racked_cycles(hand_root):
    ds = nd.NuScenesDataset(hand_root, 'v1.0-mini', 'mini_val', scale=SCALE)
    gt = ds.gt_json()
    assert list(gt) == [ds.meta(i)['sample_token'] for i in range(5)]
    s0 = gt[ds.meta(0)['sample_token']]
    assert s0['ego_translation'] == ego_pose('scene-0103', 0.0)[1].tolist()
    names = [b['detection_name'] for b in s0['boxes']]
    assert names == ['truck', 'car', 'motorcycle', 'car']  # t1, c1, m1, f1: b1 is in rack r1, a1 is no class
    c1 = s0['boxes'][1]
    centre, rot = box_at('c1', 0.0)
    assert c1['translation'] == centre.tolist() and c1['rotation'] == Q(rot) and c1['size'] == [1.9, 4.5, 1.6]
    vg = (box_at('c1', 0.5)[0] - box_at('c1', 0.0)[0]) / 0.5  # global box_velocity xy, one-sided
    np.testing.assert_allclose(c1['velocity'], vg[:2], atol=1e-5)  # Δt rounding, see above
    assert c1['num_pts'] == 13 and c1['attribute_name'] == 'vehicle.moving'
    assert math.isnan(s0['boxes'][0]['velocity'][0])
    assert 'bicycle' in [nm.CLASS_NAMES[c] for c in ds.frame_data(0)['gt_labels']]  # still trained on
    # predictions: a bicycle at the rack is dropped, a car there and a bicycle elsewhere are kept
    tok = ds.meta(0)['sample_token']
    pred = lambda name, xyz: {'sample_token': tok, 'translation': xyz, 'size': [1, 1, 1], 'rotation': [1, 0, 0, 0],
                              'velocity': [0, 0], 'detection_name': name, 'detection_score': 0.5,
                              'attribute_name': ''}
    rack = box_at('r1', 0.0)[0].tolist()
    results = {'meta': evaluate.META, 'results': {tok: [pred('bicycle', rack), pred('car', rack),
                                                     pred('bicycle', [0.0, 0.0, 0.0])]}}
    kept = ds.drop_racked(results)['results'][tok]
    assert [(b['detection_name'], b['translation']) for b in kept] == [('car', rack), ('bicycle', [0.0, 0.0, 0.0])]
    # the rack rule is the devkit's points_in_box: inside the rotated box, borders included
    c, size, q = np.array(rack), (3.0, 6.0, 2.0), Q(box_at('r1', 0.0)[1])
    ax = R(q)[:, 0]
    assert nd.points_in_boxes(np.stack([c + 2.999 * ax, c + 3.001 * ax]), c, size, q).tolist() == [True, False]


#### Bad input ####


def drop_field(table, field):
    def edit(T):
        del T[table][0][field]
    return edit


def set_field(table, field, value, pick=lambda r: True):
    def edit(T):
        next(r for r in T[table] if pick(r))[field] = value
    return edit


BAD = [
    ('no such table', lambda T: T.pop('instance'), 'instance.json does not exist'),
    ('record lacks a field', drop_field('calibrated_sensor', 'translation'), r"lacks \['translation'\]"),
    ('ego pose points nowhere', set_field('sample_data', 'ego_pose_token', 'nope', lambda r: r['is_key_frame']),
     'ego_pose_token'),
    ('instance points nowhere', set_field('sample_annotation', 'instance_token', 'nope'), 'instance_token'),
    ('first sample points nowhere', set_field('scene', 'first_sample_token', 'nope'), 'first_sample_token'),
    ('calibration points nowhere', set_field('sample_data', 'calibrated_sensor_token', 'nope'),
     'calibrated_sensor_token'),
    ('a camera keyframe is missing', lambda T: T['sample_data'].remove(
        next(r for r in T['sample_data'] if r['filename'].startswith('samples/CAM_BACK/'))), 'no CAM_BACK keyframe'),
    ('a bad translation', set_field('ego_pose', 'translation', [1, 2]), 'translation must be 3'),
    ('two attributes', set_field('sample_annotation', 'attribute_tokens', ['a', 'b']), 'at most one'),
]


@pytest.mark.parametrize('what, edit, message', BAD, ids=[b[0] for b in BAD])
def test_bad_tables_raise_naming_the_field(what, edit, message, tmp_path):
    root = build_handmade(str(tmp_path / 'root'), edit)
    with pytest.raises(ValueError, match=message):
        ds = nd.NuScenesDataset(root, 'v1.0-mini', 'mini_val', scale=SCALE)
        [ds.frame_data(i) for i in range(len(ds))]


def test_bad_paths_splits_and_files(hand_root, tmp_path, call_main):
    cases = [((str(tmp_path / 'nowhere'), 'v1.0-mini', 'mini_val'), 'is not a directory'),
             ((hand_root, 'v1.0-mini2', 'mini_val'), "no train/val splits"),
             ((hand_root, 'v2.0-mini', 'mini_val'), 'version folder'),
             ((hand_root, 'v1.0-mini', 'mini_train'), 'none of the 8 scenes'),
             ((hand_root, 'v1.0-mini', 'val'), 'does not belong to version'),
             ((hand_root, 'v1.0-mini', 'minival'), 'split must be one of')]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            nd.NuScenesDataset(*args, scale=SCALE)
    root = tmp_path / 'broken'
    shutil.copytree(hand_root, root)
    (root / 'v1.0-mini' / 'sample.json').write_text('[{"token": ')
    with pytest.raises(ValueError, match='sample.json cannot be read as JSON'):
        nd.NuScenesDataset(str(root), 'v1.0-mini', 'mini_val')
    (root / 'v1.0-mini' / 'sample.json').write_text('{}')
    with pytest.raises(ValueError, match='must hold a JSON list'):
        nd.NuScenesDataset(str(root), 'v1.0-mini', 'mini_val')
    shutil.copy(os.path.join(hand_root, 'v1.0-mini', 'sample.json'), root / 'v1.0-mini' / 'sample.json')
    (root / 'can_bus' / 'scene-0916_pose.json').write_text('[{"utime": 1}]')
    with pytest.raises(ValueError, match='CAN-bus file .*scene-0916_pose.json is malformed'):
        nd.NuScenesDataset(str(root), 'v1.0-mini', 'mini_val')
    shutil.rmtree(root / 'can_bus')
    image = next((root / 'samples' / 'CAM_FRONT').iterdir())
    image.unlink()
    with pytest.raises(ValueError, match=f'image {root}/samples/CAM_FRONT/.* does not exist'):
        nd.NuScenesDataset(str(root), 'v1.0-mini', 'mini_val')
    # the CLIs: one line on stderr, exit 2, nothing written
    rc, out, err = call_main(nd.main, str(root), '--split', 'mini_val')
    assert rc == 2 and not out and err.count('\n') == 1 and 'does not exist' in err
    rc, out, err = call_main(train.main, '--smoke', '--dataroot', str(root), '--out', str(tmp_path / 'run'))
    assert rc == 2 and err.count('\n') == 1 and 'none of the 8 scenes' in err and not (tmp_path / 'run').exists()
    rc, _, err = call_main(nd.main, hand_root, '--export-synthetic')
    assert rc == 2 and 'not an empty directory' in err
    rc, _, err = call_main(nd.main, str(tmp_path / 'exp'), '--export-synthetic', '--train-scenes', '9')
    assert rc == 2 and 'train_scenes must be an int in [0, 8]' in err and not (tmp_path / 'exp').exists()


def test_cli_summary_and_example(hand_root, call_main):
    rc, out, _ = call_main(nd.main, hand_root, '--split', 'mini_val', '--scale', str(SCALE))
    s = json.loads(out)
    assert rc == 0 and s['samples'] == 5 and s['scenes'] == ['scene-0103', 'scene-0916']
    assert s['gt_per_class']['car'] == 5 and s['gt_per_class']['bicycle'] == 4
    assert s['image_size']['padded'] == [96, 160]
    assert s['can_bus_source'] == {'can_bus': 1, 'ego_pose': 1}
    rc, out, _ = call_main(nd.main, hand_root, '--split', 'mini_val', '--example', '--index', '1', '--scale', '0.1')
    assert rc == 0 and 'img: (6, 3, 96, 160)' in out and 'gt_boxes:' in out and 'can_bus:' in out


#### train.py on a dataroot ####


def test_train_and_eval_only_on_a_dataroot(export_root, tmp_path, call_main):
    out = tmp_path / 'run'
    rc, _, err = call_main(train.main, '--smoke', '--baseline', '--dataroot', export_root, '--version', 'v1.0-mini',
                           '--steps', '2', '--out', str(out), '--no-viz', '--threads=1')
    assert rc == 0, err
    val = nd.NuScenesDataset(export_root, 'v1.0-mini', 'mini_val', scale=SCALE)
    results = json.loads((out / 'results_val.json').read_text())
    assert list(results['results']) == [val.meta(i)['sample_token'] for i in range(len(val))]
    gt = json.loads((out / 'gt_val.json').read_text())
    assert gt == json.loads(json.dumps(val.gt_json()))
    metrics = json.loads((out / 'metrics_val.json').read_text())
    assert metrics['nd_score'] == nm.evaluate(gt, results)['nd_score']
    assert 'train data: ' in (out / 'log.txt').read_text()
    rc, _, err = call_main(train.main, '--eval-only', '--ckpt', str(out / 'checkpoint.pt'), '--dataroot', export_root,
                           '--out', str(tmp_path / 'eval'))
    assert rc == 0, err
    again = json.loads((tmp_path / 'eval' / 'results_val.json').read_text())
    assert again == results  # the same checkpoint on the same dataroot


#### The devkit (optional) ####

DEVKIT_ADAPTER = r'''
import json, sys
import numpy as np
from pyquaternion import Quaternion
from nuscenes.nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.common.utils import quaternion_yaw
from nuscenes.eval.detection.evaluate import DetectionEval
from nuscenes.eval.detection.utils import category_to_detection_name
from nuscenes.utils.splits import create_splits_scenes

args = json.loads(sys.argv[1])
nusc = NuScenes(version=args['version'], dataroot=args['dataroot'], verbose=False)
splits = create_splits_scenes()
out = {'splits': {k: splits[k] for k in ('mini_train', 'mini_val', 'train', 'val')}, 'boxes': {}}
for sample in nusc.sample:
    sd = nusc.get('sample_data', sample['data']['LIDAR_TOP'])
    cs, pose = nusc.get('calibrated_sensor', sd['calibrated_sensor_token']), nusc.get('ego_pose', sd['ego_pose_token'])
    rows = []
    for box in nusc.get_sample_data(sd['token'])[1]:
        name = category_to_detection_name(box.name)
        if name is not None:
            v = np.array([*nusc.box_velocity(box.token)[:2], 0.0])
            v = Quaternion(cs['rotation']).inverse.rotate(Quaternion(pose['rotation']).inverse.rotate(v))
            rows.append([*box.center, *box.wlh, quaternion_yaw(box.orientation), v[0], v[1], name])
    out['boxes'][sample['token']] = rows
ev = DetectionEval(nusc, config_factory('detection_cvpr_2019'), args['results'], eval_set='mini_val',
                   output_dir=args['out_dir'], verbose=False)
out['metrics'] = ev.evaluate()[0].serialize()
json.dump(out, open(args['out'], 'w'))
'''


def noisy_results(ds, seed=0):
    """Predictions: the GT of each sample with noise, a few false positives, the dataroot's tokens."""
    rng, res = np.random.default_rng(seed), {}
    for i in range(len(ds)):
        d = ds.frame_data(i)
        boxes = np.nan_to_num(d['gt_boxes']) + rng.normal(0, 0.4, d['gt_boxes'].shape) * [1, 1, 0.2, 0, 0, 0, 1, 1, 1]
        res[d['sample_token']] = nm.result_boxes(d['sample_token'], boxes, rng.uniform(0.05, 1, len(boxes)),
                                                 d['gt_labels'], d['lidar2ego'], d['ego2global'])
    return {'meta': evaluate.META, 'results': res}


@pytest.mark.skipif(not os.environ.get('DEVKIT_PYTHON'), reason='DEVKIT_PYTHON (a nuscenes-devkit venv) not set')
@pytest.mark.parametrize('which', ['export', 'handmade'])
def test_devkit_loads_and_evaluates_the_dataroot(which, export_root, hand_root, tmp_path):
    root = export_root if which == 'export' else hand_root
    splits = ('mini_train', 'mini_val') if which == 'export' else ('mini_val',)
    val = nd.NuScenesDataset(root, 'v1.0-mini', 'mini_val', scale=SCALE)
    results = noisy_results(val)
    if which == 'handmade':  # a predicted bicycle in the rack: the devkit drops it
        tok = val.meta(0)['sample_token']
        results['results'][tok].append({**results['results'][tok][0], 'detection_name': 'bicycle',
                                        'attribute_name': 'cycle.without_rider',
                                        'translation': box_at('r1', 0.0)[0].tolist(), 'detection_score': 0.99})
    (tmp_path / 'results.json').write_text(json.dumps(results))
    args = {'version': 'v1.0-mini', 'dataroot': root, 'results': str(tmp_path / 'results.json'),
            'out_dir': str(tmp_path), 'out': str(tmp_path / 'devkit.json')}
    subprocess.run([os.environ['DEVKIT_PYTHON'], '-c', DEVKIT_ADAPTER, json.dumps(args)], check=True, cwd=tmp_path)
    ref = json.loads((tmp_path / 'devkit.json').read_text())
    assert {k: tuple(v) for k, v in ref['splits'].items()} == nd.SPLITS
    worst = 0.0
    for split in splits:
        ds = nd.NuScenesDataset(root, 'v1.0-mini', split, scale=SCALE)
        for i in range(len(ds)):
            d = ds.frame_data(i)
            rows = [r for r in ref['boxes'][d['sample_token']] if abs(r[0]) < 51.2 and abs(r[1]) < 51.2]
            assert [nm.CLASS_NAMES[c] for c in d['gt_labels']] == [r[9] for r in rows]
            diff = d['gt_boxes'] - np.array([r[:9] for r in rows], float).reshape(-1, 9)
            diff[:, 6] = (diff[:, 6] + np.pi) % (2 * np.pi) - np.pi
            assert np.array_equal(np.isnan(diff), np.isnan(d['gt_boxes']))
            worst = max(worst, float(np.nanmax(np.abs(diff), initial=0.0)))
    assert worst < 1e-9, worst
    ours = nm.evaluate(val.gt_json(), val.drop_racked(results))
    assert 0 < ref['metrics']['mean_ap'] < 1
    if which == 'handmade':  # the rack rule matters here: without dropping the racked prediction, numbers differ
        assert nm.evaluate(val.gt_json(), results)['mean_ap'] != pytest.approx(ref['metrics']['mean_ap'], abs=1e-6)
    for key in ('mean_ap', 'nd_score'):
        assert ours[key] == pytest.approx(ref['metrics'][key], abs=1e-9), key
    for k, v in ref['metrics']['tp_errors'].items():
        assert ours['tp_errors'][k] == pytest.approx(v, abs=1e-9, nan_ok=True), k
