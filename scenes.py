"""Synthetic nuScenes-shaped scenes: six cameras rendered from 3D boxes, ego motion at 2 Hz, can_bus.

Each scene is a short drive. The ego car moves over a flat ground plane. Objects of the 10 detection
classes stand around it, with the nuScenes long tail, sizes and attributes. The six cameras of the real
scene-0061 rig (DESIGN.md: The synthetic world) see them, and each keyframe gives one sample laid out the way
BEVFormer's dataset gives it (image tensor, lidar2img, can_bus, lidar-frame GT boxes).

One generated example, walked through (values printed by a real run, rounded):

    ds = SyntheticScenes('train', num_scenes=2, frames_per_scene=4, scale=0.2)  # seed 0
    s = ds[1]                                   # scene 0, keyframe 1
    s['sample_token'], s['prev_token']          -> 'train-0-0000-01', 'train-0-0000-00'; timestamp 0.5 s
    s['img'].shape, s['img_shape']              -> (6, 3, 192, 320), (192, 320): 320x180 + 12 padding rows
    s['can_bus'][:3], s['can_bus'][3:7]         -> (1114.78, 1704.42, 0), (0.60, 0, 0, 0.80): the ego pose
    s['can_bus'][13], [12], [7]                 -> 3.74 m/s, -0.269 rad/s (turning right), -0.46 m/s²
    s['can_bus'][16], s['can_bus'][17]          -> 1.855 rad, 106.27°: the ego heading
    len(s['gt_labels'])                         -> 16 GT boxes (of the scene's 27 objects), 14 seen
    s['gt_boxes'][11]                           -> (-6.51, 2.19, -0.91, 1.99, 4.56, 1.83, -1.65, -0.86, -11.09)
        a car (label 0) 6.5 m to the left, 2.2 m ahead of the lidar (lidar x points right, y forward),
        heading -1.65 rad: it comes towards us in the oncoming lane at 11.1 m/s; cz = -0.91: its bottom
        is on the (tilted) ground, h = 1.83
    s['gt_attrs'][11], s['num_pts'][11]         -> 'vehicle.moving', 25173 pixels
    s['gt_boxes'][2], s['num_pts'][2]           -> a moving car at (11.6, 44.6): 0 pixels, it is hidden
        behind nearer objects (alone it would cover 168 pixels of CAM_FRONT)

(`python scenes.py --example` prints such a sample in full; `python nuscenes_data.py DIR --export-synthetic`
writes the scenes as a nuScenes dataroot, which nuscenes_data.py reads back as these samples.) How a sample
comes about:

1. The scene. Its seed is (split, seed, scene index): a scene does not depend on num_scenes (it does on
   frames_per_scene, which sets its region). The ego gets a speed (1-12 m/s; in 10 % of the scenes it stands
   still), a constant acceleration and a path curvature (70 % straight, 30 % with a turn). Its pose is
   integrated at 40 Hz and read at the 2 Hz keyframes. Instances are drawn with the classes in the proportions
   of the paper's Table 2 (instance counts), sizes of nuScenes trainval, and a motion state (parked / stopped /
   moving ...). Three quarters of them stand on the scene's street (`Street`): the ego path, extended straight
   80 m at both ends, with two lanes each way (right-hand traffic, the ego in the inner lane), a parking strip
   and a sidewalk on each side. Moving and stopped vehicles keep to a lane and head its way, parked ones stand
   in a parking strip, pedestrians walk or stand on a sidewalk or cross, barriers and cones line kerbs and lane
   lines (`street_spot`). The other quarter stands anywhere within 80 m of the ego path with any heading (lots,
   side streets). Where a thing stands thus hints at its heading and motion, as on a real street. A placement
   is kept only if its footprint, at every keyframe, touches neither the ego nor another object.
2. The keyframe. Each object's global centre moves as c(t) = c(0) + v·t (constant velocity, along the
   heading), with z = h/2 on the ground. The GT is every object whose lidar-frame centre lies strictly
   inside the pc_range square |x|, |y| < 51.2 m, as BEVFormer's ObjectRangeFilter keeps it.
3. The images (render.py): each pixel shows the nearest box its ray hits, or ground or sky. Per box,
   `num_pts` = the pixels that show it, nuScenes' lidar point count here: 0 = no camera sees the box (a
   pixel of two overlapping cameras counts twice; the count scales with s²).

Simplifications (project decisions): collisions between objects are excluded at the keyframes only
(moving objects may cross between two keyframes); objects move straight, so on a curved street a moving
one leaves its lane; the street itself is not drawn (no markings); cycles are drawn without a rider, and
stopped and parked vehicles look alike (those attributes are not visible, as BEVFormer-tiny does not train
them); the ego car itself is not drawn. The GT JSON velocity is the xy of R_l2g·(vx, vy, 0) of the lidar-frame
velocity (nuscenes_metrics.gt_entry), which differs from the true global velocity by < 1e-3·|v|
because of the lidar tilt; predictions exported by result_boxes carry the same convention.

Shape legend: N cameras = 6 (BEVFormer order: FRONT, FRONT_RIGHT, FRONT_LEFT, BACK, BACK_LEFT,
BACK_RIGHT); (h, w) the rendered size = 1600x900 scaled by `scale` (180 x 320 at 0.2); (H, W) the padded
size (multiple of 32: 192 x 320); M the objects of a scene; G the GT boxes of a sample. Boxes follow
the project convention (cx, cy, cz, w, l, h, yaw, vx, vy), described in nuscenes_metrics.py.

Frames, project decision (DESIGN.md M): the ground is the global plane z = 0. Ego poses are
yaw-only with z = 0, as in nuScenes. Objects stand on the ground, with global centre z = h/2, and are
flat and yaw-only in the global frame. The lidar keeps the real, tilted lidar2ego, so a box's
lidar-frame z and yaw come from `boxes_from_global`. Rendering and export use the same transforms.

Sample keys (`ds[i]`; `ds.sample(i, normalize=False)` gives uint8 images, `ds.meta(i)` gives no image):
    img            (N, 3, H, W) float32, normalized as BEVFormer-tiny (RGB mean/std); padding = 0
    img_shape      (H, W) the padded size (BEVFormer after PadMultiViewImage); valid_shape (h, w)
    lidar2img      (N, 4, 4) float64, for the rendered size: diag(s, s, 1, 1)·K4·lidar2cam
    lidar2ego, ego2global  (4, 4) float64
    can_bus        (18,) float64, absolute values (table in `can_bus_vector`)
    gt_boxes (G, 9) float32 lidar frame; gt_labels (G,) int64; gt_attrs (G names); gt_instance_ids
                   (G,) int64 = scene·100000 + the object's index in its scene (stable across its frames);
                   num_pts (G,) int64
    sample_token, scene_token, prev_token ('' at a scene start), next_token, frame_idx, scene_idx,
    timestamp (seconds, 0.5 s steps)
"""
import collections
import dataclasses
import json
import io
import math
import sys

import numpy as np
import torch
from PIL import Image

from render import Renderer
from nuscenes_metrics import (CLASS_NAMES, CLASS_RANGE, STATIC_SPEED, VEHICLES, boxes_from_global, boxes_to_global,
                              gt_entry, quaternion_yaw, transform_matrix, yaw_to_quat)
from utils import PC_RANGE, Parser, write_atomic

#### Rig: the scene-0061 cameras and LIDAR_TOP (DESIGN.md: The synthetic world) ####


@dataclasses.dataclass(frozen=True)
class Camera:
    """One camera of log n015: sensor->ego extrinsics and the 1600x900 intrinsics (fx = fy, no skew)."""
    name: str
    translation: tuple
    rotation: tuple  # (w, x, y, z)
    f: float
    cx: float
    cy: float


CAMERAS = (
    Camera('CAM_FRONT', (1.70079118954, 0.0159456324149, 1.51095763913),
           (0.4998015430569128, -0.5030316162024876, 0.4997798114386805, -0.49737083824542755),
           1266.417203046554, 816.2670197447984, 491.50706579294757),
    Camera('CAM_FRONT_RIGHT', (1.5508477543, -0.493404796419, 1.49574800619),
           (0.2060347966337182, -0.2026940577919598, 0.6824507824531167, -0.6713610884174485),
           1260.8474446004698, 807.968244525554, 495.3344268742088),
    Camera('CAM_FRONT_LEFT', (1.52387798135, 0.494631336551, 1.50932822144),
           (0.6757265034669446, -0.6736266522251881, 0.21214015046209478, -0.21122827103904068),
           1272.5979470598488, 826.6154927353808, 479.75165386361925),
    Camera('CAM_BACK', (0.0283260309358, 0.00345136761476, 1.57910346144),
           (0.5037872666382278, -0.49740249788611096, -0.4941850223835201, 0.5045496097725578),
           809.2209905677063, 829.2196003259838, 481.77842384512485),
    Camera('CAM_BACK_LEFT', (1.03569100218, 0.484795032713, 1.59097014818),
           (0.6924185592174665, -0.7031619420114925, -0.11648342771943819, 0.11203317912370753),
           1256.7414812095406, 792.1125740759628, 492.7757465151356),
    Camera('CAM_BACK_RIGHT', (1.0148780988, -0.480568219723, 1.56239545128),
           (0.12280980120078765, -0.132400842670559, -0.7004305821388234, 0.690496031265798),
           1259.5137405846733, 807.2529053838625, 501.19579884916527),
)
CAMERA_NAMES = tuple(c.name for c in CAMERAS)
FULL_SIZE = (900, 1600)  # (h, w) of the nuScenes camera images
LIDAR2EGO = transform_matrix((0.943713, 0.0, 1.84023),
                             (0.7077955119163518, -0.006492242056004365, 0.010646214713995808,
                              -0.7063073142877817))
CAM2EGO = np.stack([transform_matrix(c.translation, c.rotation) for c in CAMERAS])  # (N, 4, 4)
SIZE_DIVISOR = 32
DEFAULT_SCALE = 0.3


def image_sizes(scale=DEFAULT_SCALE, crop_top=0):
    """Rendered (h, w) = 1600x900 scaled by `scale` (BEVFormer's int(900·s), int(1600·s)) less the crop_top rows
    cut at the top (the sky: crop_matrix), and (H, W) padded to a multiple of 32.

    Default 0.3 gives (270, 480) -> (288, 480): the CPU cost grows with the pixel count, while the smallest
    objects must stay visible at their eval range (at 0.3, f ≈ 380 px: a traffic cone at 30 m covers ≈ 5 x 14
    px, a pedestrian at 40 m ≈ 6 x 17 px; 0.2 and 0.4 measured: TUNING.md).
    """
    if isinstance(scale, bool) or not isinstance(scale, (int, float)):
        raise TypeError(f'scale must be a number, got {type(scale).__name__}')
    if not math.isfinite(scale) or scale <= 0:
        raise ValueError(f'scale must be a positive finite number, got {scale!r}')
    h, w = int(FULL_SIZE[0] * scale), int(FULL_SIZE[1] * scale)
    if h < 1 or w < 1:
        raise ValueError(f'scale={scale!r} gives a non-positive image size ({h}, {w})')
    if isinstance(crop_top, bool) or not isinstance(crop_top, (int, np.integer)) or not 0 <= crop_top < h:
        raise ValueError(f'crop_top must be an int in [0, {h}) (the rows of the {h}-row image), got {crop_top!r}')
    h -= int(crop_top)
    pad = lambda n: -(-n // SIZE_DIVISOR) * SIZE_DIVISOR
    return (h, w), (pad(h), pad(w))


def intrinsics(scale=1.0, crop_top=0):
    """(N, 4, 4) K4 = [[fx, 0, cx, 0], [0, fy, cy, 0], [0, 0, 1, 0], [0, 0, 0, 1]], rows 0-1 times scale, cropped."""
    K = np.tile(np.eye(4), (len(CAMERAS), 1, 1))
    for i, c in enumerate(CAMERAS):
        K[i, 0, 0] = K[i, 1, 1] = c.f
        K[i, 0, 2], K[i, 1, 2] = c.cx, c.cy
    return crop_matrix(crop_top) @ np.diag([scale, scale, 1.0, 1.0]) @ K


def crop_matrix(crop_top):
    """(4, 4) v' = v - crop_top (the top rows cut), a left factor of K4 or lidar2img (mmdet3d's image crop)."""
    return np.array([[1.0, 0, 0, 0], [0, 1, -float(crop_top), 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def build_lidar2img(scale=DEFAULT_SCALE, crop_top=0):
    """(N, 4, 4) lidar2img for images rendered at `scale` less crop_top rows, built as BEVFormer builds it.

    fundamentalvision/BEVFormer nuscenes_dataset.py get_data_info: sensor2lidar = the static chain
    lidar<-ego<-cam (every sensor fires at the keyframe instant, so there is no ego-motion term);
    R_l2c = inv(R_s2l), t = R_l2c·T_s2l, lidar2cam = [[R_l2c, -t], [0, 1]], lidar2img = K4·lidar2cam;
    then RandomScaleImageMultiViewImage: lidar2img <- diag(s, s, 1, 1)·lidar2img. The images are rendered
    directly at the scaled size with K scaled by s, so the 0.25 px offset of a bilinear resize does not
    exist here. The crop: crop_matrix on the left (intrinsics(scale, crop_top) holds both).
    """
    image_sizes(scale, crop_top)  # validates scale and crop_top
    sensor2lidar = np.linalg.inv(LIDAR2EGO) @ CAM2EGO  # (N, 4, 4)
    lidar2cam = np.tile(np.eye(4), (len(CAMERAS), 1, 1))
    for i in range(len(CAMERAS)):
        R_l2c = np.linalg.inv(sensor2lidar[i, :3, :3])
        lidar2cam[i, :3, :3] = R_l2c
        lidar2cam[i, :3, 3] = -(R_l2c @ sensor2lidar[i, :3, 3])
    return intrinsics(scale, crop_top) @ lidar2cam


def project_points(points, lidar2img, img_shape=None):
    """Lidar points (P, 3) -> pixels uv (N, P, 2), depth (N, P) and, with img_shape, the mask (N, P).

    The mask is BEVFormer's point_sampling rule: depth > 1e-5 and 0 < u/W < 1, 0 < v/H < 1 (strict),
    with (H, W) = img_shape. uv is NaN where depth <= 1e-5.
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    X = np.einsum('nij,pj->npi', np.asarray(lidar2img, np.float64), np.concatenate([p, np.ones((len(p), 1))], 1))
    depth = X[..., 2]
    with np.errstate(divide='ignore', invalid='ignore'):
        uv = np.where((depth > 1e-5)[..., None], X[..., :2] / depth[..., None], np.nan)
    if img_shape is None:
        return uv, depth
    H, W = img_shape
    with np.errstate(invalid='ignore'):
        un, vn = uv[..., 0] / W, uv[..., 1] / H
        mask = (depth > 1e-5) & (un > 0) & (un < 1) & (vn > 0) & (vn < 1)
    return uv, depth, mask


#### Image normalization (BEVFormer-tiny img_norm_cfg, DESIGN.md O2) ####

IMG_MEAN = (123.675, 116.28, 103.53)  # RGB
IMG_STD = (58.395, 57.12, 57.375)
PAD_U8 = np.array([round(m) for m in IMG_MEAN], np.uint8)  # uint8 padding colour: ≈ 0 after normalizing


def normalize_images(img, valid_shape=None, out=None):
    """uint8 RGB images (..., 3, H, W) -> float32 (x - mean)/std (BEVFormer-tiny, to_rgb already done).

    valid_shape (h, w): set the padding (rows >= h, columns >= w) to exactly 0, as BEVFormer pads after
    normalizing. Without it the uint8 padding colour PAD_U8 maps to within 0.01 of 0.
    out: a float32 tensor of the same shape to write into (train.make_batch fills its batch in place).
    """
    x = torch.as_tensor(img)
    if x.dtype != torch.uint8:
        raise TypeError(f'img must be uint8, got {x.dtype}')
    if x.dim() < 3 or x.shape[-3] != 3:
        raise ValueError(f'img must have shape (..., 3, H, W), got {tuple(x.shape)}')
    if out is None:
        out = torch.empty(x.shape, dtype=torch.float32)
    elif out.shape != x.shape or out.dtype != torch.float32:
        raise ValueError(f'out must be float32 of shape {tuple(x.shape)}, got {out.dtype} {tuple(out.shape)}')
    h, w = valid_shape if valid_shape is not None else x.shape[-2:]
    out[..., h:, :] = 0
    out[..., :h, w:] = 0
    mean = torch.tensor(IMG_MEAN, dtype=torch.float32).view(3, 1, 1)
    std = torch.tensor(IMG_STD, dtype=torch.float32).view(3, 1, 1)
    valid = out[..., :h, :w]
    valid.copy_(x[..., :h, :w]).sub_(mean).div_(std)  # one pass per op, in place: the same values as (x - m) / s
    return out


#### Scene statistics: classes, sizes, motion, attributes (DESIGN.md: The synthetic world) ####

DT = 0.5  # keyframe period (2 Hz)
# The paper's Table 2 "Total Num": instance (track) counts, so the class of each drawn instance ∝ these.
TABLE2_INSTANCES = {'car': 27727, 'truck': 4215, 'construction_vehicle': 650, 'bus': 657, 'trailer': 1114,
                    'barrier': 10263, 'motorcycle': 748, 'bicycle': 857, 'pedestrian': 11564,
                    'traffic_cone': 6591}
CLASS_PROBS = np.array([TABLE2_INSTANCES[c] for c in CLASS_NAMES], np.float64) / sum(TABLE2_INSTANCES.values())
# (w, l, h) mean and std, m (nuScenes v1.0-trainval, all boxes). The bus is drawn as rigid or bendy.
SIZE_STATS = {
    'car': ((1.95, 0.19), (4.62, 0.46), (1.73, 0.24)),
    'truck': ((2.51, 0.45), (6.93, 2.17), (2.84, 0.84)),
    'construction_vehicle': ((2.85, 1.06), (6.37, 3.13), (3.19, 1.02)),
    'bus': ((2.93, 0.33), (11.23, 2.07), (3.47, 0.52)),  # bus.rigid
    'trailer': ((2.90, 0.53), (12.29, 4.52), (3.87, 0.75)),
    'barrier': ((2.53, 0.64), (0.50, 0.17), (0.98, 0.15)),
    'motorcycle': ((0.77, 0.17), (2.11, 0.32), (1.47, 0.23)),
    'bicycle': ((0.60, 0.16), (1.70, 0.26), (1.28, 0.34)),
    'pedestrian': ((0.67, 0.13), (0.73, 0.19), (1.77, 0.18)),
    'traffic_cone': ((0.41, 0.13), (0.41, 0.14), (1.07, 0.27)),
}
BUS_BENDY = ((2.96, 0.23), (9.83, 1.70), (3.45, 0.21))
BUS_BENDY_SHARE = 1820 / 16321
# Project decision: share of moving instances and their speed range (m/s). The moving shares follow
# the v1.0-mini attribute mix (vehicles 30 % moving, pedestrians 77 %, cycles with rider 41 %),
# DESIGN.md M; the speeds are plausible values (nuScenes publishes no distribution).
MOTION = {'car': (0.30, (2.0, 12.0)), 'truck': (0.30, (2.0, 10.0)), 'construction_vehicle': (0.15, (0.5, 3.0)),
          'bus': (0.50, (2.0, 10.0)), 'trailer': (0.20, (2.0, 10.0)), 'barrier': (0.0, (0.0, 0.0)),
          'motorcycle': (0.35, (2.0, 10.0)), 'bicycle': (0.35, (1.5, 6.0)), 'pedestrian': (0.773, (0.6, 2.0)),
          'traffic_cone': (0.0, (0.0, 0.0))}
P_STOPPED = {'bus': 0.7}  # stationary vehicles: P(stopped), else parked; 0.25 for the other vehicles
P_STATIONARY_RIDER = 0.1  # stationary cycles that still carry a rider: with_rider overall ≈ 0.35 + 0.065
P_SITTING = 0.022 / 0.227  # stationary pedestrians sitting/lying (mini: 2.2 % of 22.7 % stationary)
# The ego (Renault Zoe ≈ 4.08 x 1.73 m; origin at the rear axle) and the keep-out margin around it.
EGO_LENGTH, EGO_WIDTH, EGO_CENTER_X, EGO_MARGIN = 4.1, 1.75, 1.2, 1.0
OBJECT_GAP = 0.3  # minimum clearance between two footprints, m
REGION_MARGIN = 80.0  # objects are spawned within this distance of the ego path (nuScenes annotates to ≈ 80 m)
GT_PER_FRAME = (10.0, 40.0)  # per-scene target of GT objects in the ±51.2 m square


def attribute_of(name, moving, rng):
    """The attribute of one instance from its class and motion state (DESIGN.md: The synthetic world).

    Moving (speed > 0.2 m/s) vehicles are vehicle.moving, moving cycles cycle.with_rider, moving pedestrians
    pedestrian.moving. Stationary: vehicles parked or stopped (bus mostly stopped); cycles mostly without
    rider; pedestrians standing or sitting_lying_down. Barrier and traffic cone: ''.
    """
    if name in VEHICLES:
        if moving:
            return 'vehicle.moving'
        return 'vehicle.stopped' if rng.random() < P_STOPPED.get(name, 0.25) else 'vehicle.parked'
    if name in ('motorcycle', 'bicycle'):
        return 'cycle.with_rider' if moving or rng.random() < P_STATIONARY_RIDER else 'cycle.without_rider'
    if name == 'pedestrian':
        if moving:
            return 'pedestrian.moving'
        return 'pedestrian.sitting_lying_down' if rng.random() < P_SITTING else 'pedestrian.standing'
    return ''


#### Ego motion and the can_bus vector (DESIGN.md O5, E) ####


@dataclasses.dataclass
class EgoTrack:
    """The ego at the F keyframes: global xy (F, 2), yaw (F,) in (-π, π], speed, yaw rate, acceleration."""
    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    yaw_rate: np.ndarray
    accel: np.ndarray


EGO_SUBSTEPS = 20  # integration steps per keyframe period (40 Hz)
EGO_MAX_SPEED = 15.0


def sample_ego(rng, num_frames):
    """Draw one scene's ego drive: speed, constant acceleration and a path curvature κ(t); ω = κ·v.

    10 % of the scenes stand still. Otherwise v0 ~ U(1, 12) m/s, a ~ U(-0.5, 0.5) m/s², v clipped to
    [0, 15]. 30 % of the scenes turn: κ follows a raised-cosine bump (peak radius 12-50 m, lateral
    acceleration κv² ≤ 3 m/s²); the others drive almost straight (κ ~ N(0, 0.002) 1/m).
    """
    T = (num_frames - 1) * DT
    if rng.random() < 0.1:
        v0, a = 0.0, 0.0
    else:
        v0, a = rng.uniform(1.0, 12.0), rng.uniform(-0.5, 0.5)
    v_top = max(min(max(v0, v0 + a * T), EGO_MAX_SPEED), 1.0)
    if rng.random() < 0.3:
        k_peak = rng.choice([-1.0, 1.0]) * min(rng.uniform(0.02, 0.08), 3.0 / v_top ** 2)
        t_mid, half = rng.uniform(0.0, max(T, 1e-9)), rng.uniform(1.5, 4.0)
        kappa = lambda t: k_peak * np.where(np.abs(t - t_mid) < half,
                                             0.5 + 0.5 * np.cos(np.pi * (t - t_mid) / half), 0.0)
    else:
        k0 = rng.normal(0.0, 0.002)
        kappa = lambda t: np.full_like(t, k0)
    speed = lambda t: np.clip(v0 + a * t, 0.0, EGO_MAX_SPEED)
    x0, y0, yaw0 = rng.uniform(300.0, 1800.0), rng.uniform(300.0, 1800.0), rng.uniform(-np.pi, np.pi)
    # Dense trapezoidal integration of yaw and position, read at every EGO_SUBSTEPS-th step.
    td = np.arange((num_frames - 1) * EGO_SUBSTEPS + 1) * (DT / EGO_SUBSTEPS)
    vd = speed(td)
    wd = kappa(td) * vd
    trap = lambda f: np.concatenate([[0.0], np.cumsum(0.5 * (f[1:] + f[:-1]) * (DT / EGO_SUBSTEPS))])
    yawd = yaw0 + trap(wd)
    xd, yd = x0 + trap(vd * np.cos(yawd)), y0 + trap(vd * np.sin(yawd))
    k = np.arange(num_frames) * EGO_SUBSTEPS
    tk = td[k]
    inside = (v0 + a * tk > 0.0) & (v0 + a * tk < EGO_MAX_SPEED)
    yaw = np.arctan2(np.sin(yawd[k]), np.cos(yawd[k]))  # wrapped to (-π, π]: quaternion w >= 0
    return EgoTrack(xy=np.stack([xd[k], yd[k]], 1), yaw=yaw, speed=vd[k], yaw_rate=wd[k],
                    accel=np.where(inside, a, 0.0))


def ego2global_matrix(xy, yaw):
    """(4, 4) yaw-only ego pose on the ground: translation (x, y, 0), quaternion (cos ψ/2, 0, 0, sin ψ/2)."""
    return transform_matrix((float(xy[0]), float(xy[1]), 0.0), yaw_to_quat(float(yaw)))


def can_bus_vector(xy, yaw, speed, yaw_rate, accel):
    """The 18-vector of BEVFormer's get_data_info, built from the synthetic ego state (absolute values).

        [0:3]   ego2global translation (x, y, 0), global frame, m
        [3:7]   ego2global rotation quaternion (w, x, y, z) = (cos ψ/2, 0, 0, sin ψ/2)
        [7:10]  ego-frame acceleration (a_long, v·ω, 9.8), m/s² (centripetal term, gravity on z)
        [10:13] ego-frame rotation rate (0, 0, ω), rad/s
        [13:16] ego-frame velocity (v, 0, 0), m/s (no side slip)
        [16]    patch_angle in radians: quaternion_yaw of [3:7] mapped to [0, 2π)
        [17]    patch_angle in degrees, in [0, 360)

    train.py forms the deltas where the frames are queued (BEVFormer union2one): [0:3] -= previous
    translation and [17] -= previous angle (wrapped to (-180, 180] there), both 0 at a scene start.
    """
    q = yaw_to_quat(float(yaw))
    deg = math.degrees(float(quaternion_yaw(q)))
    deg = deg + 360.0 if deg < 0 else deg  # BEVFormer: patch_angle += 360 if negative
    deg = 0.0 if deg >= 360.0 else deg  # a tiny negative angle rounds to 360.0: keep [0, 360)
    return np.array([xy[0], xy[1], 0.0, *q, accel, speed * yaw_rate, 9.8, 0.0, 0.0, yaw_rate,
                     speed, 0.0, 0.0, math.radians(deg), deg], np.float64)


#### World objects: drawing and collision-free placement ####


@dataclasses.dataclass
class World:
    """One scene: the ego track and M objects (global frame, constant velocity, flat on the ground).

    labels (M,) int64; size (M, 3) = (w, l, h); yaw (M,) heading of the length axis; velocity (M, 2);
    xy0 (M, 2) the centre at t = 0; attrs (M names); brightness (M,) appearance jitter.
    """
    ego: EgoTrack
    labels: np.ndarray
    size: np.ndarray
    yaw: np.ndarray
    velocity: np.ndarray
    xy0: np.ndarray
    attrs: tuple
    brightness: np.ndarray
    num_dropped: int = 0  # drawn instances that found no free spot

    def ego2global(self, frame):
        """(4, 4) the ego pose at keyframe `frame` (ego2global_matrix)."""
        return ego2global_matrix(self.ego.xy[frame], self.ego.yaw[frame])

    def centres(self, frame):
        """(M, 3) global centres at keyframe `frame`: c(0) + v·t, z = h/2."""
        xy = self.xy0 + self.velocity * (frame * DT)
        return np.concatenate([xy, self.size[:, 2:3] / 2], 1)


def rects_overlap(ca, yaw_a, half_a, cb, yaw_b, half_b):
    """Whether oriented rectangles overlap (separating-axis test), broadcast over leading dims.

    c (..., 2) centres, yaw (...) of the first half-extent axis, half (..., 2) = (l/2, w/2). Touching
    rectangles (a separating gap of exactly 0) count as not overlapping.
    """
    d = np.asarray(cb, np.float64) - np.asarray(ca, np.float64)
    ua = np.stack([np.cos(yaw_a), np.sin(yaw_a)], -1)
    ub = np.stack([np.cos(yaw_b), np.sin(yaw_b)], -1)
    va, vb = ua[..., ::-1] * [-1.0, 1.0], ub[..., ::-1] * [-1.0, 1.0]
    half_a, half_b = np.asarray(half_a, np.float64), np.asarray(half_b, np.float64)
    separated = False
    for n in (ua, va, ub, vb):
        dot = lambda x: np.abs((x * n).sum(-1))
        ra = half_a[..., 0] * dot(ua) + half_a[..., 1] * dot(va)
        rb = half_b[..., 0] * dot(ub) + half_b[..., 1] * dot(vb)
        separated = separated | (dot(d) >= ra + rb)
    return ~separated


def _draw_size(rng, name):
    """(w, l, h): normal per-class mean ± std, clipped to mean ± 2 std and to at least 0.2 × mean."""
    stats = BUS_BENDY if name == 'bus' and rng.random() < BUS_BENDY_SHARE else SIZE_STATS[name]
    return [float(np.clip(rng.normal(m, s), max(m - 2 * s, 0.2 * m), m + 2 * s)) for m, s in stats]


# The street (project decision): nuScenes is driven on streets, and where an object stands says much about
# its heading and motion. Each scene's street follows the ego path, extended straight by the region margin
# at both ends; the ego drives in the inner lane of right-hand traffic. Lateral offsets d, m, left of the
# ego path positive: two lanes each way, a parking strip and a sidewalk beyond each curb.
LANES = ((0.0, 1), (-3.5, 1), (3.5, -1), (7.0, -1))  # (lane centre d, direction: +1 with the ego, -1 oncoming)
CURBS = (-5.25, 8.75)                                  # right, left kerb lines
PARKING = ((-6.45, 1), (9.95, -1))                     # parking strip centres, with their side's traffic direction
SIDEWALKS = ((-10.5, -7.7), (10.2, 13.0))             # (d_min, d_max) right, left
CONE_LINES = (-5.0, -1.75, 1.75, 5.25, 8.5)            # lane lines and kerbs
P_OFF_STREET = 0.25  # share of the objects placed anywhere in the region with any heading (lots, side streets)
P_PARKED_REVERSED = 0.15  # parked against their side's traffic direction
P_CROSSING = 0.2  # moving pedestrians crossing the street (the others walk along a sidewalk)


class Street:
    """A scene's street: the ego path as a polyline, extended straight by `margin` at both ends.

    `at(s, d)` gives the global point at arc length s along it, d to its left, and the tangent's heading.
    """

    def __init__(self, ego, margin):
        head = lambda yaw: np.array([math.cos(yaw), math.sin(yaw)])
        pts = np.concatenate([[ego.xy[0] - margin * head(ego.yaw[0])], ego.xy,
                              [ego.xy[-1] + margin * head(ego.yaw[-1])]])
        seg = np.diff(pts, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        keep = seg_len > 1e-6  # a standing ego adds zero-length segments
        self.start, self.dir = pts[:-1][keep], seg[keep] / seg_len[keep, None]
        self.cum = np.concatenate([[0.0], np.cumsum(seg_len[keep])])
        self.length = float(self.cum[-1])

    def at(self, s, d):
        i = int(np.clip(np.searchsorted(self.cum, s, 'right') - 1, 0, len(self.dir) - 1))
        t = self.dir[i]
        return self.start[i] + t * (s - self.cum[i]) + np.array([-t[1], t[0]]) * d, math.atan2(t[1], t[0])


def street_spot(name, attr, street, rng):
    """One candidate (global xy, yaw) on the street for an instance of class `name` with attribute `attr`.

    Moving and stopped vehicles keep to a lane and head its way; parked ones stand in a parking strip
    (mostly with their side's traffic); cycles with a rider ride by the kerb, without one they stand on a
    sidewalk; pedestrians walk along a sidewalk or cross the street, or stand on a sidewalk facing
    anywhere; barriers line a kerb (their long side along it); cones stand on lane lines and kerbs.
    """
    vehicle = name in VEHICLES
    yaw_noise, turn = 0.03, None  # turn: heading relative to the street tangent; None = any heading
    if vehicle and attr != 'vehicle.parked':
        d, way = LANES[rng.integers(len(LANES))]
        d, turn = d + rng.normal(0.0, 0.25), 0.0 if way > 0 else math.pi
    elif vehicle:
        d, way = PARKING[rng.integers(len(PARKING))]
        way = -way if rng.random() < P_PARKED_REVERSED else way
        d, turn, yaw_noise = d + rng.normal(0.0, 0.15), 0.0 if way > 0 else math.pi, 0.08
    elif name in ('motorcycle', 'bicycle') and attr == 'cycle.with_rider':
        right = rng.random() < 0.5
        d = CURBS[0] + 0.9 if right else CURBS[1] - 0.9
        d, turn, yaw_noise = d + rng.normal(0.0, 0.2), 0.0 if right else math.pi, 0.05
    elif name == 'pedestrian' and attr == 'pedestrian.moving' and rng.random() < P_CROSSING:
        d, turn, yaw_noise = rng.uniform(*CURBS), rng.choice([0.5, -0.5]) * math.pi, 0.15
    elif name in ('motorcycle', 'bicycle', 'pedestrian'):
        d = rng.uniform(*SIDEWALKS[rng.integers(2)])
        if attr == 'pedestrian.moving':
            turn, yaw_noise = rng.choice([0.0, math.pi]), 0.15
    elif name == 'barrier':
        d = CURBS[0] + 0.4 if rng.random() < 0.5 else CURBS[1] - 0.4
        d, turn, yaw_noise = d + rng.normal(0.0, 0.1), 0.5 * math.pi, 0.05
    else:  # traffic_cone
        d = CONE_LINES[rng.integers(len(CONE_LINES))] + rng.normal(0.0, 0.2)
    xy, tangent = street.at(rng.uniform(0.0, street.length), d)
    yaw = rng.uniform(-np.pi, np.pi) if turn is None else tangent + turn + rng.normal(0.0, yaw_noise)
    return xy, float(np.arctan2(np.sin(yaw), np.cos(yaw)))


def sample_world(rng, ego, margin=REGION_MARGIN, max_tries=30, off_street=P_OFF_STREET):
    """Draw and place the objects of one scene around the ego track (see the module docstring).

    λ ~ U(GT_PER_FRAME) is the mean number of objects in the ±51.2 m square; a share `off_street`
    of it stands anywhere within `margin` of a keyframe ego position (area A: Poisson(off_street·λ·A/102.4²)
    objects, uniform, any heading), the rest on the street (length L: Poisson((1 - off_street)·λ·L/102.4)
    objects, placed by `street_spot`). off_street=1 gives the street-less world. Moving objects are placed
    first (their whole path must be clear), then by footprint size; an instance that finds no free spot in
    `max_tries` draws is dropped (rare).
    """
    if not 0.0 <= off_street <= 1.0:
        raise ValueError(f'off_street must be in [0, 1], got {off_street!r}')
    F = len(ego.xy)
    times = np.arange(F) * DT
    lam = rng.uniform(*GT_PER_FRAME)
    side = PC_RANGE[3] - PC_RANGE[0]
    lo, hi = ego.xy.min(0) - margin, ego.xy.max(0) + margin
    gx, gy = np.meshgrid(np.arange(lo[0] + 1, hi[0], 2.0), np.arange(lo[1] + 1, hi[1], 2.0))
    cells = np.stack([gx.ravel(), gy.ravel()], 1)
    near = np.zeros(len(cells), bool)
    for p in ego.xy:
        near |= ((cells - p) ** 2).sum(1) < margin ** 2
    street = Street(ego, margin)
    n_off = int(rng.poisson(off_street * lam / side ** 2 * near.sum() * 4.0))
    n = n_off + int(rng.poisson((1.0 - off_street) * lam / side * street.length))
    on_street = np.arange(n) >= n_off
    labels = rng.choice(len(CLASS_NAMES), size=n, p=CLASS_PROBS)
    size = np.array([_draw_size(rng, CLASS_NAMES[c]) for c in labels]).reshape(n, 3)
    yaw = rng.uniform(-np.pi, np.pi, n)
    moving = np.array([rng.random() < MOTION[CLASS_NAMES[c]][0] for c in labels], bool)
    speed = np.array([rng.uniform(*MOTION[CLASS_NAMES[c]][1]) if m else 0.0 for c, m in zip(labels, moving)])
    attrs = [attribute_of(CLASS_NAMES[c], m, rng) for c, m in zip(labels, moving)]
    brightness = rng.uniform(0.85, 1.1, n)
    half = size[:, [1, 0]] / 2 + OBJECT_GAP / 2  # (l/2, w/2) + half the clearance
    # The ego footprint at every keyframe, with its keep-out margin.
    ego_c = ego.xy + EGO_CENTER_X * np.stack([np.cos(ego.yaw), np.sin(ego.yaw)], 1)
    ego_half = np.array([EGO_LENGTH / 2 + EGO_MARGIN, EGO_WIDTH / 2 + EGO_MARGIN])
    order = sorted(range(n), key=lambda k: (not moving[k], -size[k, 0] * size[k, 1]))
    placed_xy = {}  # k -> (F, 2) centres at the keyframes
    for k in order:
        for _ in range(max_tries):
            t_ref = rng.uniform(0, times[-1]) if moving[k] else 0.0
            if on_street[k]:
                p, yaw_k = street_spot(CLASS_NAMES[labels[k]], attrs[k], street, rng)
            else:
                p, yaw_k = lo + rng.random(2) * (hi - lo), yaw[k]
            if (((ego.xy - p) ** 2).sum(1) >= margin ** 2).all():
                continue
            path = p + speed[k] * np.array([math.cos(yaw_k), math.sin(yaw_k)]) * (times - t_ref)[:, None]  # (F, 2)
            if rects_overlap(path, yaw_k, half[k], ego_c, ego.yaw, ego_half).any():
                continue
            if placed_xy:
                ids = np.fromiter(placed_xy, int)
                other = np.stack([placed_xy[j] for j in ids])  # (K, F, 2)
                radius = np.hypot(*half[ids].T) + np.hypot(*half[k])
                close = (((other - path) ** 2).sum(-1) < radius[:, None] ** 2).any(1)
                if close.any():
                    j = ids[close]
                    if rects_overlap(path, yaw_k, half[k], other[close], yaw[j][:, None], half[j][:, None]).any():
                        continue
            placed_xy[k], yaw[k] = path, yaw_k
            break
    keep = np.array(sorted(placed_xy), int)
    xy0 = np.array([placed_xy[k][0] for k in keep]).reshape(-1, 2)
    velocity = speed[keep, None] * np.stack([np.cos(yaw[keep]), np.sin(yaw[keep])], 1)
    return World(ego=ego, labels=labels[keep].astype(np.int64), size=size[keep], yaw=yaw[keep],
                 velocity=velocity.reshape(-1, 2), xy0=xy0, attrs=tuple(attrs[k] for k in keep),
                 brightness=brightness[keep], num_dropped=n - len(keep))


# What a scene description names, in nuScenes' words ("Parked cars, peds, turn right, ..."), and how:
# (phrase, class names, attribute or None for any). The most frequent three present are named.
SCENE_PHRASES = (('parked cars', VEHICLES, 'vehicle.parked'), ('moving traffic', VEHICLES, 'vehicle.moving'),
                 ('peds', ('pedestrian',), None), ('cyclists', ('bicycle', 'motorcycle'), 'cycle.with_rider'),
                 ('parked bikes', ('bicycle', 'motorcycle'), 'cycle.without_rider'),
                 ('barriers', ('barrier',), None), ('cones', ('traffic_cone',), None),
                 ('trucks', ('truck', 'trailer', 'construction_vehicle'), None), ('bus', ('bus',), None))


def describe_scene(world):
    """A nuScenes-style scene.description of one synthetic scene, written from its facts (GT encoder 'scene'
    format, gt_bev.py): the ego's speed ('ego waits' below 0.5 m/s mean, 'low speed' below 5, 'high speed'
    from 10 m/s), its turn (net heading change beyond ±30°: 'turn left' / 'turn right', else 'straight
    road'), then the three most frequent kinds of object of the scene (SCENE_PHRASES, at least 2 of each).
    E.g. 'Low speed, turn right, parked cars, peds, cones'."""
    ego = world.ego
    v = float(np.mean(ego.speed))
    parts = ['ego waits' if v < 0.5 else 'low speed' if v < 5 else 'moderate speed' if v < 10 else 'high speed']
    turn = math.degrees(float(np.sum(np.angle(np.exp(1j * np.diff(ego.yaw))))))
    parts.append('turn left' if turn > 30 else 'turn right' if turn < -30 else 'straight road')
    names = [CLASS_NAMES[k] for k in world.labels]
    counts = [sum(n in cls and (attr is None or a == attr) for n, a in zip(names, world.attrs))
              for _, cls, attr in SCENE_PHRASES]
    order = sorted(range(len(SCENE_PHRASES)), key=lambda k: -counts[k])
    parts += [SCENE_PHRASES[k][0] for k in order[:3] if counts[k] >= 2]
    text = ', '.join(parts)
    return text[0].upper() + text[1:]


#### Dataset ####


def renderer(scale=DEFAULT_SCALE, crop_top=0):
    """render.Renderer of the rig at `scale`, cropped: camera matrices, the rendered (kept rows) and padded sizes."""
    return Renderer(intrinsics(scale, crop_top), CAM2EGO, *image_sizes(scale, crop_top), PAD_U8)


SPLITS = ('train', 'val')


def _check(name, value, minimum, kind=int):
    """value (an int; with kind=float, a finite number) >= minimum, as kind; TypeError / ValueError naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer) if kind is int else (int, float)):
        raise TypeError(f'{name} must be {"an int" if kind is int else "a number"}, got {type(value).__name__}')
    if not math.isfinite(value) or value < minimum:
        raise ValueError(f'{name} must be {"" if kind is int else "a finite number "}>= {minimum}, got {value}')
    return kind(value)


class SyntheticScenes(torch.utils.data.Dataset):
    """num_scenes scenes x frames_per_scene keyframes; sample i = frame i % F of scene i // F.

    split 'train' or 'val' (disjoint scenes: the split is part of every scene's seed); seed >= 0;
    scale: image scale of 1600x900 (0.3 -> 480x270, padded 480x288); crop_top: rows cut at the top of the scaled
    image (the sky; image_sizes); noise_std: Gaussian pixel noise (0-255 units);
    cache_scenes: how many generated scenes to keep (a scene is ≈ 20 ms to generate).
    The same (split, seed, index) and settings always give bit-identical samples (cost: bench.py scenes_sample).
    """

    def __init__(self, split='train', num_scenes=10, frames_per_scene=20, seed=0, *, scale=DEFAULT_SCALE,
                 crop_top=0, noise_std=6.0, cache_scenes=64):
        if split not in SPLITS:
            raise ValueError(f'split must be one of {SPLITS}, got {split!r}')
        self.split = split
        self.num_scenes = _check('num_scenes', num_scenes, 1)
        self.frames_per_scene = _check('frames_per_scene', frames_per_scene, 1)
        self.seed = _check('seed', seed, 0)
        self.noise_std = _check('noise_std', noise_std, 0.0, float)
        self.cache_scenes = _check('cache_scenes', cache_scenes, 0)
        self.renderer = renderer(scale, crop_top)
        self.scale, self.crop_top = scale, crop_top
        self.img_shape, self.valid_shape = (self.renderer.H, self.renderer.W), (self.renderer.h, self.renderer.w)
        self.lidar2img = build_lidar2img(scale, crop_top)
        self._worlds = collections.OrderedDict()
        self._num_pts = {}  # index -> (M,) pixel counts of all scene objects (deterministic, so cacheable)

    def __len__(self):
        return self.num_scenes * self.frames_per_scene

    def _index(self, i):
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)):
            raise TypeError(f'index must be an int, got {type(i).__name__}')
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f'index {i} out of range for {n} samples')
        return divmod(int(i) % n, self.frames_per_scene)

    def _seed(self, scene, *stream):
        return np.random.default_rng([SPLITS.index(self.split), self.seed, scene, *stream])

    def world(self, scene):
        """The World of scene `scene` (built on first use, kept in a small LRU cache)."""
        if scene in self._worlds:
            self._worlds.move_to_end(scene)
            return self._worlds[scene]
        ego = sample_ego(self._seed(scene, 0), self.frames_per_scene)
        w = sample_world(self._seed(scene, 1), ego)
        if self.cache_scenes:
            self._worlds[scene] = w
            while len(self._worlds) > self.cache_scenes:
                self._worlds.popitem(last=False)
        return w

    def token(self, scene, frame):
        return f'{self.split}-{self.seed}-{scene:04d}-{frame:02d}'

    def frame_data(self, i, render=False):
        """Sample i as numpy arrays (float64 geometry and GT boxes; uint8 'img' when render)."""
        scene, frame = self._index(i)
        idx = scene * self.frames_per_scene + frame
        world = self.world(scene)
        ego, e2g = world.ego, world.ego2global(frame)
        M = len(world.yaw)
        boxes = boxes_from_global(world.centres(frame), world.size, yaw_to_quat(world.yaw),
                                  world.velocity, LIDAR2EGO, e2g)  # (M, 9)
        gt = np.nonzero((np.abs(boxes[:, 0]) < PC_RANGE[3]) & (np.abs(boxes[:, 1]) < PC_RANGE[4]))[0]
        out = {}
        if render or idx not in self._num_pts:
            ids, faces, _ = self.renderer.raycast(world, frame)
            self._num_pts[idx] = np.bincount(ids[ids >= 0], minlength=M).astype(np.int64)
            if render:
                out['img'] = self.renderer.shade(world, frame, ids, faces, self._seed(scene, 2, frame),
                                                 self.noise_std)
        F = self.frames_per_scene
        out.update({
            'img_shape': self.img_shape, 'valid_shape': self.valid_shape,
            'lidar2img': self.lidar2img.copy(), 'lidar2ego': LIDAR2EGO.copy(), 'ego2global': e2g,
            'can_bus': can_bus_vector(ego.xy[frame], ego.yaw[frame], ego.speed[frame], ego.yaw_rate[frame],
                                      ego.accel[frame]),
            'gt_boxes': boxes[gt], 'gt_labels': world.labels[gt], 'gt_attrs': [world.attrs[k] for k in gt],
            'gt_instance_ids': (scene * 100000 + gt).astype(np.int64), 'num_pts': self._num_pts[idx][gt],
            'sample_token': self.token(scene, frame), 'scene_token': f'{self.split}-{self.seed}-{scene:04d}',
            'prev_token': self.token(scene, frame - 1) if frame > 0 else '',
            'next_token': self.token(scene, frame + 1) if frame + 1 < F else '',
            'frame_idx': frame, 'scene_idx': scene, 'timestamp': scene * 1000.0 + frame * DT,
            'scene_description': describe_scene(world),
        })
        return out

    def sample(self, i, *, render=True, normalize=True):
        """Sample i as a dict of tensors (see the module docstring for the keys).

        render=False: no 'img' (num_pts is still exact: it reuses or runs the ray caster, not the shading).
        normalize=False: 'img' stays uint8 RGB (N, 3, H, W) for compact caching; normalize_images(img,
        valid_shape) turns it into the float32 input.
        """
        d = self.frame_data(i, render)
        if render:
            d['img'] = (normalize_images(d['img'], self.valid_shape) if normalize
                        else torch.from_numpy(d['img']))
        for k in ('lidar2img', 'lidar2ego', 'ego2global', 'can_bus'):
            d[k] = torch.from_numpy(d[k])
        d['gt_boxes'] = torch.from_numpy(d['gt_boxes'].astype(np.float32))
        for k in ('gt_labels', 'gt_instance_ids', 'num_pts'):
            d[k] = torch.from_numpy(d[k])
        return d

    def meta(self, i):
        """Sample i without the image (fast path for GT export)."""
        return self.sample(i, render=False)

    def pixel_counts(self, i):
        """(M,) int64: how many pixels show each object of sample i's scene, before the pc_range crop (the
        num_lidar_pts of nuscenes_data's export)."""
        scene, frame = self._index(i)
        idx = scene * self.frames_per_scene + frame
        if idx not in self._num_pts:
            self.frame_data(i)
        return self._num_pts[idx].copy()

    def __getitem__(self, i):
        return self.sample(i)


#### GT JSON (the evaluator's format, nuscenes_metrics.py) ####


def gt_json(ds):
    """{sample_token: {"ego_translation", "boxes": [...]}} for every sample of ds, global frame.

    Built with nuscenes_metrics.gt_entry from the float64 lidar-frame GT, so it round-trips with
    predictions exported by result_boxes. Boxes with num_pts = 0 are included (the evaluator drops them).
    """
    out = {}
    for i in range(len(ds)):
        d = ds.frame_data(i, render=False)
        out[d['sample_token']] = gt_entry(d['gt_boxes'], d['gt_labels'], d['gt_attrs'], d['num_pts'],
                                          d['lidar2ego'], d['ego2global'])
    return out


def write_gt_json(ds, path):
    """Write gt_json(ds) to path atomically (temp file in the same directory + os.replace)."""
    write_atomic(path, json.dumps(gt_json(ds)).encode())


#### Statistics and previews (the CLI) ####


def class_counts(frames):
    """Per class of a split's frames (frame_data dicts: gt_labels, gt_instance_ids, num_pts, scene_idx, gt_boxes
    (G, 9) lidar frame, lidar2ego, ego2global) -> {class: dict(instances, boxes, evaluated, moving, static)}:
    instances = unique (scene, instance id) seen (num_pts > 0) in some frame; boxes = GT boxes with num_pts > 0;
    evaluated = those also closer to the ego than the class range, the boxes the evaluator scores (the GT JSON's
    global centres, gt_entry -> boxes_to_global, and the evaluator's ego distance: the same float operations);
    moving / static = the unique instances of the evaluated boxes faster than STATIC_SPEED or not (Table 2;
    how many objects a class's AVE rests on)."""
    seen = {c: set() for c in CLASS_NAMES}
    kept = {(c, m): set() for c in CLASS_NAMES for m in ('moving', 'static')}
    boxes, evaluated = dict.fromkeys(CLASS_NAMES, 0), dict.fromkeys(CLASS_NAMES, 0)
    max_dist = np.array([CLASS_RANGE[c] for c in CLASS_NAMES])
    for d in frames:
        labels = np.asarray(d['gt_labels'], np.int64)
        if len(labels) == 0:
            continue
        ids, num_pts = np.asarray(d['gt_instance_ids']), np.asarray(d['num_pts'])
        t = boxes_to_global(d['gt_boxes'], d['lidar2ego'], d['ego2global'])['translation']
        ego = np.asarray(d['ego2global'], np.float64)[:3, 3]
        dx, dy = t[:, 0] - ego[0], t[:, 1] - ego[1]
        inside = np.sqrt(dx * dx + dy * dy) < max_dist[labels]
        fast = np.hypot(d['gt_boxes'][:, 7], d['gt_boxes'][:, 8]) > STATIC_SPEED
        for k, lab in enumerate(labels.tolist()):
            if num_pts[k] > 0:
                c, key = CLASS_NAMES[lab], (int(d['scene_idx']), int(ids[k]))
                seen[c].add(key)
                boxes[c] += 1
                if inside[k]:
                    evaluated[c] += 1
                    kept[c, 'moving' if fast[k] else 'static'].add(key)
    return {c: {'instances': len(seen[c]), 'boxes': boxes[c], 'evaluated': evaluated[c],
                'moving': len(kept[c, 'moving']), 'static': len(kept[c, 'static'])} for c in CLASS_NAMES}


def dataset_stats(ds, num_samples):
    """Per-sample statistics over the first num_samples samples (GT path only, no shading), and their
    class_counts."""
    frames = [ds.frame_data(i, render=False) for i in range(min(num_samples, len(ds)))]
    gt, vis, moving = [], [], []
    by_class, pts_class, vis_class = np.zeros((3, len(CLASS_NAMES)))  # GT boxes, their pixels, visible boxes
    for d in frames:
        gt.append(len(d['gt_labels']))
        vis.append(int((d['num_pts'] > 0).sum()))
        moving.extend(np.hypot(d['gt_boxes'][:, 7], d['gt_boxes'][:, 8]) > STATIC_SPEED)
        np.add.at(by_class, d['gt_labels'], 1)
        np.add.at(pts_class, d['gt_labels'], d['num_pts'])
        np.add.at(vis_class, d['gt_labels'], d['num_pts'] > 0)
    total = max(by_class.sum(), 1)
    return {'samples': len(frames), 'gt_per_sample': float(np.mean(gt)), 'gt_min': int(min(gt)),
            'gt_max': int(max(gt)), 'visible_per_sample': float(np.mean(vis)),
            'fraction_moving': float(np.mean(moving)) if moving else 0.0,
            'class_share': {c: float(by_class[k] / total) for k, c in enumerate(CLASS_NAMES)},
            'table2_share': {c: float(CLASS_PROBS[k]) for k, c in enumerate(CLASS_NAMES)},
            'mean_num_pts_visible': {c: float(pts_class[k] / max(vis_class[k], 1)) for k, c in enumerate(CLASS_NAMES)},
            'class_counts': class_counts(frames)}


def png_bytes(rgb):
    """An (h, w, 3) uint8 array as the bytes of a PNG file."""
    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(rgb, np.uint8)).save(buf, format='PNG')
    return buf.getvalue()


def preview(img_u8, valid_shape):
    """(N, 3, H, W) uint8 -> one (2h, 3w, 3) mosaic without the padding:
    FRONT_LEFT FRONT FRONT_RIGHT over BACK_LEFT BACK BACK_RIGHT."""
    x = np.asarray(img_u8)[:, :, :valid_shape[0], :valid_shape[1]].transpose(0, 2, 3, 1)
    return np.concatenate([np.concatenate([x[i] for i in row], 1) for row in ([2, 0, 1], [4, 3, 5])], 0)


def print_sample(d):
    """A sample dict on stdout, one key a line (the image as its shape): the CLIs' --example."""
    torch.set_printoptions(precision=3, sci_mode=False)
    for k, v in d.items():
        print(f'{k}: {tuple(v.shape) if k == "img" else v}')


def main(argv=None):
    p = Parser(prog='scenes.py', description='Synthetic nuScenes-shaped scenes: statistics, previews, GT JSON '
               '(python nuscenes_data.py DIR --export-synthetic writes them as a nuScenes dataroot).')
    p.add_argument('--split', default='train', help='train or val')
    p.add_argument('--num-scenes', type=int, default=10, help='scenes of --split')
    p.add_argument('--frames', type=int, default=20, help='keyframes per scene')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--scale', type=float, default=DEFAULT_SCALE)
    p.add_argument('--stats', type=int, default=0, metavar='N', help='print statistics over N samples')
    p.add_argument('--png', metavar='PATH', help='write a 6-camera mosaic of --index as PNG')
    p.add_argument('--index', type=int, default=0)
    p.add_argument('--example', action='store_true', help='print sample --index')
    p.add_argument('--gt-json', metavar='PATH', help="write the split's GT JSON")
    a = p.parse_args(argv)
    try:
        ds = SyntheticScenes(a.split, a.num_scenes, a.frames, a.seed, scale=a.scale)
        if (a.png or a.example) and not -len(ds) <= a.index < len(ds):
            raise ValueError(f'--index {a.index} out of range for {len(ds)} samples')
        if a.stats:
            print(json.dumps(dataset_stats(ds, a.stats), indent=1))
        if a.example:
            print_sample(ds.sample(a.index, normalize=False))
        if a.png:
            write_atomic(a.png, png_bytes(preview(ds.sample(a.index, normalize=False)['img'].numpy(), ds.valid_shape)))
        if a.gt_json:
            write_gt_json(ds, a.gt_json)
    except (ValueError, TypeError, OSError) as e:
        print(f'scenes.py: {e}', file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
