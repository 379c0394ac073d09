"""The synthetic cameras' pictures: per-pixel ray-box intersection with screen-space culling, then shading.

A world (scenes.World: M yaw-only boxes standing on the ground plane z = 0, the ego's track) is seen by N
pinhole cameras fixed on the ego. Each pixel centre casts a ray; the nearest box it hits (the slab test,
ray_box) colours it by class and face, the front face whitened so the heading shows; a ray that hits no box
shows the ground (faint tiles fixed in the global frame) or a sky gradient. Then fixed Gaussian noise and the
padding. Only the pixels inside each box's projected rectangle are tested (screen_rects); raycast(cull=False)
tests every pixel against every box, the slow reference the tests compare with.

Shape legend: N cameras, (h, w) the rendered size, (H, W) the padded size, M boxes, P rays.
The world's parts used here: ego2global(frame) (4, 4); ego.xy[frame] (2,) and ego.yaw[frame] (the ground
texture); centres(frame) (M, 3); size (M, 3) = (w, l, h); yaw (M,); labels (M,); brightness (M,).
"""
import math

import numpy as np

NEAR = 0.05  # near plane of the cameras, m (scenes.py keeps every object > 1 m from the ego)
# One distinct hue per class (RGB), far from the grey ground and the blue-white sky.
CLASS_COLORS = np.array([
    (30, 70, 255),    # car: blue
    (255, 130, 0),    # truck: orange
    (250, 220, 0),    # construction_vehicle: yellow
    (220, 20, 30),    # bus: red
    (140, 80, 30),    # trailer: brown
    (245, 245, 245),  # barrier: white
    (0, 210, 210),    # motorcycle: cyan
    (0, 140, 60),     # bicycle: dark green
    (230, 40, 220),   # pedestrian: magenta
    (160, 255, 40),   # traffic_cone: lime
], np.float32)
# Faces 0..5 = +x front (heading), -x back, +y left, -y right, +z top, -z bottom, as (mix with white,
# brightness): the front face is whitened so the heading shows; the others shade by face normal.
FACE_SHADING = ((0.6, 1.0), (0.0, 0.55), (0.0, 0.85), (0.0, 0.7), (0.0, 1.0), (0.0, 0.4))
GROUND_RGB = np.array((85, 85, 90), np.float32)
SKY_HORIZON_RGB, SKY_ZENITH_RGB = np.array((175, 200, 230), np.float32), np.array((95, 145, 220), np.float32)
TEXTURE_AMP, TEXTURE_RANGE, TEXTURE_PERIOD = 10.0, 20.0, 4.0  # faint ground tiles fixed in the global frame
NOISE_BANK_EXTRA = 1 << 16
_NOISE_BANKS = {}
# The 12 edges of a box as corner index pairs (corners in the order of LOCAL_CORNERS).
LOCAL_CORNERS = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8)
                   if np.abs(LOCAL_CORNERS[a] - LOCAL_CORNERS[b]).sum() == 1])


def object_palette(labels, brightness):
    """(M, 6, 3) float32 RGB of each object's six faces (class colour, brightness jitter, FACE_SHADING)."""
    base = CLASS_COLORS[labels] * np.asarray(brightness, np.float32)[:, None]
    faces = [(1 - mix) * base * gain + mix * 255.0 for mix, gain in FACE_SHADING]
    return np.clip(np.stack(faces, 1), 0, 255).astype(np.float32)


def ray_box(dirs, origin, half):
    """Slab test of rays o + t·d against an axis-aligned box |x_i| <= half_i (the box's own frame).

    dirs (P, 3), origin (3,), half (3,) -> hit (P,) bool, t (P,) entry parameter, face (P,) int8 (the entry
    face, numbered as FACE_SHADING). A hit needs t_in <= t_out and t_in > NEAR (in front of the camera).
    """
    with np.errstate(divide='ignore', invalid='ignore', over='ignore'):
        inv = 1.0 / dirs
        t1, t2 = (-half - origin) * inv, (half - origin) * inv
    t_near, t_far = np.fmin(t1, t2), np.fmax(t1, t2)
    axis = t_near.argmax(1)
    t_in = t_near.max(1)
    hit = (t_far.min(1) >= t_in) & (t_in > NEAR)
    face = (2 * axis + (dirs[np.arange(len(dirs)), axis] > 0)).astype(np.int8)
    return hit, t_in, face


class Renderer:
    """N pinhole cameras on the ego car: pixel rays, the static ground/sky background, the ray caster.

    K (N, 4, 4) camera matrices at the rendered size, cam2ego (N, 4, 4), valid_shape (h, w) the rendered
    size, padded_shape (H, W) >= it, pad_rgb (3,) uint8 colour of the padding. Pixel (u, v) (integers, (0, 0)
    the centre of the top-left pixel) has the camera-frame ray d = ((u - cx)/fx, (v - cy)/fy, 1), the inverse
    of K. The ray parameter t is therefore the camera depth z.
    """

    def __init__(self, K, cam2ego, valid_shape, padded_shape, pad_rgb):
        (self.h, self.w), (self.H, self.W) = valid_shape, padded_shape
        self.cam2ego, self.pad_rgb = np.asarray(cam2ego, np.float64), np.asarray(pad_rgb, np.uint8)
        self.fx, self.fy, self.cx, self.cy = K[:, 0, 0], K[:, 1, 1], K[:, 0, 2], K[:, 1, 2]
        u, v = np.meshgrid(np.arange(self.w, dtype=np.float64), np.arange(self.h, dtype=np.float64))
        self.dirs = np.stack([np.stack([(u - self.cx[i]) / self.fx[i], (v - self.cy[i]) / self.fy[i],
                                        np.ones_like(u)], -1) for i in range(len(K))])  # (N, h, w, 3)
        # Static background: the ego is always on the ground, yaw-only, so the ground z_ego = 0 is fixed
        # per camera. Rays going down hit it; the others show a sky gradient by elevation.
        d_ego = np.einsum('nij,nhwj->nhwi', self.cam2ego[:, :3, :3], self.dirs)
        o_ego = self.cam2ego[:, :3, 3][:, None, None, :]
        down = d_ego[..., 2] < 0
        with np.errstate(divide='ignore'):
            t_ground = np.where(down, -o_ego[..., 2] / np.where(down, d_ego[..., 2], -1.0), np.inf)
        hit_xy = o_ego[..., :2] + t_ground[..., None] * d_ego[..., :2]
        dist = np.linalg.norm(hit_xy - o_ego[..., :2], axis=-1)
        elev = np.arctan2(d_ego[..., 2], np.linalg.norm(d_ego[..., :2], axis=-1))
        sky_t = np.clip(elev / 0.6, 0, 1)[..., None]
        sky = (1 - sky_t) * SKY_HORIZON_RGB + sky_t * SKY_ZENITH_RGB
        haze = np.clip(dist / 300.0, 0, 0.6)[..., None]  # the ground fades into the horizon colour
        ground = (1 - haze) * GROUND_RGB + haze * SKY_HORIZON_RGB
        self.background = np.where(down[..., None], ground, sky).astype(np.float32)  # (N, h, w, 3)
        # Ground texture: per camera, the band of rows that holds ground within TEXTURE_RANGE.
        amp = np.where(down & (dist < TEXTURE_RANGE), TEXTURE_AMP * (1 - dist / TEXTURE_RANGE), 0.0)
        self.tex_bands = []  # (camera, first row, ego-frame ground xy (rows, w, 2) f32, amplitude (rows, w) f32)
        for c in range(len(K)):
            rows = np.nonzero((amp[c] > 0).any(1))[0]
            if len(rows):
                r0 = rows[0]
                xy = np.where(amp[c, r0:, :, None] > 0, hit_xy[c, r0:], 0.0)
                self.tex_bands.append((c, r0, xy.astype(np.float32), amp[c, r0:].astype(np.float32)))
        self.dirs = self.dirs.astype(np.float32)

    def box_frames(self, world, frame):
        """Per camera and object: rotation box->camera (N, M, 3, 3), translation (N, M, 3) (float64)."""
        g2c = np.linalg.inv(world.ego2global(frame) @ self.cam2ego)  # (N, 4, 4)
        c, s = np.cos(world.yaw), np.sin(world.yaw)
        R_b = np.zeros((len(world.yaw), 3, 3))
        R_b[:, 0, 0], R_b[:, 0, 1], R_b[:, 1, 0], R_b[:, 1, 1], R_b[:, 2, 2] = c, -s, s, c, 1.0
        R = np.einsum('nij,mjk->nmik', g2c[:, :3, :3], R_b)
        t = np.einsum('nij,mj->nmi', g2c[:, :3, :3], world.centres(frame)) + g2c[:, None, :3, 3]
        return R, t

    def screen_rects(self, R, t, size):
        """Pixel rectangles (N, M, 4) = (u0, u1, v0, v1), end-exclusive, covering each box's projection.

        The box is clipped at the near plane: the silhouette of the clipped (convex) box is the convex
        hull of its projected corners in front of the plane and of its edges' crossings of the plane.
        The rectangle is widened by one pixel each side (float safety) and clipped to the image.
        """
        ext = size[:, [1, 0, 2]]  # (l, w, h) along the box's local x, y, z
        corners = np.einsum('nmij,mkj->nmki', R, LOCAL_CORNERS[None] * ext[:, None]) + t[:, :, None]
        a, b = corners[:, :, EDGES[:, 0]], corners[:, :, EDGES[:, 1]]  # (N, M, 12, 3)
        za, zb = a[..., 2], b[..., 2]
        cross = (za > NEAR) != (zb > NEAR)
        with np.errstate(divide='ignore', invalid='ignore'):
            s = np.where(cross, (NEAR - za) / (zb - za), 0.0)
        pts = np.concatenate([corners, a + s[..., None] * (b - a)], 2)  # (N, M, 20, 3)
        valid = np.concatenate([corners[..., 2] > NEAR, cross], 2)
        z = np.where(valid, np.maximum(pts[..., 2], NEAR), 1.0)
        u = self.fx[:, None, None] * pts[..., 0] / z + self.cx[:, None, None]
        v = self.fy[:, None, None] * pts[..., 1] / z + self.cy[:, None, None]
        big = 1e9
        u0 = np.floor(np.clip(np.where(valid, u, big).min(-1), -big, big)) - 1
        u1 = np.floor(np.clip(np.where(valid, u, -big).max(-1), -big, big)) + 2
        v0 = np.floor(np.clip(np.where(valid, v, big).min(-1), -big, big)) - 1
        v1 = np.floor(np.clip(np.where(valid, v, -big).max(-1), -big, big)) + 2
        rect = np.stack([np.clip(u0, 0, self.w), np.clip(u1, 0, self.w),
                         np.clip(v0, 0, self.h), np.clip(v1, 0, self.h)], -1).astype(np.int64)
        empty = ~valid.any(-1) | (rect[..., 0] >= rect[..., 1]) | (rect[..., 2] >= rect[..., 3])
        rect[empty] = 0
        return rect

    def raycast(self, world, frame, cull=True):
        """Nearest box per pixel: ids (N, h, w) int32 (object index, -1 = none), faces (N, h, w) int8,
        depth (N, h, w) float32 (camera z of the hit, inf = none).

        cull=False tests every pixel against every box (the slow reference the tests compare with).
        """
        ncam = len(self.cam2ego)
        ids = np.full((ncam, self.h, self.w), -1, np.int32)
        faces = np.zeros((ncam, self.h, self.w), np.int8)
        depth = np.full((ncam, self.h, self.w), np.inf, np.float32)
        if len(world.yaw) == 0:
            return ids, faces, depth
        R, t = self.box_frames(world, frame)
        half = (world.size[:, [1, 0, 2]] / 2).astype(np.float32)
        rects = self.screen_rects(R, t, world.size) if cull else None
        for c in range(ncam):
            for m in range(len(world.yaw)):
                u0, u1, v0, v1 = rects[c, m] if cull else (0, self.w, 0, self.h)
                if u0 >= u1:
                    continue
                # The camera origin and the pixel rays in the box's frame: o' = -Rᵀt, d' = Rᵀd.
                origin = -(R[c, m].T @ t[c, m]).astype(np.float32)
                d = self.dirs[c, v0:v1, u0:u1].reshape(-1, 3) @ R[c, m].astype(np.float32)  # (P, 3)
                hit, t_in, face = ray_box(d, origin, half[m])
                shape = (v1 - v0, u1 - u0)
                hit, t_in, face = hit.reshape(shape), t_in.reshape(shape), face.reshape(shape)
                zb = depth[c, v0:v1, u0:u1]
                upd = hit & (t_in < zb)  # z-buffer: the nearest surface wins
                zb[upd] = t_in[upd]
                ids[c, v0:v1, u0:u1][upd] = m
                faces[c, v0:v1, u0:u1][upd] = face[upd]
        return ids, faces, depth

    def shade(self, world, frame, ids, faces, rng, noise_std):
        """uint8 RGB images (N, 3, H, W): background + ground texture, box faces, noise, mean-colour padding."""
        img = self.background.copy()
        ego_yaw, ego_xy = world.ego.yaw[frame], world.ego.xy[frame]
        cos, sin = np.float32(math.cos(ego_yaw)), np.float32(math.sin(ego_yaw))
        k = np.float32(2 * np.pi / TEXTURE_PERIOD)
        ox, oy = (np.float32(v % TEXTURE_PERIOD) for v in ego_xy)  # the tiles are periodic: keep float32 exact enough
        for c, r0, xy, amp in self.tex_bands:
            gx = cos * xy[..., 0] - sin * xy[..., 1] + ox
            gy = sin * xy[..., 0] + cos * xy[..., 1] + oy
            img[c, r0:] += (amp * np.cos(k * gx) * np.cos(k * gy))[..., None]
        seen = ids >= 0
        if seen.any():
            img[seen] = object_palette(world.labels, world.brightness)[ids[seen], faces[seen]]
        if noise_std > 0:
            n = img.size
            bank = _NOISE_BANKS.get(n)
            if bank is None:  # fixed Gaussian noise; each sample reads it at its own random offset
                bank = _NOISE_BANKS[n] = np.random.default_rng(20240617).standard_normal(
                    n + NOISE_BANK_EXTRA).astype(np.float32)
            off = int(rng.integers(0, NOISE_BANK_EXTRA))
            img += noise_std * bank[off:off + n].reshape(img.shape)
        np.clip(img + 0.5, 0, 255, out=img)
        out = np.empty((len(self.cam2ego), 3, self.H, self.W), np.uint8)
        out[:] = self.pad_rgb[None, :, None, None]
        out[:, :, :self.h, :self.w] = img.astype(np.uint8).transpose(0, 3, 1, 2)
        return out
