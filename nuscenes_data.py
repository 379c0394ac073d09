"""Real nuScenes data: read a nuScenes dataroot as samples of the synthetic world's shape, and write the
synthetic world as a nuScenes dataroot.

    python nuscenes_data.py DATAROOT --version v1.0-mini --split mini_val     # summary of a split
    python nuscenes_data.py DATAROOT --split mini_val --example --index 3     # one sample in full
    python nuscenes_data.py DIR --export-synthetic --version v1.0-mini          # the synthetic world as a dataroot

`NuScenesDataset(dataroot, version, split, scale=0.3)` gives `ds[i]`, `ds.sample(i, normalize=False)`,
`ds.meta(i)` and `ds.frame_data(i)` with exactly the keys, dtypes, shapes and conventions of
scenes.SyntheticScenes (see scenes.py), so train.py, the model and the evaluator take either. `ds.gt_json()`
is the evaluator's GT file written from the tables. Only the standard library, numpy, Pillow and torch are
used: the nuScenes devkit is not needed at run time.

The dataroot (nuScenes v1.0 schema): DATAROOT/VERSION/<table>.json, one JSON list of records per table, each
with a unique `token`; a field ending in `_token` (or prev / next) holds the token of another record, '' for
none. Timestamps are integer microseconds. Camera images are DATAROOT/<sample_data.filename> (JPEG).
`SCHEMA` lists the fields of every table; the reader reads 11 of them (`READ_TABLES`) and requires their
fields, the exporter writes all 13 that the devkit's loader opens. How the tables link:
    scene.first_sample_token -> sample -> sample.next ... ''          the keyframes of a scene, in time order
    sample_data (is_key_frame) -> .sample_token, -> calibrated_sensor -> sensor.channel   one per channel
    sample_data -> ego_pose (ego -> global at that sample_data's own timestamp)
    calibrated_sensor: sensor -> ego (translation, rotation, camera_intrinsic for width x height), per log
    sample_annotation -> .sample_token, -> instance -> category; .prev / .next chain one instance in time

How a sample is built (what BEVFormer's converter and dataset do, with the devkit's conventions):
- Samples: the keyframes of the split's scenes, scenes in the order of the split's scene list (`SPLITS`,
  the devkit's utils/splits.py), samples in time order. Sweeps (non-keyframe sample_data) are not samples.
- lidar2img, one pose per sensor: the six cameras and the lidar fire at different times (up to ~45 ms
  apart, ~0.4 m of ego motion at 9 m/s), each sample_data with its own ego pose. For camera c:
      lidar2cam_c = T_cam2ego_c⁻¹ · T_ego2global(t_c)⁻¹ · T_ego2global(t_lidar) · T_lidar2ego
  (lidar -> ego at the lidar's time -> global -> ego at the camera's time -> camera), lidar2img_c =
  diag(sx, sy, 1, 1)·K4_c·lidar2cam_c with K4_c from camera_intrinsic and (sx, sy) the resize of that
  image. One shared ego pose would drop the middle factor: a bug the synthetic world (one timestamp for all
  sensors) cannot show, which the tests show on a hand-built dataroot.
- GT boxes: every annotation of the sample whose category maps to a detection class (`CATEGORIES`, the
  devkit's category_to_detection_name), moved into the LIDAR_TOP frame with the ego pose and calibration of
  the sample's LIDAR_TOP sample_data (as the devkit's get_sample_data), as (cx, cy, cz, w, l, h, yaw, vx, vy):
  yaw = the devkit's quaternion_yaw of the box's lidar-frame rotation (the angle of its length axis). Not
  pyquaternion's yaw_pitch_roll, which BEVFormer's converter takes and which differs once the box is tilted
  in the lidar frame (every real lidar is tilted: ~2e-4 rad for the Singapore car, ~6e-4 for the Boston one,
  for level boxes; more with ego roll / pitch). Then the pc_range crop of SyntheticScenes
  (|x|, |y| < 51.2 m, strict).
- Velocity: the devkit's box_velocity: the centred difference of the instance's previous and next
  annotations ((next - prev) / Δt of their samples' timestamps; one-sided at a track end, NaN for an
  instance annotated once, NaN when Δt > 1.5 s one-sided or > 3 s centred), global frame; its xy, with z set
  to 0, rotated into lidar axes (as the converter does). NaN stays NaN here; train.training_gt sets a NaN GT
  velocity to 0 (BEVFormer's rule), so the box keeps its position, size and heading supervision.
- num_pts = num_lidar_pts + num_radar_pts; attribute: its name or '' (at most one per annotation);
  gt_instance_ids = scene_idx·100000 + the instance's rank in the instance table among the scene's;
  scene_description = the scene's own description (nuScenes writes e.g. 'Parked cars, peds, turn right').
- can_bus (18,): built as scenes.can_bus_vector builds it, [0:7] = the LIDAR_TOP ego pose (translation,
  rotation as stored), [16:18] its heading. Entries 7-15 (acceleration, rotation rate, velocity in the ego
  frame) come from the CAN-bus expansion where present (DATAROOT/can_bus or a can_bus folder beside
  DATAROOT, file <scene name>_pose.json): the last pose message at or before the sample (the first if none).
  Otherwise they are derived from the keyframe ego poses of the scene: forward speed and yaw rate by centred
  differences, acceleration by the centred difference of the speeds (one-sided at the ends; 0 in a
  one-sample scene). `ds.can_bus_source[scene_idx]` says which ('can_bus' or 'ego_pose').
  official_can_bus=True (train.py sets it for an official checkpoint) reads them as BEVFormer's converter does, for
  the official weights: the first pose message after the sample (the last one if none is later), and zeros
  for a scene without CAN data.
- Images (`images`): as the official test pipeline makes them: the JPEG decoded by Pillow to float32 RGB,
  normalized, resized to (h, w) = scenes.image_sizes(scale) (BEVFormer's int(900·s) x int(1600·s) of a
  nuScenes image) where its size differs, bilinearly without antialiasing (mmcv.imresize, cv2.INTER_LINEAR),
  its intrinsics scaled alike (sx = w / width, sy = h / height: s itself for nuScenes' 1600x900; BEVFormer
  also ignores the quarter-pixel offset of a resize), with crop_top the top rows cut after the resize (lidar2img
  times scenes.crop_matrix), then zero-padded to (H, W). The training cache takes
  the same resize of the raw values, rounded to uint8. A dataroot written at scale s (the export) holds
  images of that size with matching intrinsics, so reading it at the same scale resizes nothing.
- GT JSON (`gt_json`, the evaluator's input): from the tables as they are (global translation, size,
  rotation, box_velocity xy, num_pts, no pc_range crop), as the devkit's load_gt, with its bike-rack rule:
  a bicycle or motorcycle whose centre lies in a static_object.bicycle_rack box of the sample is not GT.
  The devkit drops such predictions too; `drop_racked` does that to a results dict, so the project's
  evaluator then gives the devkit's numbers.

Bad input (a missing dataroot, version folder, table, image or field, a malformed table, a token that points
nowhere, a split with none of its scenes in the dataroot) raises ValueError naming the path, table, token
or field; the CLIs print that one line and exit 2, writing nothing.

Shape legend: N cameras = 6 (FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT, BACK_RIGHT); (h, w) the
resized image, (H, W) the padded size (multiple of 32); G the GT boxes of a sample; M the objects of a
synthetic scene. Transforms are 4x4 matrices named A2B (maps A to B); quaternions (w, x, y, z).
"""
import hashlib
import json
import math
import os
import shutil
import sys

import numpy as np
import torch
import torch.nn.functional as F
from PIL import Image

import scenes
from nuscenes_metrics import (ATTRIBUTE_NAMES, CLASS_NAMES, boxes_from_global, matrix_to_quat, quat_to_matrix,
                              quaternion_yaw, transform_matrix, yaw_to_quat)
from utils import PC_RANGE, Parser, write_atomic

#### Splits (the devkit's utils/splits.py): scene names, as ranges of scene numbers ####

_TRAIN = ('1-2 4-11 19-34 41-76 120-135 138-139 149-152 154-155 157-168 170-185 187-188 190-196 199-200 202-204 '
          '206-214 218-220 222 224-264 283-306 315-318 321 323-324 328 347-386 388-403 405-408 410-459 461-465 '
          '467-469 471-472 474-480 499-502 504-515 517-518 525-539 541-546 566 568 570-578 580 582-600 639-679 '
          '681 683-689 695-698 700-701 703-719 726-728 730-731 733-741 744 746-747 749-752 757-765 767-769 '
          '786-787 789-792 803-806 808-813 815-817 819-822 847-856 858 860-866 868-873 875-878 880 882-903 945 '
          '947 949 952-953 955-961 975-984 988-992 994-1025 1044-1058 1074-1102 1104-1110')
_VAL = ('3 12-18 35-36 38-39 92-110 221 268-278 329-332 344-346 519-524 552-565 625-627 629-630 632-638 770-771 '
        '775 777-778 780-784 794-800 802 904-917 919-931 962-963 966-969 971-972 1059-1073')


def _scene_names(ranges):
    """'1-3 7' -> ('scene-0001', 'scene-0002', 'scene-0003', 'scene-0007')."""
    out = []
    for part in ranges.split():
        lo, _, hi = part.partition('-')
        out += [f'scene-{n:04d}' for n in range(int(lo), int(hi or lo) + 1)]
    return tuple(out)


SPLITS = {
    'mini_train': tuple(f'scene-{n}' for n in ('0061', '0553', '0655', '0757', '0796', '1077', '1094', '1100')),
    'mini_val': ('scene-0103', 'scene-0916'),
    'train': _scene_names(_TRAIN),  # 700 names, sorted (the union of train_detect and train_track)
    'val': _scene_names(_VAL),      # 150 names, sorted
}
# The (train, val) splits of each version; the devkit's evaluation accepts mini_* only for a version
# ending in 'mini' and train / val only for one ending in 'trainval'.
VERSION_SPLITS = {'mini': ('mini_train', 'mini_val'), 'trainval': ('train', 'val')}


def version_splits(version):
    """The (train, val) split names of a version: ('mini_train', 'mini_val') for v1.0-mini, ('train', 'val')
    for v1.0-trainval."""
    if not isinstance(version, str):
        raise TypeError(f'version must be a str, got {type(version).__name__}')
    for end, pair in VERSION_SPLITS.items():
        if version.endswith(end):
            return pair
    raise ValueError(f"version {version!r} has no train/val splits (it must end in 'mini' or 'trainval')")


#### Categories (the devkit's category_to_detection_name) ####

# The 23 general categories of nuScenes v1.0 -> detection class, or None (not GT).
CATEGORIES = {
    'animal': None,
    'human.pedestrian.adult': 'pedestrian', 'human.pedestrian.child': 'pedestrian',
    'human.pedestrian.construction_worker': 'pedestrian', 'human.pedestrian.personal_mobility': None,
    'human.pedestrian.police_officer': 'pedestrian', 'human.pedestrian.stroller': None,
    'human.pedestrian.wheelchair': None,
    'movable_object.barrier': 'barrier', 'movable_object.debris': None, 'movable_object.pushable_pullable': None,
    'movable_object.trafficcone': 'traffic_cone',
    'static_object.bicycle_rack': None,
    'vehicle.bicycle': 'bicycle', 'vehicle.bus.bendy': 'bus', 'vehicle.bus.rigid': 'bus', 'vehicle.car': 'car',
    'vehicle.construction': 'construction_vehicle', 'vehicle.emergency.ambulance': None,
    'vehicle.emergency.police': None, 'vehicle.motorcycle': 'motorcycle', 'vehicle.trailer': 'trailer',
    'vehicle.truck': 'truck',
}
BICYCLE_RACK = 'static_object.bicycle_rack'
RACKED_CLASSES = ('bicycle', 'motorcycle')
# The category the export writes for each synthetic class.
EXPORT_CATEGORY = {'car': 'vehicle.car', 'truck': 'vehicle.truck', 'construction_vehicle': 'vehicle.construction',
                   'bus': 'vehicle.bus.rigid', 'trailer': 'vehicle.trailer', 'barrier': 'movable_object.barrier',
                   'motorcycle': 'vehicle.motorcycle', 'bicycle': 'vehicle.bicycle',
                   'pedestrian': 'human.pedestrian.adult', 'traffic_cone': 'movable_object.trafficcone'}
LIDAR = 'LIDAR_TOP'
CAMERA_NAMES = scenes.CAMERA_NAMES

#### Tables: the schema, loading, links ####

SCHEMA = {
    'attribute': ('token', 'name', 'description'),
    'calibrated_sensor': ('token', 'sensor_token', 'translation', 'rotation', 'camera_intrinsic'),
    'category': ('token', 'name', 'description'),
    'ego_pose': ('token', 'timestamp', 'translation', 'rotation'),
    'instance': ('token', 'category_token', 'nbr_annotations', 'first_annotation_token', 'last_annotation_token'),
    'log': ('token', 'logfile', 'vehicle', 'date_captured', 'location'),
    'map': ('token', 'log_tokens', 'category', 'filename'),
    'sample': ('token', 'timestamp', 'scene_token', 'prev', 'next'),
    'sample_annotation': ('token', 'sample_token', 'instance_token', 'attribute_tokens', 'visibility_token',
                          'translation', 'size', 'rotation', 'num_lidar_pts', 'num_radar_pts', 'prev', 'next'),
    'sample_data': ('token', 'sample_token', 'ego_pose_token', 'calibrated_sensor_token', 'timestamp', 'filename',
                    'fileformat', 'width', 'height', 'is_key_frame', 'prev', 'next'),
    'scene': ('token', 'name', 'description', 'log_token', 'nbr_samples', 'first_sample_token', 'last_sample_token'),
    'sensor': ('token', 'channel', 'modality'),
    'visibility': ('token', 'level', 'description'),
}
READ_TABLES = ('scene', 'sample', 'sample_data', 'sample_annotation', 'instance', 'category', 'attribute',
               'calibrated_sensor', 'ego_pose', 'sensor', 'log')
VISIBILITY = (('1', 'v0-40'), ('2', 'v40-60'), ('3', 'v60-80'), ('4', 'v80-100'))
BOX_VELOCITY_MAX_DT = 1.5  # s, the devkit's box_velocity max_time_diff (doubled for a centred difference)

_TABLE_CACHE = {}  # (dataroot, version, file stamps) -> Tables: a train and a val split share one load


class Tables:
    """The read tables of one dataroot version: `rows[table]` is {token: record} in table order."""

    def __init__(self, dataroot, version):
        self.dataroot, self.version, self.rows = dataroot, version, {}
        for name in READ_TABLES:
            path = os.path.join(dataroot, version, f'{name}.json')
            try:
                with open(path, encoding='utf-8') as f:
                    records = json.load(f)
            except FileNotFoundError:
                raise ValueError(f'table {path} does not exist') from None
            except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
                raise ValueError(f'table {path} cannot be read as JSON ({str(e).splitlines()[0][:120]})') from None
            if not isinstance(records, list):
                raise ValueError(f'table {path} must hold a JSON list of records, got {type(records).__name__}')
            need, rows = set(SCHEMA[name]), {}
            for k, r in enumerate(records):
                if not isinstance(r, dict) or not need <= r.keys():
                    missing = sorted(need - set(r)) if isinstance(r, dict) else 'every field'
                    raise ValueError(f'table {path}: record {k} lacks {missing}')
                if not isinstance(r['token'], str) or r['token'] in rows:
                    raise ValueError(f'table {path}: record {k} has a non-string or repeated token {r["token"]!r}')
                rows[r['token']] = r
            self.rows[name] = rows

    def get(self, table, token, where):
        """The record of `table` with this token; ValueError naming `where` (the record and field holding it)."""
        rec = self.rows[table].get(token) if isinstance(token, str) else None
        if rec is None:
            raise ValueError(f'{where} = {token!r} points nowhere (no such {table} token in '
                             f'{os.path.join(self.dataroot, self.version, table + ".json")})')
        return rec


def load_tables(dataroot, version):
    """Tables of DATAROOT/VERSION (cached while the table files are unchanged); ValueError on bad input."""
    if not isinstance(dataroot, (str, os.PathLike)) or not isinstance(version, str):
        raise TypeError('dataroot must be a path and version a str')
    dataroot = os.fspath(dataroot)
    if not os.path.isdir(dataroot):
        raise ValueError(f'dataroot {dataroot} is not a directory')
    if not version or os.sep in version or not os.path.isdir(os.path.join(dataroot, version)):
        raise ValueError(f'version folder {os.path.join(dataroot, version)} does not exist')
    stamps = []
    for name in READ_TABLES:
        try:
            st = os.stat(os.path.join(dataroot, version, f'{name}.json'))
            stamps.append((st.st_mtime_ns, st.st_size))
        except OSError:
            stamps.append(None)
    key = (os.path.abspath(dataroot), version, tuple(stamps))
    if key not in _TABLE_CACHE:
        _TABLE_CACHE.clear()  # keep one dataroot's tables at most
        _TABLE_CACHE[key] = Tables(dataroot, version)
    return _TABLE_CACHE[key]


def _vector(rec, field, shape, where):
    """rec[field] as a float64 array of `shape`, finite; ValueError naming where.field otherwise."""
    try:
        v = np.asarray(rec[field], np.float64)
    except (TypeError, ValueError):
        v = None
    if v is None or v.shape != shape or not np.isfinite(v).all():
        raise ValueError(f'{where}.{field} must be {"x".join(map(str, shape))} finite numbers, got {rec[field]!r}')
    return v


def _pose(rec, where):
    """(4, 4) transform of a calibrated_sensor or ego_pose record (sensor->ego or ego->global)."""
    t, q = _vector(rec, 'translation', (3,), where), _vector(rec, 'rotation', (4,), where)
    if not np.linalg.norm(q) > 0:
        raise ValueError(f'{where}.rotation must be a non-zero quaternion, got {rec["rotation"]!r}')
    return transform_matrix(t, q)


def relative_pose(a2g, b2g):
    """inv(a2g) @ b2g (frame b -> frame a through the global frame), from the difference of the translations,
    so equal poses give exactly the identity (global coordinates reach 1e3-1e4 m)."""
    out = np.eye(4)
    Ra = a2g[:3, :3]
    out[:3, :3] = Ra.T @ b2g[:3, :3]
    out[:3, 3] = Ra.T @ (b2g[:3, 3] - a2g[:3, 3])
    return out


def rigid_inverse(T):
    """inv of a rigid transform [R t; 0 1] = [Rᵀ -Rᵀt; 0 1]."""
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def points_in_boxes(points, centre, size, rotation):
    """(P, 3) global points -> (P,) bool: inside (borders included) the box of centre (3,), size (w, l, h),
    rotation (4,) (the devkit's points_in_box: length along the box's x, width along y)."""
    local = (np.asarray(points, np.float64).reshape(-1, 3) - centre) @ quat_to_matrix(rotation)
    half = np.array([size[1], size[0], size[2]]) / 2
    return (np.abs(local) <= half).all(1)


#### The reader ####


def _check_split(split, version):
    if split not in SPLITS:
        raise ValueError(f'split must be one of {tuple(SPLITS)}, got {split!r}')
    if split not in version_splits(version):
        raise ValueError(f'split {split!r} does not belong to version {version!r} '
                         f'(its splits: {", ".join(version_splits(version))})')


class NuScenesDataset(torch.utils.data.Dataset):
    """The keyframe samples of one split of a nuScenes dataroot (see the module docstring).

    dataroot: the folder holding VERSION/ and samples/; version: 'v1.0-mini', 'v1.0-trainval' (any name ending
    in 'mini' or 'trainval'); split: one of the version's (mini_train, mini_val / train, val); scale, crop_top: the
    image size = 1600x900 x scale less crop_top rows at the top, as SyntheticScenes; can_bus_root: the CAN-bus
    folder (None: DATAROOT/can_bus or a can_bus folder beside DATAROOT if one exists; '': never read CAN data).
    """

    def __init__(self, dataroot, version='v1.0-mini', split='mini_train', *, scale=scenes.DEFAULT_SCALE,
                 crop_top=0, can_bus_root=None, official_can_bus=False):
        _check_split(split, version)
        self.official_can_bus = official_can_bus
        (self.h, self.w), (self.H, self.W) = scenes.image_sizes(scale, crop_top)
        self.scale, self.crop_top, self.split, self.version = scale, crop_top, split, version
        self.img_shape, self.valid_shape = (self.H, self.W), (self.h, self.w)
        self.tables = tb = load_tables(dataroot, version)
        self.dataroot = tb.dataroot
        by_name = {}
        for rec in tb.rows['scene'].values():
            by_name.setdefault(rec['name'], rec)
        self.scenes = [by_name[n] for n in SPLITS[split] if n in by_name]
        if not self.scenes:
            raise ValueError(f'dataroot {self.dataroot} ({version}) holds none of the {len(SPLITS[split])} scenes '
                             f'of split {split!r} (e.g. {SPLITS[split][0]})')
        keyframes, self.anns = {}, {}  # sample token -> {channel: sample_data}; -> [annotation] in table order
        for sd in tb.rows['sample_data'].values():
            if sd['is_key_frame']:
                where = f'sample_data {sd["token"]}'
                cs = tb.get('calibrated_sensor', sd['calibrated_sensor_token'], f'{where}.calibrated_sensor_token')
                sensor = tb.get('sensor', cs['sensor_token'], f'calibrated_sensor {cs["token"]}.sensor_token')
                channel = sensor['channel']
                keyframes.setdefault(sd['sample_token'], {})[channel] = sd
        for ann in tb.rows['sample_annotation'].values():
            self.anns.setdefault(ann['sample_token'], []).append(ann)
        inst_rank = {tok: k for k, tok in enumerate(tb.rows['instance'])}
        self.samples, self.instance_ids, self.can_bus_source, self._can = [], {}, [], []
        for si, scene in enumerate(self.scenes):
            tb.get('log', scene['log_token'], f'scene {scene["name"]}.log_token')
            token, where, chain = scene['first_sample_token'], f'scene {scene["name"]}.first_sample_token', []
            while token != '':
                rec = tb.get('sample', token, where)
                if rec['scene_token'] != scene['token'] or len(chain) > len(tb.rows['sample']):
                    raise ValueError(f'{where} = {token!r} leads to a sample of another scene (or a cycle)')
                chain.append(rec)
                token, where = rec['next'], f'sample {rec["token"]}.next'
            instances = set()
            for frame, rec in enumerate(chain):
                data = keyframes.get(rec['token'], {})
                for ch in (LIDAR,) + CAMERA_NAMES:
                    if ch not in data:
                        raise ValueError(f'sample {rec["token"]} (scene {scene["name"]}) has no {ch} keyframe '
                                         f'sample_data')
                    sd, w = data[ch], f'sample_data {data[ch]["token"]}'
                    tb.get('ego_pose', sd['ego_pose_token'], f'{w}.ego_pose_token')
                    if ch != LIDAR:
                        path = os.path.join(self.dataroot, sd['filename'])
                        if not os.path.isfile(path):
                            raise ValueError(f'image {path} ({w}.filename) does not exist')
                for ann in self.anns.get(rec['token'], []):
                    self._annotation(ann)
                    instances.add(ann['instance_token'])
                self.samples.append({'record': rec, 'scene_idx': si, 'frame_idx': frame, 'chain': chain,
                                     'lidar': data[LIDAR], 'cams': [data[c] for c in CAMERA_NAMES]})
            for k, t in enumerate(sorted(instances, key=inst_rank.__getitem__)):  # in instance-table order
                self.instance_ids[t] = si * 100000 + k
            messages = self._can_messages(scene['name'], can_bus_root)
            self._can.append(messages)
            self.can_bus_source.append('ego_pose' if messages is None else 'can_bus')
        self._sample_index = {s['record']['token']: k for k, s in enumerate(self.samples)}

    # ---- tables -> values ----

    def _annotation(self, ann):
        """Checks one annotation's links -> (detection class or None, category name, attribute name or '')."""
        tb, where = self.tables, f'sample_annotation {ann["token"]}'
        inst = tb.get('instance', ann['instance_token'], f'{where}.instance_token')
        cat = tb.get('category', inst['category_token'], f'instance {inst["token"]}.category_token')['name']
        for key in ('prev', 'next'):
            if ann[key] != '':
                tb.get('sample_annotation', ann[key], f'{where}.{key}')
        attrs = ann['attribute_tokens']
        if not isinstance(attrs, list) or len(attrs) > 1:
            raise ValueError(f'{where}.attribute_tokens must be a list of at most one token, got {attrs!r}')
        attr = tb.get('attribute', attrs[0], f'{where}.attribute_tokens')['name'] if attrs else ''
        return CATEGORIES.get(cat), cat, attr

    def box_velocity(self, ann):
        """The devkit's box_velocity (3,) of an annotation, global frame, m/s (NaN where it gives NaN)."""
        tb = self.tables
        has_prev, has_next = ann['prev'] != '', ann['next'] != ''
        if not (has_prev or has_next):
            return np.full(3, np.nan)
        first = tb.rows['sample_annotation'][ann['prev']] if has_prev else ann
        last = tb.rows['sample_annotation'][ann['next']] if has_next else ann
        where = f'sample_annotation {ann["token"]}'
        t = [1e-6 * tb.get('sample', a['sample_token'], f'sample_annotation {a["token"]}.sample_token')['timestamp']
             for a in (first, last)]  # seconds, rounded as the devkit rounds them
        dt = t[1] - t[0]
        if dt > BOX_VELOCITY_MAX_DT * (2 if has_prev and has_next else 1):
            return np.full(3, np.nan)
        if not dt > 0:
            raise ValueError(f'{where}: its prev/next annotations are not later in time than each other')
        return (_vector(last, 'translation', (3,), 'sample_annotation') -
                _vector(first, 'translation', (3,), 'sample_annotation')) / dt

    def _sensor(self, sd):
        """(sensor->ego, ego->global at the sample_data's own time, its calibrated_sensor and ego_pose records)."""
        tb, where = self.tables, f'sample_data {sd["token"]}'
        cs = tb.get('calibrated_sensor', sd['calibrated_sensor_token'], f'{where}.calibrated_sensor_token')
        pose = tb.get('ego_pose', sd['ego_pose_token'], f'{where}.ego_pose_token')
        return (_pose(cs, f'calibrated_sensor {cs["token"]}'), _pose(pose, f'ego_pose {pose["token"]}'), cs, pose)

    def lidar2img(self, i):
        """(N, 4, 4) lidar2img of sample i for the resized images, one ego pose per camera (module docstring)."""
        s = self.samples[self._index(i)]
        l2e, e2g_l, _, _ = self._sensor(s['lidar'])
        out = np.zeros((len(CAMERA_NAMES), 4, 4))
        for c, sd in enumerate(s['cams']):
            c2e, e2g_c, cs, _ = self._sensor(sd)
            K4 = np.eye(4)
            K4[:3, :3] = _vector(cs, 'camera_intrinsic', (3, 3), f'calibrated_sensor {cs["token"]}')
            width, height = self._image_size(sd)
            lidar2cam = rigid_inverse(c2e) @ relative_pose(e2g_c, e2g_l) @ l2e
            sy = (self.h + self.crop_top) / height                       # the resize, then the crop
            out[c] = scenes.crop_matrix(self.crop_top) @ np.diag([self.w / width, sy, 1.0, 1.0]) @ K4 @ lidar2cam
        return out

    def _image_size(self, sd):
        w, h = sd['width'], sd['height']
        if isinstance(w, bool) or isinstance(h, bool) or not isinstance(w, int) or not isinstance(h, int) \
                or w < 1 or h < 1:
            raise ValueError(f'sample_data {sd["token"]}: width/height must be positive integers, got {w!r}/{h!r}')
        return w, h

    def _can_messages(self, scene_name, can_bus_root):
        """The scene's CAN-bus pose messages sorted by utime, or None (no CAN folder or no file for the scene)."""
        if can_bus_root == '':
            return None
        if can_bus_root is None:
            roots = [os.path.join(self.dataroot, 'can_bus'),
                     os.path.join(os.path.dirname(os.path.abspath(self.dataroot)), 'can_bus')]
            can_bus_root = next((r for r in roots if os.path.isdir(r)), None)
            if can_bus_root is None:
                return None
        path = os.path.join(can_bus_root, f'{scene_name}_pose.json')
        if not os.path.isfile(path):
            return None
        try:
            with open(path, encoding='utf-8') as f:
                msgs = json.load(f)
            ok = isinstance(msgs, list) and len(msgs) > 0
            rows = [(int(m['utime']), [float(v) for v in (*m['accel'], *m['rotation_rate'], *m['vel'])])
                    for m in msgs] if ok else []
        except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
            raise ValueError(f'CAN-bus file {path} is malformed ({type(e).__name__}: {str(e)[:100]})') from None
        if not rows or any(len(v) != 9 or not all(map(math.isfinite, v)) for _, v in rows):
            raise ValueError(f'CAN-bus file {path} must be a non-empty list of pose messages with utime and '
                             f'3 finite accel, rotation_rate and vel values each')
        rows.sort(key=lambda r: r[0])
        return rows

    def _ego_motion(self, s):
        """(speed, yaw rate, acceleration) at sample s from the scene's keyframe LIDAR_TOP ego poses."""
        chain = s['chain']
        if 'motion' not in s:
            t, xy, yaw = [], [], []
            for rec in chain:
                e2g = self._sensor(self.samples[self._sample_index[rec['token']]]['lidar'])[1]
                t.append((rec['timestamp'] - chain[0]['timestamp']) / 1e6)  # from integer µs: exact differences
                xy.append(e2g[:2, 3])
                yaw.append(math.atan2(e2g[1, 0], e2g[0, 0]))
            t, xy, yaw = np.array(t), np.array(xy), np.unwrap(np.array(yaw))
            n = len(t)
            lo, hi = np.maximum(np.arange(n) - 1, 0), np.minimum(np.arange(n) + 1, n - 1)
            dt = np.where(hi > lo, t[hi] - t[lo], 1.0)
            vel = (xy[hi] - xy[lo]) / dt[:, None]                                  # (F, 2) global
            speed = vel[:, 0] * np.cos(yaw) + vel[:, 1] * np.sin(yaw)              # forward component
            rate = (yaw[hi] - yaw[lo]) / dt
            accel = (speed[hi] - speed[lo]) / dt
            for j, rec in enumerate(chain):
                self.samples[self._sample_index[rec['token']]]['motion'] = (speed[j], rate[j], accel[j])
        return s['motion']

    def can_bus(self, i):
        """(18,) float64 can_bus of sample i (module docstring; the layout of scenes.can_bus_vector)."""
        s = self.samples[self._index(i)]
        _, e2g, _, pose = self._sensor(s['lidar'])
        yaw = float(quaternion_yaw(np.asarray(pose['rotation'], np.float64)))
        speed, rate, accel = self._ego_motion(s)
        cb = scenes.can_bus_vector(e2g[:2, 3], yaw, speed, rate, accel)
        cb[0:3] = np.asarray(pose['translation'], np.float64)
        cb[3:7] = np.asarray(pose['rotation'], np.float64)
        msgs, t = self._can[s['scene_idx']], s['record']['timestamp']
        if self.official_can_bus:  # BF's converter: the first message after the sample, else the last; none: 0
            cb[7:16] = 0.0 if msgs is None else next((m for m in msgs if m[0] > t), msgs[-1])[1]
        elif msgs is not None:
            before = [m for m in msgs if m[0] <= t]
            cb[7:16] = (before[-1] if before else msgs[0])[1]
        return cb

    def _index(self, i):
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f'index must be an int, got {type(i).__name__}')
        if not -len(self) <= i < len(self):
            raise IndexError(f'index {i} out of range for {len(self)} samples')
        return int(i) % len(self)

    def __len__(self):
        return len(self.samples)

    def describe(self):
        """One line: dataroot, version, split, scenes, samples, image size, where can_bus entries 7-15 came from."""
        n_can = self.can_bus_source.count('can_bus')
        return (f'{self.dataroot} {self.version} {self.split}: {len(self.scenes)} of {len(SPLITS[self.split])} '
                f'scenes, {len(self)} samples, images {self.w}x{self.h} (padded {self.W}x{self.H}), can_bus 7-15 '
                f'from CAN-bus messages in {n_can} scenes, from ego poses in {len(self.scenes) - n_can}')

    # ---- samples ----

    def images(self, i, normalize=True):
        """(N, 3, H, W) images of sample i as the official test pipeline makes them (DESIGN.md: Official weights):
        each JPEG decoded to float32 RGB, normalized (scenes.IMG_MEAN / IMG_STD), resized to (h + crop_top, w) where
        its size differs, bilinearly without antialiasing (mmcv.imresize's cv2.INTER_LINEAR: at 0.5, the mean of
        each 2×2 block), its top crop_top rows cut, zero-padded to (H, W) -> float32. normalize=False: the same
        resize of the raw values, rounded to uint8 and padded with scenes.PAD_U8 (the training cache, normalized per
        step by scenes.normalize_images; bilinear weights sum to one: the same values up to the uint8 rounding)."""
        s = self.samples[self._index(i)]
        N, (h, w), top = len(CAMERA_NAMES), (self.h, self.w), self.crop_top
        out = torch.zeros(N, 3, self.H, self.W) if normalize else \
            torch.from_numpy(np.broadcast_to(scenes.PAD_U8[None, :, None, None], (N, 3, self.H, self.W)).copy())
        mean, std = (torch.tensor(v, dtype=torch.float32).view(3, 1, 1) for v in (scenes.IMG_MEAN, scenes.IMG_STD))
        for c, sd in enumerate(s['cams']):
            path = os.path.join(self.dataroot, sd['filename'])
            try:
                with Image.open(path) as im:
                    if im.size != self._image_size(sd):
                        raise ValueError(f'image {path} is {im.size[0]}x{im.size[1]}, but sample_data '
                                         f'{sd["token"]} says {sd["width"]}x{sd["height"]}')
                    x = torch.from_numpy(np.array(im.convert('RGB'))).permute(2, 0, 1).float()   # (3, h0, w0)
            except OSError as e:
                raise ValueError(f'image {path} cannot be read ({type(e).__name__}: {str(e)[:100]})') from None
            if normalize:
                x.sub_(mean).div_(std)  # in place, as scenes.normalize_images: the same values
            if x.shape[1:] != (h + top, w):
                x = F.interpolate(x[None], size=(h + top, w), mode='bilinear', align_corners=False, antialias=False)[0]
            x = x[:, top:]                                                       # the crop (crop_top rows)
            out[c, :, :h, :w] = x if normalize else x.round().clamp(0, 255).to(torch.uint8)
        return out

    def frame_data(self, i, render=False):
        """Sample i as numpy arrays (float64 geometry and GT boxes; uint8 'img' when render), the keys and
        layout of SyntheticScenes.frame_data."""
        i = self._index(i)
        s = self.samples[i]
        rec = s['record']
        l2e, e2g, _, _ = self._sensor(s['lidar'])
        labels, attrs, ids, pts, rows = [], [], [], [], []
        for ann in self.anns.get(rec['token'], []):
            name, _, attr = self._annotation(ann)
            if name is None:
                continue
            where = f'sample_annotation {ann["token"]}'
            size = _vector(ann, 'size', (3,), where)
            if not (size > 0).all():
                raise ValueError(f'{where}.size must be positive, got {ann["size"]!r}')
            rows.append((_vector(ann, 'translation', (3,), where), size, _vector(ann, 'rotation', (4,), where),
                         self.box_velocity(ann)[:2]))
            labels.append(CLASS_NAMES.index(name))
            attrs.append(attr)
            ids.append(self.instance_ids[ann['instance_token']])
            pts.append(int(ann['num_lidar_pts']) + int(ann['num_radar_pts']))
        if rows:
            t, size, q, v = (np.stack(c) for c in zip(*rows))
        else:
            t, size, q, v = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 2))
        boxes = boxes_from_global(t, size, q, v, l2e, e2g)                         # (G_all, 9) lidar frame
        keep = np.nonzero((np.abs(boxes[:, 0]) < PC_RANGE[3]) & (np.abs(boxes[:, 1]) < PC_RANGE[4]))[0]
        out = {}
        if render:
            out['img'] = self.images(i, normalize=False).numpy()
        out.update({
            'img_shape': self.img_shape, 'valid_shape': self.valid_shape,
            'lidar2img': self.lidar2img(i), 'lidar2ego': l2e, 'ego2global': e2g, 'can_bus': self.can_bus(i),
            'gt_boxes': boxes[keep], 'gt_labels': np.array(labels, np.int64).reshape(-1)[keep],
            'gt_attrs': [attrs[k] for k in keep], 'gt_instance_ids': np.array(ids, np.int64).reshape(-1)[keep],
            'num_pts': np.array(pts, np.int64).reshape(-1)[keep],
            'sample_token': rec['token'], 'scene_token': rec['scene_token'], 'prev_token': rec['prev'],
            'next_token': rec['next'], 'frame_idx': s['frame_idx'], 'scene_idx': s['scene_idx'],
            'timestamp': rec['timestamp'] / 1e6, 'scene_description': str(self.scenes[s['scene_idx']]['description']),
        })
        return out

    def sample(self, i, *, render=True, normalize=True):
        """Sample i as a dict of tensors, as SyntheticScenes.sample (normalize=False: uint8 images)."""
        d = self.frame_data(i)
        if render:
            d = {'img': self.images(i, normalize), **d}
        for k in ('lidar2img', 'lidar2ego', 'ego2global', 'can_bus', 'gt_labels', 'gt_instance_ids', 'num_pts'):
            d[k] = torch.from_numpy(d[k])
        d['gt_boxes'] = torch.from_numpy(d['gt_boxes'].astype(np.float32))
        return d

    def meta(self, i):
        """Sample i without the image."""
        return self.sample(i, render=False)

    def __getitem__(self, i):
        return self.sample(i)

    # ---- evaluation ----

    def _racks(self, sample_token):
        return [(_vector(a, 'translation', (3,), 'rack'), _vector(a, 'size', (3,), 'rack'),
                 _vector(a, 'rotation', (4,), 'rack'))
                for a in self.anns.get(sample_token, []) if self._annotation(a)[1] == BICYCLE_RACK]

    def in_racks(self, sample_token, points):
        """(P,) bool: which global points lie in a bicycle-rack box of the sample (the devkit's rack rule)."""
        inside = np.zeros(len(points), bool)
        if len(points):
            for c, size, q in self._racks(sample_token):
                inside |= points_in_boxes(points, c, size, q)
        return inside

    def gt_json(self):
        """{sample_token: {"ego_translation", "boxes"}} of every sample, the evaluator's GT format, from the tables
        (the devkit's load_gt: as stored, velocity = box_velocity xy, no pc_range crop), racked cycles dropped."""
        out = {}
        for s in self.samples:
            rec = s['record']
            pose = self._sensor(s['lidar'])[3]
            boxes = []
            for ann in self.anns.get(rec['token'], []):
                name, _, attr = self._annotation(ann)
                if name is None:
                    continue
                boxes.append({'translation': [float(x) for x in ann['translation']],
                              'size': [float(x) for x in ann['size']],
                              'rotation': [float(x) for x in ann['rotation']],
                              'velocity': self.box_velocity(ann)[:2].tolist(), 'detection_name': name,
                              'attribute_name': attr,
                              'num_pts': int(ann['num_lidar_pts']) + int(ann['num_radar_pts'])})
            boxes = self._drop_racked(rec['token'], boxes)
            out[rec['token']] = {'ego_translation': [float(x) for x in pose['translation']], 'boxes': boxes}
        return out

    def _drop_racked(self, sample_token, boxes):
        cyc = [k for k, b in enumerate(boxes) if b['detection_name'] in RACKED_CLASSES]
        if not cyc:
            return boxes
        inside = self.in_racks(sample_token, np.array([boxes[k]['translation'] for k in cyc], np.float64))
        drop = {k for k, d in zip(cyc, inside) if d}
        return [b for k, b in enumerate(boxes) if k not in drop]

    def drop_racked(self, results):
        """A copy of an official results dict without the bicycle / motorcycle predictions that lie in a rack of
        their sample (the devkit drops them before scoring)."""
        out = {k: v for k, v in results.items() if k != 'results'}
        out['results'] = {tok: self._drop_racked(tok, boxes) for tok, boxes in results['results'].items()}
        return out


#### The export: the synthetic world as a nuScenes dataroot ####


def token(*parts):
    """A devkit-style token (32 hex digits), a fixed function of its parts: exports are reproducible."""
    return hashlib.md5('/'.join(map(str, parts)).encode()).hexdigest()


def _record(table, **fields):
    if set(fields) != set(SCHEMA[table]):
        raise AssertionError(f'{table} record fields {sorted(fields)} != schema {sorted(SCHEMA[table])}')
    return {k: fields[k] for k in SCHEMA[table]}


def _chain(records):
    """Set prev / next of records in time order."""
    for a, b in zip(records, records[1:]):
        a['next'], b['prev'] = b['token'], a['token']


def export_synthetic(dataroot, version='v1.0-mini', train_scenes=None, val_scenes=2, frames_per_scene=20, seed=0,
                     *, scale=scenes.DEFAULT_SCALE, noise_std=6.0,
                     jpeg_quality=95):
    """Write SyntheticScenes' train and val scenes as a nuScenes dataroot; returns {split name: scene names}.

    Scene k of the synthetic train (val) split becomes the k-th name of the version's train (val) list
    (v1.0-mini: the 8 mini_train and 2 mini_val names; train_scenes defaults to min(10, the list's length)).
    Every object of a scene is annotated at every keyframe (global centre, size, yaw-only rotation; the reader's
    pc_range crop gives SyntheticScenes' GT back; box_velocity of a constant velocity is that velocity),
    num_lidar_pts = its pixel count, num_radar_pts = 0. One log and one scene-0061 rig (calibrated_sensor) per
    scene; one LIDAR_TOP sample_data per keyframe without a point-cloud file; the six rendered images as JPEG
    at the rendered size (camera_intrinsic for that size); every sample_data its own ego_pose record (all
    sensors share the keyframe time here); the CAN-bus pose messages at the keyframes (can_bus/); the
    visibility table and a map stub (maps/*.png) the devkit's loader needs. Timestamps: the synthetic seconds
    x 1e6. DATAROOT must not exist or be empty; it is written in a temporary folder beside it, then renamed.
    """
    dataroot = os.fspath(dataroot)
    train_list, val_list = (SPLITS[s] for s in version_splits(version))
    train_scenes = min(10, len(train_list)) if train_scenes is None else train_scenes
    for name, n, names in (('train_scenes', train_scenes, train_list), ('val_scenes', val_scenes, val_list)):
        if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n <= len(names):
            raise ValueError(f'{name} must be an int in [0, {len(names)}] for {version}, got {n!r}')
    if train_scenes + val_scenes == 0:
        raise ValueError('train_scenes + val_scenes must be >= 1')
    if os.path.exists(dataroot) and (not os.path.isdir(dataroot) or os.listdir(dataroot)):
        raise ValueError(f'export folder {dataroot} exists and is not an empty directory')
    splits = [(synth, names[:n]) for synth, n, names in (('train', train_scenes, train_list),
                                                          ('val', val_scenes, val_list)) if n]
    datasets = [scenes.SyntheticScenes(synth, len(names), frames_per_scene, seed, scale=scale, noise_std=noise_std)
                for synth, names in splits]
    parent = os.path.dirname(os.path.abspath(dataroot))
    tmp = os.path.join(parent, f'.{os.path.basename(os.path.abspath(dataroot))}.tmp-{os.getpid()}')
    try:
        tables = _write_synthetic(tmp, version, splits, datasets, jpeg_quality)
        for name, records in tables.items():
            write_atomic(os.path.join(tmp, version, f'{name}.json'), json.dumps(records))
        if os.path.isdir(dataroot):
            os.rmdir(dataroot)
        os.rename(tmp, dataroot)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {synth: list(names) for synth, names in splits}


def _write_synthetic(root, version, splits, datasets, jpeg_quality):
    """Render and write the images, CAN-bus files and map stub under root; -> the tables {name: records}."""
    T = {name: [] for name in SCHEMA}
    for ch, modality in [(c, 'camera') for c in CAMERA_NAMES] + [(LIDAR, 'lidar')]:
        T['sensor'].append(_record('sensor', token=token('sensor', ch), channel=ch, modality=modality))
    for name in CATEGORIES:
        T['category'].append(_record('category', token=token('category', name), name=name, description=''))
    for name in ATTRIBUTE_NAMES:
        T['attribute'].append(_record('attribute', token=token('attribute', name), name=name, description=''))
    for tok, level in VISIBILITY:
        T['visibility'].append(_record('visibility', token=tok, level=level, description=f'visibility {level}'))
    rig = [(LIDAR, scenes.LIDAR2EGO, [])]
    for c, cam in enumerate(scenes.CAMERAS):
        rig.append((cam.name, scenes.CAM2EGO[c], scenes.intrinsics(datasets[0].scale)[c, :3, :3].tolist()))
    for (synth, names), ds in zip(splits, datasets):
        for k, scene_name in enumerate(names):
            _write_scene(root, T, rig, synth, ds, k, scene_name, jpeg_quality)
    map_tok = token('map', version)
    T['map'].append(_record('map', token=map_tok, log_tokens=[r['token'] for r in T['log']],
                            category='semantic_prior', filename=f'maps/{map_tok}.png'))
    os.makedirs(os.path.join(root, 'maps'), exist_ok=True)
    write_atomic(os.path.join(root, 'maps', f'{map_tok}.png'), scenes.png_bytes(np.zeros((1, 1, 3), np.uint8)))
    os.makedirs(os.path.join(root, version), exist_ok=True)
    return T


def _write_scene(root, T, rig, synth, ds, k, scene_name, jpeg_quality):
    """Scene k of ds into the tables T: its log and calibrated sensors, each keyframe (_write_keyframe), the
    chained samples, sample_data and annotations, its instances and the scene; its CAN-bus file written."""
    world = ds.world(k)
    log_tok = token('log', synth, ds.seed, k)
    logfile = f'n015-synthetic-{synth}-s{ds.seed}-{k:04d}'
    T['log'].append(_record('log', token=log_tok, logfile=logfile, vehicle='n015', date_captured='2018-07-24',
                            location='singapore-onenorth'))
    cs_tok = {}
    for ch, s2e, K in rig:
        cs_tok[ch] = token('calibrated_sensor', log_tok, ch)
        T['calibrated_sensor'].append(_record(
            'calibrated_sensor', token=cs_tok[ch], sensor_token=token('sensor', ch),
            translation=s2e[:3, 3].tolist(), rotation=matrix_to_quat(s2e[:3, :3]).tolist(), camera_intrinsic=K))
    scene_tok = token('scene', synth, ds.seed, k)
    samples, sds, anns, msgs = [], {ch: [] for ch, _, _ in rig}, [[] for _ in world.labels], []
    for f in range(ds.frames_per_scene):
        sample, sd, ann, msg = _write_keyframe(root, T, rig, cs_tok, ds, k, f, (synth, logfile, scene_tok),
                                               jpeg_quality)
        samples.append(sample)
        for ch in sds:
            sds[ch].append(sd[ch])
        for m, a in enumerate(ann):
            anns[m].append(a)
        msgs.append(msg)
    _chain(samples)
    T['sample'] += samples
    for recs in sds.values():
        _chain(recs)
        T['sample_data'] += recs
    for m, recs in enumerate(anns):
        _chain(recs)
        T['sample_annotation'] += recs
        T['instance'].append(_record(
            'instance', token=token('instance', scene_tok, m),
            category_token=token('category', EXPORT_CATEGORY[CLASS_NAMES[world.labels[m]]]),
            nbr_annotations=len(recs), first_annotation_token=recs[0]['token'],
            last_annotation_token=recs[-1]['token']))
    T['scene'].append(_record('scene', token=scene_tok, name=scene_name, description=scenes.describe_scene(world),
                              log_token=log_tok, nbr_samples=ds.frames_per_scene,
                              first_sample_token=samples[0]['token'], last_sample_token=samples[-1]['token']))
    os.makedirs(os.path.join(root, 'can_bus'), exist_ok=True)
    write_atomic(os.path.join(root, 'can_bus', f'{scene_name}_pose.json'), json.dumps(msgs))


def _write_keyframe(root, T, rig, cs_tok, ds, k, f, names, jpeg_quality):
    """Keyframe f of scene k: its ego poses into T, its JPEG images written -> (sample record, {channel:
    sample_data record}, [annotation record per object], CAN-bus message); names = (split, logfile, scene token)."""
    synth, logfile, scene_tok = names
    world, i, (h, w) = ds.world(k), k * ds.frames_per_scene + f, ds.valid_shape
    d = ds.frame_data(i, render=True)
    pixels = ds.pixel_counts(i)
    us = int(round(d['timestamp'] * 1e6))
    s_tok = token('sample', synth, ds.seed, k, f)
    sample = _record('sample', token=s_tok, timestamp=us, scene_token=scene_tok, prev='', next='')
    xy, yaw = world.ego.xy[f], float(world.ego.yaw[f])
    sds = {}
    for c, (ch, _, _) in enumerate(rig):
        sd_tok = token('sample_data', s_tok, ch)
        T['ego_pose'].append(_record('ego_pose', token=sd_tok, timestamp=us,
                                     translation=[float(xy[0]), float(xy[1]), 0.0], rotation=yaw_to_quat(yaw).tolist()))
        if ch == LIDAR:
            fname, fmt, size = f'samples/{ch}/{logfile}__{ch}__{us}.pcd.bin', 'pcd', (0, 0)
        else:
            fname, fmt, size = f'samples/{ch}/{logfile}__{ch}__{us}.jpg', 'jpg', (w, h)
            os.makedirs(os.path.join(root, 'samples', ch), exist_ok=True)
            Image.fromarray(np.ascontiguousarray(d['img'][c - 1, :, :h, :w].transpose(1, 2, 0))).save(
                os.path.join(root, fname), quality=jpeg_quality, subsampling=0)
        sds[ch] = _record('sample_data', token=sd_tok, sample_token=s_tok, ego_pose_token=sd_tok,
                          calibrated_sensor_token=cs_tok[ch], timestamp=us, filename=fname, fileformat=fmt,
                          width=size[0], height=size[1], is_key_frame=True, prev='', next='')
    centres, q = world.centres(f), yaw_to_quat(world.yaw)
    anns = [_record('sample_annotation', token=token('sample_annotation', s_tok, m), sample_token=s_tok,
                    instance_token=token('instance', scene_tok, m),
                    attribute_tokens=[token('attribute', world.attrs[m])] if world.attrs[m] else [],
                    visibility_token='4' if pixels[m] > 0 else '1', translation=centres[m].tolist(),
                    size=world.size[m].tolist(), rotation=q[m].tolist(), num_lidar_pts=int(pixels[m]),
                    num_radar_pts=0, prev='', next='') for m in range(len(world.labels))]
    cb = d['can_bus']
    msg = {'utime': us, 'pos': cb[0:3].tolist(), 'orientation': cb[3:7].tolist(), 'accel': cb[7:10].tolist(),
           'rotation_rate': cb[10:13].tolist(), 'vel': cb[13:16].tolist()}
    return sample, sds, anns, msg


#### Command line ####


def summary(ds):
    """Scenes, samples, GT boxes per class, image size and can_bus source of a dataset (GT path only)."""
    per_class = np.zeros(len(CLASS_NAMES), np.int64)
    for i in range(len(ds)):
        np.add.at(per_class, ds.frame_data(i)['gt_labels'], 1)
    src = {k: ds.can_bus_source.count(k) for k in ('can_bus', 'ego_pose')}
    return {'dataroot': ds.dataroot, 'version': ds.version, 'split': ds.split,
            'scenes': [s['name'] for s in ds.scenes], 'scenes_missing': len(SPLITS[ds.split]) - len(ds.scenes),
            'samples': len(ds), 'gt_per_class': {c: int(per_class[k]) for k, c in enumerate(CLASS_NAMES)},
            'image_size': {'resized': list(ds.valid_shape), 'padded': list(ds.img_shape)},
            'can_bus_source': src}


def main(argv=None):
    p = Parser(prog='nuscenes_data.py', description='Read a nuScenes dataroot (a summary of a split or one sample), '
               'or write the synthetic world as one (--export-synthetic).')
    p.add_argument('dataroot', help='folder holding VERSION/ and samples/')
    p.add_argument('--version', default='v1.0-mini', help='v1.0-mini or v1.0-trainval')
    p.add_argument('--split', default='mini_train', help=f'one of {", ".join(SPLITS)}')
    p.add_argument('--scale', type=float, default=scenes.DEFAULT_SCALE, help='image scale of 1600x900')
    p.add_argument('--example', action='store_true', help='print sample --index in full')
    p.add_argument('--index', type=int, default=0)
    p.add_argument('--export-synthetic', action='store_true', help='write the synthetic train and val scenes as '
                   'a dataroot of --version at DATAROOT (scenes.py)')
    p.add_argument('--train-scenes', type=int, help="with --export-synthetic: default min(10, the version's list)")
    p.add_argument('--val-scenes', type=int, default=2, help='with --export-synthetic')
    p.add_argument('--frames', type=int, default=20, help='with --export-synthetic: keyframes per scene')
    p.add_argument('--seed', type=int, default=0, help='with --export-synthetic: the scenes\' seed')
    a = p.parse_args(argv)
    try:
        if a.export_synthetic:
            written = export_synthetic(a.dataroot, a.version, a.train_scenes, a.val_scenes, a.frames, a.seed,
                                       scale=a.scale)
            print(f'{a.dataroot}: {a.version}, ' + ', '.join(f'{len(v)} {k} scenes ({v[0]}...)'
                                                           for k, v in written.items()))
            return 0
        ds = NuScenesDataset(a.dataroot, a.version, a.split, scale=a.scale)
        if a.example:
            scenes.print_sample(ds.sample(a.index, normalize=False))
        else:
            print(json.dumps(summary(ds), indent=1))
    except (ValueError, TypeError, IndexError, OSError) as e:
        print(f'nuscenes_data.py: error: {e}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
