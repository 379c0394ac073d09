"""Benchmarks: `python bench.py [NAME ...]` runs the named benchmarks (all by default); `python bench.py train_step
--key=value ...` times the training step of `--tiny` with train.py's overrides.

Timings are medians over repeats in one run; ratios compare numbers taken in the same run.
"""
import sys
import time

BENCHES = {}


def bench(fn):
    """Register a benchmark under its function name."""
    BENCHES[fn.__name__] = fn
    return fn


def median_time(fn, repeats=5, warmup=1):
    """Median wall seconds of fn() over repeats, after warmup calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    times.sort()
    return times[len(times) // 2]


def alternating_medians(fns, repeats, warmup):
    """{name: median seconds} of fns {name: fn}, calls alternating ABBA, after warmup rounds."""
    import numpy as np
    names, times = list(fns), {n: [] for n in fns}
    for r in range(warmup + repeats):
        for n in (names if r % 2 == 0 else names[::-1]):
            t = time.perf_counter()
            fns[n]()
            if r >= warmup:
                times[n].append(time.perf_counter() - t)
    return {n: float(np.median(v)) for n, v in times.items()}


#### Efficiency of baseline vs CLIP-BEVFormer (experiments.py's efficiency table) ####

PROBE_STEPS = 3  # training steps of each memory probe


def machine_info():
    """'N CPU(s) (nproc), <CPU model>, torch X, Python Y' of this machine."""
    import os
    import platform
    import torch
    cpu = platform.processor() or 'unknown CPU'
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        nproc = len(os.sched_getaffinity(0))
    except AttributeError:
        nproc = os.cpu_count()
    return f'{nproc} CPU(s) (nproc), {cpu}, torch {torch.__version__}, Python {platform.python_version()}'


def build_trainer(cfg):
    """train.py's model construction: the seeded BEVFormer, the CLIP-BEVFormer wrapper, AdamW."""
    import config
    import torch
    import train
    torch.manual_seed(cfg.seed)
    model = config.build_model(cfg)
    trainer = train.CLIPBEVFormer(model, cfg)
    return trainer, train.make_optimizer(trainer, cfg)


def step0_batch(cfg):
    """train.py's first training batch (step 0, rank 0, one process), rendered -> (batch, num_norm)."""
    import config
    import torch
    import train
    mcfg = config.model_config(cfg)
    ds = train.synthetic_split(cfg, 'train')
    epoch, items = train.step_items(0, 0, 1, cfg, len(ds))
    queues = [[ds.sample(j, normalize=False) for j in train.training_queue(i, epoch, cfg, mcfg)]
              for i in items]
    batch = train.make_batch(queues, torch.device('cpu'))
    num_gt = float(sum(len(b) for b in batch['gt_labels']))
    return batch, torch.tensor(num_gt).clamp(min=1.0)


def val_frames(cfg):
    """Val frames 0 and 1 of scene 0 as inference inputs (img, lidar2img, can_bus in delta form)."""
    import config
    import train
    if cfg.frames_per_scene < 2:
        raise config.UsageError('the efficiency measurement needs frames_per_scene >= 2 (a frame with history)')
    ds = train.synthetic_split(cfg, 'val')
    cb, _ = train.queue_can_bus([ds[0], ds[1]])
    return [(ds[i]['img'][None], ds[i]['lidar2img'].float()[None], cb[i:i + 1]) for i in (0, 1)]


def _rss_mb(key):
    """VmRSS / VmHWM of this process from /proc/self/status, in MB."""
    with open('/proc/self/status') as f:
        for line in f:
            if line.startswith(key + ':'):
                return int(line.split()[1]) / 1024
    raise OSError(f'{key} not in /proc/self/status')


def memory_probe(variant, argv):
    """Subprocess body (a fresh process per variant): build the model and the batch of the train.py command
    line argv, then run PROBE_STEPS training steps -> RSS in MB.

    Rendering the batch can peak above the training steps, so the peak is reset before the steps (Linux
    /proc/self/clear_refs '5' resets VmHWM): step_peak = VmHWM after the steps, step_growth = step_peak −
    VmRSS before them. (ru_maxrss also keeps the maximum of exited threads, so it is not reset reliably.)
    Without that reset (peak_reset False) the step peak is ru_maxrss, the whole-process peak, and the
    growth a lower bound.
    """
    import torch
    import train
    from utils import peak_rss_mb
    _, cfg, _ = train.parse_args(argv)
    torch.set_num_threads(cfg.threads or 1)
    torch.set_flush_denormal(True)  # as train.py runs
    trainer, optimizer = build_trainer(cfg)
    trainer.train()
    batch, _ = step0_batch(cfg)
    setup_peak = peak_rss_mb()  # None on Windows (no resource module): this probe needs Linux or macOS
    try:
        with open('/proc/self/clear_refs', 'w') as f:
            f.write('5')
        before, reset = _rss_mb('VmRSS'), True
    except OSError:
        before, reset = setup_peak, False
    for _ in range(PROBE_STEPS):
        train.train_step(trainer, optimizer, None, batch, cfg)
    step_peak = _rss_mb('VmHWM') if reset else peak_rss_mb()
    return {'variant': variant, 'setup_peak_mb': setup_peak, 'rss_before_steps_mb': before,
            'step_peak_mb': step_peak, 'step_growth_mb': step_peak - before, 'peak_reset': reset}


def measure_efficiency(argvs, threads, repeats, warmup=2, log=print, memory=True):
    """Baseline vs CLIP-BEVFormer -> dict: parameter counts, inference ms per sample and training ms per step
    (medians, the two models alternating) and, with memory, peak memory (one `memory_probe` subprocess per variant).

    argvs: {'baseline': train.py argv, 'clip': train.py argv}, the two command lines (same preset, seed and
    overrides) whose configs are measured; threads: torch threads here and in the probes."""
    import config
    import torch
    import train
    torch.set_num_threads(threads)
    torch.set_flush_denormal(True)  # as train.py runs: denormal AdamW moments would otherwise slow the steps
    cfgs = {v: train.parse_args(a)[1] for v, a in argvs.items()}
    built = {v: build_trainer(cfgs[v]) for v in cfgs}
    res = {v: {'inference_params': sum(p.numel() for p in t.model.parameters()),
               'training_only_params': sum(p.numel() for m in t.gt_modules().values() for p in m.parameters())}
           for v, (t, _) in built.items()}
    # inference: the same two val frames for both models; the history BEV is each model's own frame-0 BEV
    (img0, l2i0, cb0), (img1, l2i1, cb1) = val_frames(cfgs['clip'])
    exists = torch.tensor([True])
    infer = {}
    for v, (t, _) in built.items():
        m = t.model.eval()
        with torch.no_grad():
            prev = m.encode(img0, l2i0, cb0)

        def run(m=m, prev=prev):
            with torch.no_grad():
                out = m(img1, l2i1, cb1, prev, exists)
                m.get_bboxes(out['cls_logits'], out['box_code'])
        infer[v] = run
    log(f'efficiency: inference, {repeats} repeats per model')
    for v, sec in alternating_medians(infer, repeats, warmup).items():
        res[v]['infer_ms'] = sec * 1e3
    # training: train.py's step-0 batch, the same for both
    batch, _ = step0_batch(cfgs['clip'])
    steps = {}
    for v, (t, opt) in built.items():
        t.train()
        steps[v] = (lambda t=t, opt=opt, cfg=cfgs[v]: train.train_step(t, opt, None, batch, cfg))
    log(f'efficiency: training steps, {repeats} repeats per model')
    for v, sec in alternating_medians(steps, repeats, warmup).items():
        res[v]['train_ms'] = sec * 1e3
    if memory:  # one fresh process per variant
        for v, argv in argvs.items():
            log(f'efficiency: peak memory of {v} (subprocess)')
            try:
                res[v]['memory'] = in_subprocess('memory_probe', v, [*argv, f'--threads={threads}'])
            except RuntimeError as e:
                raise RuntimeError(f'memory probe of {v} failed ({e})') from None
    res.update({'threads': threads, 'repeats': repeats, 'warmup': warmup,
                'history_frames': config.model_config(cfgs['clip']).queue_length - 1,
                'gt_boxes': int(sum(len(b) for b in batch['gt_labels'])), 'probe_steps': PROBE_STEPS,
                'equal_inference_params': res['baseline']['inference_params'] == res['clip']['inference_params'],
                'machine': machine_info(), 'when': time.strftime('%Y-%m-%d %H:%M')})
    return res


def in_subprocess(name, *args, timeout=None):
    """bench.<name>(*args) in a fresh Python process (its own memory peak; a model too large for this machine ends
    that process, not this one) -> what it returns, through JSON. RuntimeError('exit N: the last line of its
    stderr') when it fails; subprocess.TimeoutExpired past timeout s."""
    import json
    import os
    import subprocess
    code = f'import bench, json, sys; print(json.dumps(bench.{name}(*json.loads(sys.argv[1]))))'
    proc = subprocess.run([sys.executable, '-c', code, json.dumps(args)], capture_output=True, text=True,
                          cwd=os.path.dirname(os.path.abspath(__file__)), timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f'exit {proc.returncode}: ' + (proc.stderr.strip().splitlines() or ['no output'])[-1])
    return json.loads(proc.stdout.strip().splitlines()[-1])


PAPER_PRESETS = ('bevformer-tiny', 'bevformer-base')  # the efficiency table's rows of the paper's models (Table 7)
PAPER_REPEATS, PAPER_WARMUP = 2, 1                    # a bevformer-base training step takes minutes on a CPU


def paper_efficiency(preset, threads, repeats=PAPER_REPEATS, warmup=PAPER_WARMUP, log=print):
    """One row of the paper's models for the efficiency table: measure_efficiency of `--preset preset --baseline`
    vs `--preset preset` (seed 0, batch 1, the preset's own image size and history) without the memory probes ->
    inference parameters, CPU ms per frame, training ms per step of each (the GT flow's overhead is their ratio)."""
    argvs = {'baseline': ['--preset', preset, '--baseline'], 'clip': ['--preset', preset]}
    return {**measure_efficiency(argvs, threads, repeats, warmup, log=log, memory=False), 'preset': preset}


#### Metrics (nuscenes_metrics.py) ####

# nuScenes v1.0-trainval: each class's share (%) of all annotated boxes and its mean size (w, l, h), in
# CLASS_NAMES order.
METRICS_CLASS_SHARE = (43.56, 7.82, 1.30, 1.44, 2.20, 13.43, 1.11, 1.05, 19.44, 8.65)
METRICS_CLASS_SIZE = ((1.95, 4.62, 1.73), (2.51, 6.93, 2.84), (2.85, 6.37, 3.19), (2.93, 11.07, 3.47),
                      (2.90, 12.29, 3.87), (2.53, 0.50, 0.98), (0.77, 2.11, 1.47), (0.60, 1.70, 1.28),
                      (0.67, 0.73, 1.77), (0.41, 0.41, 1.07))


def metrics_bench_input(folder, n_samples=500, n_gt=40, n_pred=100, seed=0):
    """The metrics benchmark's input: n_samples × n_gt GT; predictions are noisy copies (≈20 % misses, ≈15 %
    duplicates) topped up with false positives to n_pred per sample. Writes (results.json, gt.json)."""
    import json
    import os
    import numpy as np
    import nuscenes_metrics as nm
    rng = np.random.default_rng(seed)
    share = np.array(METRICS_CLASS_SHARE) / sum(METRICS_CLASS_SHARE)
    gt, results = {}, {}

    def boxes(label, xy, size, yaw, vel):
        out = []
        for i, c in enumerate(label.tolist()):
            name = nm.CLASS_NAMES[c]
            out.append({'translation': [xy[i, 0], xy[i, 1], 0.9], 'size': size[i].tolist(),
                        'rotation': nm.yaw_to_quat(yaw[i]).tolist(), 'velocity': vel[i].tolist(),
                        'detection_name': name, 'attribute_name': nm.default_attribute(name, vel[i])})
        return out

    for s in range(n_samples):
        tok = f'{s:032x}'
        ego = rng.uniform(0, 2000, 2)
        label = rng.choice(len(share), n_gt, p=share)
        xy = ego + rng.uniform(-50, 50, (n_gt, 2))
        size = np.array(METRICS_CLASS_SIZE)[label] * rng.uniform(0.8, 1.2, (n_gt, 3))
        yaw, vel = rng.uniform(-np.pi, np.pi, n_gt), rng.normal(0, 2, (n_gt, 2))
        g = boxes(label, xy, size, yaw, vel)
        for b in g:
            b['num_pts'] = int(rng.integers(1, 500))
        gt[tok] = {'ego_translation': [ego[0], ego[1], 0.0], 'boxes': g}
        src = np.flatnonzero(rng.random(n_gt) > 0.2)                        # ≈20 % misses
        src = np.concatenate([src, src[rng.random(len(src)) < 0.15]])       # ≈15 % duplicates
        k, n_fp = len(src), n_pred - len(src)
        p = boxes(np.concatenate([label[src], rng.choice(len(share), n_fp, p=share)]),
                  np.concatenate([xy[src] + rng.normal(0, 0.6, (k, 2)), ego + rng.uniform(-50, 50, (n_fp, 2))]),
                  np.concatenate([size[src] * rng.uniform(0.85, 1.15, (k, 3)),
                                  np.array(METRICS_CLASS_SIZE)[rng.integers(0, 10, n_fp)]]),
                  np.concatenate([yaw[src] + rng.normal(0, 0.3, k), rng.uniform(-np.pi, np.pi, n_fp)]),
                  np.concatenate([vel[src] + rng.normal(0, 0.5, (k, 2)), rng.normal(0, 2, (n_fp, 2))]))
        score = np.concatenate([rng.beta(5, 2, k), rng.beta(2, 5, n_fp)])
        for b, sc in zip(p, score.tolist()):
            b.update(sample_token=tok, detection_score=sc)
        results[tok] = [p[i] for i in rng.permutation(len(p))]
    os.makedirs(folder, exist_ok=True)
    paths = os.path.join(folder, 'results.json'), os.path.join(folder, 'gt.json')
    for path, data in zip(paths, ({'meta': {'use_camera': True, 'use_lidar': False}, 'results': results}, gt)):
        with open(path, 'w') as f:
            json.dump(data, f)
    return paths


@bench
def metrics_eval(sizes=(125, 250, 500), repeats=5):
    """Whole process `python nuscenes_metrics.py RESULTS --gt GT --no-filter` (imports + load + evaluate)
    on metrics_bench_input at `sizes` samples (cost should be linear), against the devkit's whole process
    on the largest input when DEVKIT_PYTHON names a python with nuscenes-devkit 1.2.0."""
    import os
    import subprocess
    import tempfile
    script = os.path.join(os.path.dirname(os.path.abspath(__file__)), 'nuscenes_metrics.py')
    with tempfile.TemporaryDirectory() as tmp:
        for n in sizes:
            res, gt = metrics_bench_input(os.path.join(tmp, str(n)), n_samples=n)
            cmd = [sys.executable, script, res, '--gt', gt, '--no-filter', '--out', os.path.join(tmp, 'm.json')]
            t = median_time(lambda: subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL), repeats=repeats)
            print(f'nuscenes_metrics.py, {n} samples × 40 GT × 100 predictions: {t:.3f} s '
                  f'({t / n * 1e3:.2f} ms/sample)')
        devkit = os.environ.get('DEVKIT_PYTHON')
        if not devkit:
            print('devkit: not timed (set DEVKIT_PYTHON to a python with nuscenes-devkit 1.2.0)')
            return
        from tests.test_metrics import DEVKIT_ADAPTER
        cmd = [devkit, '-c', DEVKIT_ADAPTER, res, gt, '--no-filter']
        t_dev = median_time(lambda: subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL), repeats=repeats)
        print(f'nuscenes-devkit 1.2.0 whole process, {sizes[-1]} samples: {t_dev:.3f} s; ratio {t_dev / t:.1f}x')


#### Synthetic scenes (scenes.py) ####


@bench
def scenes_sample(num_scenes=10, frames=20, every=5, repeats=3):
    """ms per sample of scenes.SyntheticScenes at the default scale (0.3: 480x270 x 6 cameras), one thread
    (as a data-loading worker), over every `every`-th sample: ds[i] (ray casting + shading + normalization), the
    uint8 render, the GT path (ray casting for num_pts, no shading), the GT path with num_pts cached, and the world
    generation per scene. The thread count is restored after, so the benchmarks that follow run with torch's
    default."""
    import torch
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        _scenes_sample(num_scenes, frames, every, repeats)
    finally:
        torch.set_num_threads(threads)


def _scenes_sample(num_scenes, frames, every, repeats):
    import scenes
    ds = scenes.SyntheticScenes('train', num_scenes=num_scenes, frames_per_scene=frames, seed=0)
    idx = list(range(0, len(ds), every))
    fresh = scenes.SyntheticScenes('train', num_scenes=num_scenes, frames_per_scene=frames, seed=0, cache_scenes=0)
    world = median_time(lambda: [fresh.world(s) for s in range(num_scenes)], repeats=repeats, warmup=0) / num_scenes
    for s in range(num_scenes):
        ds.world(s)

    def meta_uncached():
        ds._num_pts.clear()  # the num_pts cache is filled by rendering; empty it to time the ray casting
        for i in idx:
            ds.meta(i)

    rows = [('ds[i] (render + normalize)', lambda: [ds[i] for i in idx]),
            ('sample(i, normalize=False) (uint8)', lambda: [ds.sample(i, normalize=False) for i in idx]),
            ('meta(i), num_pts computed', meta_uncached),
            ('meta(i), num_pts cached', lambda: [ds.meta(i) for i in idx])]
    for name, fn in rows:
        print(f'  {name:38s} {median_time(fn, repeats=repeats) / len(idx) * 1e3:7.2f} ms/sample')
    print(f'  {"world generation":38s} {world * 1e3:7.2f} ms/scene ({frames} keyframes)')


@bench
def nuscenes_sample(frames=4, export_scale=1.0, repeats=3):
    """ms per sample of nuscenes_data.NuScenesDataset on one thread, on a dataroot of nuScenes-sized images: the
    synthetic world exported at export_scale (1.0: 6 x 1600x900 JPEG per sample; 1 scene x `frames` keyframes),
    read at the default scale 0.3 (decode + resize + pad + normalize), as uint8, and meta(i) (tables only)."""
    import os
    import tempfile
    import torch
    import nuscenes_data
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            root = os.path.join(tmp, 'nuscenes')
            nuscenes_data.export_synthetic(root, 'v1.0-mini', 1, 1, frames, scale=export_scale)
            ds = nuscenes_data.NuScenesDataset(root, 'v1.0-mini', 'mini_train')
            idx = range(len(ds))
            jpgs = [os.path.join(root, sd['filename']) for s in ds.samples for sd in s['cams']]
            w, h = ds.samples[0]['cams'][0]['width'], ds.samples[0]['cams'][0]['height']
            print(f'  {len(jpgs)} JPEGs of {w}x{h}, mean {sum(map(os.path.getsize, jpgs)) / len(jpgs) / 1e3:.0f} kB '
                  f'(decoding time grows with the file size)')
            rows = [(f'ds[i] ({w}x{h} JPEG -> 480x270, normalized)', lambda: [ds[i] for i in idx]),
                    ('sample(i, normalize=False) (uint8)', lambda: [ds.sample(i, normalize=False) for i in idx]),
                    ('meta(i) (no image)', lambda: [ds.meta(i) for i in idx])]
            for name, fn in rows:
                print(f'  {name:46s} {median_time(fn, repeats=repeats) / len(idx) * 1e3:7.2f} ms/sample')
    finally:
        torch.set_num_threads(threads)


#### Model (bevformer.py) ####


def _model_bench_geometry(side, scale=0.5, img_shape=(480, 800)):
    """TSA/SCA inputs of a side×side BEV on the nuScenes rig (scenes.build_lidar2img at `scale`)."""
    import torch
    import bevformer as bf
    import scenes
    l2i = torch.tensor(scenes.build_lidar2img(scale), dtype=torch.float32)[None]
    ref2 = bf.reference_points_2d(side, side, 1, 'cpu', torch.float32)
    hyb = bf.hybrid_reference(ref2, torch.tensor([[0.01, 0.02]]), torch.tensor([True]))
    ref_cam, mask = bf.point_sampling(bf.reference_points_3d(side, side, 4, 1, 'cpu', torch.float32),
                                      bf.PRESETS['bevformer-tiny'].pc_range, l2i, img_shape)
    return hyb, ref_cam, mask


@bench
def sca_tsa_scaling(sides=(25, 50, 100), repeats=15):
    """Forward time of one TSA and one SCA layer (bevformer-tiny widths: C = 256, 8 heads, TSA 4 / SCA 8
    points, B = 1, eval, no grad; SCA on the nuScenes rig at 800×480 with a 15×25 feature map) at side² BEV
    queries (25², 50², 100²), and the least-squares log-log exponent of time against Q (target <= 1.1)."""
    import numpy as np
    import torch
    import bevformer as bf
    torch.manual_seed(0)
    C = 256
    tsa = bf.TemporalSelfAttention(C, 8, 1, 4).eval()
    sca = bf.SpatialCrossAttention(C, 8, 1, 8, 4).eval()
    value = torch.randn(6, 15 * 25, C)
    qs, t_tsa, t_sca = [], [], []
    for side in sides:
        Q = side * side
        hyb, ref_cam, mask = _model_bench_geometry(side)
        q, pos, prev = torch.randn(1, Q, C), torch.randn(1, Q, C), torch.randn(1, 2, Q, C)
        exists = torch.tensor([True])
        with torch.no_grad():
            # 15 repeats: the small sizes (~10 ms) decide the fitted exponent, and 5 left it noisy (±0.15)
            t_tsa.append(median_time(lambda: tsa(q, pos, prev, exists, hyb, [(side, side)]), repeats, warmup=2))
            t_sca.append(median_time(lambda: sca(q, value, ref_cam, mask, [(15, 25)]), repeats, warmup=2))
        qs.append(Q)
        hits = mask.any(-1).sum().item()
        print(f'  Q = {side}² = {Q:6d}: TSA {t_tsa[-1] * 1e3:8.2f} ms ({t_tsa[-1] / Q * 1e6:5.2f} µs/query)   '
              f'SCA {t_sca[-1] * 1e3:8.2f} ms ({t_sca[-1] / Q * 1e6:5.2f} µs/query; '
              f'camera hits {hits / Q:.2f} per query)')
    for name, ts in (('TSA', t_tsa), ('SCA', t_sca)):
        print(f'  {name} fitted exponent (time ∝ Q^k): k = {np.polyfit(np.log(qs), np.log(ts), 1)[0]:.2f}')


@bench
def tiny_step(overrides=None, repeats=5):
    """The `tiny` preset on random normalized images with the nuScenes rig at the preset's size (480×192: scale
    0.3 less the sky's 78 rows): inference forward (eval, no grad) and training forward+backward (train mode) in ms
    per sample at B = 1 and 2, and a training-like step at B = 1: history_bev over the preset's queue_length - 1 frames
    + forward + backward of the current frame. The loss is a stand-in (mean of the outputs); Hungarian
    matching is timed in matcher_gt_flow, the whole train.py step in train_step. overrides: BEVFormerConfig fields."""
    import torch
    import bevformer as bf
    import scenes
    torch.manual_seed(0)
    cfg = bf.get_config('tiny', **(overrides or {}))
    model = bf.BEVFormer(cfg)
    scale = cfg.img_size[1] / scenes.FULL_SIZE[1]
    crop = max(0, scenes.image_sizes(scale)[0][0] - cfg.img_size[0])  # the rows above img_size's: cut at the top
    print(f'  torch threads {torch.get_num_threads()}, parameters {sum(p.numel() for p in model.parameters()):,d}, '
          f'images {cfg.img_size[1]}x{cfg.img_size[0]} (scale {scale:g}' + (f', top {crop} rows cut)' if crop else ')'))
    rig = torch.tensor(scenes.build_lidar2img(scale, crop), dtype=torch.float32)
    for B in (1, 2):
        img, _, can_bus = bf.random_inputs(cfg, B)
        l2i = rig[None].repeat(B, 1, 1, 1)
        prev, exists = torch.randn(B, cfg.bev_h * cfg.bev_w, cfg.embed_dims), torch.ones(B, dtype=torch.bool)

        def train_fb():
            out = model(img, l2i, can_bus, prev, exists)
            (out['cls_logits'].sigmoid().mean() + out['box_code'].abs().mean()).backward()
        model.eval()
        with torch.no_grad():
            t_fwd = median_time(lambda: model(img, l2i, can_bus, prev, exists), repeats)
        model.train()
        t_fb = median_time(train_fb, repeats)
        print(f'  B = {B}: forward {t_fwd / B * 1e3:7.1f} ms/sample, forward+backward {t_fb / B * 1e3:7.1f} ms/sample')
    img, _, can_bus = bf.random_inputs(cfg, 1)
    Th = cfg.queue_length - 1  # history frames (T' = T - 1 in bevformer.py's legend)
    hist_img, hist_l2i = img[:, None].repeat(1, Th, 1, 1, 1, 1), rig[None, None].repeat(1, Th, 1, 1, 1)
    hist_cb, hist_exists = can_bus[:, None].repeat(1, Th, 1), torch.tensor([[False] + [True] * (Th - 1)])

    def step():
        prev = model.history_bev(hist_img, hist_l2i, hist_cb, hist_exists)
        out = model(img, rig[None], can_bus, prev, torch.tensor([True]))
        (out['cls_logits'].sigmoid().mean() + out['box_code'].abs().mean()).backward()
    print(f'  training-like step ({Th} history frame(s) + current, B = 1): {median_time(step, repeats) * 1e3:7.1f} ms')


#### Matcher and GT flow (matcher.py, gt_bev.py, gt_qi.py) ####


@bench
def matcher_gt_flow(queries=900, gt=40, width=256, repeats=5):
    """bevformer-tiny's sizes: Q = 900 queries, K = 10, 6 decoder layers, B = 2 samples with 40 GT each, C = 256,
    a 50×50 BEV."""
    import torch
    import matcher
    import gt_bev
    import gt_qi
    from bevformer import encode_boxes
    torch.manual_seed(0)
    L, B, Q, K, G, C = 6, 2, queries, 10, gt, width
    cls, box = torch.randn(L, B, Q, K), torch.randn(L, B, Q, 10)
    labels = [torch.randint(0, K, (G,)) for _ in range(B)]
    raw = [torch.cat([torch.rand(G, 3) * 80 - 40, torch.rand(G, 3) * 4 + 0.5, torch.rand(G, 3)], 1) for _ in range(B)]
    codes = [encode_boxes(r) for r in raw]
    m = matcher.HungarianMatcher()
    t = median_time(lambda: m.match_batch(cls[-1], box[-1], labels, codes), repeats)
    print(f'match_batch, one layer (B={B}, Q={Q}, G={G}/sample): {t * 1e3:.2f} ms')
    t = median_time(lambda: matcher.detection_losses(cls, box, labels, codes, matcher=m), repeats)
    print(f'detection_losses, {L} layers incl. matching: {t * 1e3:.2f} ms')
    gtb = gt_bev.GTBEV(K, C)
    bev = torch.randn(B, C, 50, 50, requires_grad=True)
    beta, bidx, bcat, _ = gtb.encode(labels, raw)

    def gt_bev_step():
        gtb.loss(bev, bcat, bidx, beta).backward(retain_graph=True)
    t = median_time(gt_bev_step, repeats)
    print(f'GT-BEV loss forward+backward (N={B * G}, grid 4): {t * 1e3:.2f} ms')
    valid = gt_qi.GTQueries(C, reference='centre')(beta, bidx, bcat, B)['valid']  # only the slots
    t = median_time(lambda: gt_qi.build_self_attn_mask(Q, valid), repeats)
    print(f'GT-QI self-attention mask of the [learned ‖ GT] pass (B={B}, Q={Q}, G={G}): {t * 1e3:.2f} ms')


@bench
def lm_gt_encoders(sentences=64, preset='tiny', small=False, rounds=4):
    """The LM GT encoders (gt_bev.py; needs requirements-lm.txt): sentences/s of each frozen backend on
    semantic-format GT sentences (minilm: the real packaged weights; clip: an RN101-sized text tower,
    width 512, 12 layers, random weights, OpenAI's BPE; gpt2: a GPT-2-small-sized random model fed the same
    BPE, so its cost is GPT-2's, its vocabulary CLIP's; small: both 2 layers of width 64), the precompute over a
    1-scene train split of `preset` (meta, no rendering), and its train.py step (train.train_step on the rendered
    step-0 batch) with the MLP vs the cached MiniLM encoder, alternated over `rounds`."""
    import config
    from dataclasses import replace

    import torch
    import transformers
    import gt_bev
    import train
    from nuscenes_metrics import CLASS_NAMES
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    n = sentences
    labels = torch.randint(0, 10, (n,), generator=g)
    boxes = torch.cat([torch.rand(n, 2, generator=g) * 80 - 40, torch.rand(n, 1, generator=g) * 2 - 1,
                       torch.rand(n, 3, generator=g) * 4 + 0.5, torch.rand(n, 3, generator=g) * 6 - 3], 1)
    sentences = gt_bev.gt_sentences('semantic', labels, boxes, CLASS_NAMES)
    print(f'  torch threads {torch.get_num_threads()}, {len(sentences)} semantic sentences, e.g. {sentences[0]!r}')
    backends = {'minilm': gt_bev.build_text_backend('minilm')}
    try:
        tok = gt_bev.clip_tokenizer_from_bpe(gt_bev.openclip_bpe_file())
        width, layers = (64, 2) if small else (512, 12)
        clip_cfg = transformers.CLIPTextConfig(vocab_size=49408, hidden_size=width, intermediate_size=4 * width,
                                               projection_dim=width, num_hidden_layers=layers, num_attention_heads=8,
                                               max_position_embeddings=77, hidden_act='quick_gelu',
                                               bos_token_id=49406, eos_token_id=49407, pad_token_id=49407)
        backends['clip'] = gt_bev.LMTextBackend('clip', transformers.CLIPTextModelWithProjection(clip_cfg),
                                                tok, 'eos', 77)
        gpt_tok = gt_bev.clip_tokenizer_from_bpe(gt_bev.openclip_bpe_file(), 1024)
        gpt_size = dict(n_embd=64, n_layer=2, n_head=4) if small else {}
        backends['gpt2'] = gt_bev.LMTextBackend('gpt2', transformers.GPT2Model(transformers.GPT2Config(
            vocab_size=49408, bos_token_id=49406, eos_token_id=49407, **gpt_size)), gpt_tok, 'last', 1024)
    except ImportError as e:
        print(f'  clip, gpt2 skipped: {e}')
    for name, b in backends.items():
        t = median_time(lambda: b.encode(sentences), repeats=1, warmup=0)  # one batch of n: seconds on a CPU
        print(f'  {name:7s} D = {b.dim:4d}: {len(sentences) / t:7.1f} sentences/s')
    tiny = config.TRAIN_PRESETS[preset]
    ds = train.synthetic_split(replace(tiny, train_scenes=1), 'train')
    enc = gt_bev.build_gt_encoder('minilm', 'semantic', embed_dims=256)
    n, sec = enc.precompute(train.training_gt_texts(ds), total=len(ds), progress=False)
    print(f'  precompute minilm semantic, {len(ds)} train samples: {n} sentences ({len(enc.cache.mem)} distinct) '
          f'in {sec:.1f} s ({len(ds) / sec:.2f} samples/s, meta included)')
    steps = {}
    for name, c in (('mlp', tiny), ('minilm', replace(tiny, gt_encoder='minilm', gt_format='semantic'))):
        trainer, opt = build_trainer(c)
        batch, _ = step0_batch(c)
        if name == 'minilm':
            trainer.gt_bev.encoder.features(batch['gt_labels'][0], batch['gt_boxes'][0])  # the step's GT cached
        steps[name] = (trainer, opt, c, batch)
    times = {k: [] for k in steps}
    for _ in range(rounds):  # alternate the two, median of each
        for k, (tr, op, c, bt) in steps.items():
            times[k].append(median_time(lambda: train.train_step(tr, op, None, bt, c), repeats=1, warmup=0))
    med = {k: sorted(v)[len(v) // 2] for k, v in times.items()}
    print(f'  {preset} train step: mlp {med["mlp"] * 1e3:.0f} ms, minilm (cached) {med["minilm"] * 1e3:.0f} ms, '
          f'ratio {med["minilm"] / med["mlp"]:.3f}')


#### ONNX export (export.py) ####


@bench
def onnx_inference(presets=('tiny', 'bevformer-tiny'), repeats=10, threads=2):
    """One frame (batch 1, with history) of each train preset's model, random weights, in onnxruntime (the graph of
    export.py) against PyTorch eager (as train.py evaluates), both at `threads` threads, alternating: the median ms
    of each and their ratio. Needs the ONNX extra (requirements-onnx.txt)."""
    import os
    import tempfile
    import torch
    import config
    import export
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        for preset in presets:
            torch.manual_seed(0)
            model = config.build_model(config.TRAIN_PRESETS[preset]).eval()
            path = os.path.join(tmp, f'{preset}.onnx')
            export.export(model, path, {'preset': preset}, log=lambda m: None)
            first, second = export.frames(model.cfg)
            step = export.ort_step(export.onnx_session(path, threads))
            prev = step(*first)[0]
            inputs = (*second[:3], prev, second[4])
            with torch.no_grad():
                med = alternating_medians({'onnxruntime': lambda: step(*inputs), 'eager': lambda: model(*inputs)},
                                          repeats, 1)
            print(f'  {preset}: onnxruntime {med["onnxruntime"] * 1e3:.0f} ms, PyTorch eager {med["eager"] * 1e3:.0f} '
                  f'ms per frame ({med["onnxruntime"] / med["eager"]:.2f}x), {threads} threads, batch 1')


#### Training (train.py) ####


@bench
def train_step(preset='tiny', frames=12, repeats=15, overrides=()):
    """train.py's real optimization step (train.train_step: history BEV, forward, matching, GT flow, losses,
    backward, clipping, AdamW) on frames rendered beforehand, as in the second epoch of `python train.py
    --tiny`, at train.py's thread count; overrides: train.py's --key=value (`python bench.py train_step
    --image_crop_top=0`). Prints the median ms and the share of each part of one step."""
    import os
    import torch
    import train
    args, cfg, _ = train.parse_args([f'--{preset}', *overrides])
    torch.set_num_threads(cfg.threads or os.cpu_count() or 1)
    torch.set_flush_denormal(True)
    trainer, optimizer = build_trainer(cfg)
    model = trainer.model
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: train.lr_factor(s, cfg))
    ds = train.synthetic_split(cfg, 'train')
    cache = train.FrameCache(ds, cfg.cache_mb)
    queues = [[cache[j] for j in train.training_queue(i, 1, cfg, model.cfg)] for i in range(frames)]
    trainer.train()
    k = iter(range(1 << 30))

    def step():
        batch = train.make_batch([queues[next(k) % frames]], 'cpu')
        train.train_step(trainer, optimizer, scheduler, batch, cfg)
    step()  # warm-up
    print(f'  {preset}{"".join(" " + o for o in overrides)}: torch threads {torch.get_num_threads()}, median step '
          f'{median_time(step, repeats) * 1e3:.1f} ms over {repeats} steps on {frames} cached frames')
    # where the time goes: wall time inside each part, one instrumented pass over the same number of steps
    parts = {}
    inside_forward = ('history BEV (no grad)', 'encoder, current frame', 'decoder + head (all queries)',
                      'matching + perception loss')
    hooks = ((train, 'make_batch', 'batch (normalize frames)'), (trainer, 'forward', 'forward'),
             (model, 'history_bev', inside_forward[0]), (model, 'encode', inside_forward[1]),
             (model, 'decode_queries', inside_forward[2]), (train, 'detection_losses', inside_forward[3]),
             (torch.Tensor, 'backward', 'backward'), (torch.nn.utils, 'clip_grad_norm_', 'gradient clipping'),
             (optimizer, 'step', 'AdamW'))
    missing = object()
    saved = [(obj, name, vars(obj).get(name, missing)) for obj, name, _ in hooks]
    for obj, name, label in hooks:
        parts[label] = 0.0

        def wrapper(*a, _fn=getattr(obj, name), _label=label, **kw):
            t = time.perf_counter()
            try:
                return _fn(*a, **kw)
            finally:
                parts[_label] += time.perf_counter() - t
        setattr(obj, name, wrapper)
    try:
        t0 = time.perf_counter()
        for _ in range(repeats):
            step()
        total = time.perf_counter() - t0
    finally:
        for obj, name, old in saved:
            setattr(obj, name, old) if old is not missing else delattr(obj, name)
    parts['forward: GT flow, GT-BEV / GT-QI losses, rest'] = parts['forward'] - sum(parts[k] for k in inside_forward)
    parts['step, rest (Python, lr schedule)'] = total - sum(v for k, v in parts.items() if k not in inside_forward
                                                             and not k.startswith('forward:'))
    for label, sec in parts.items():
        indent = '    ' if label in inside_forward or label.startswith('forward:') else '  '
        print(f'{indent}{label:44s} {sec / repeats * 1e3:8.1f} ms {100 * sec / total:5.1f} %')


def main(argv):
    """python bench.py [NAME ...] [--key=value ...]: the overrides go to train_step (train.py's config fields)."""
    overrides = [a for a in argv if a.startswith('--')]
    names = [a for a in argv if not a.startswith('--')] or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f'bench.py: unknown benchmark {unknown[0]!r}; choose from {", ".join(BENCHES)}', file=sys.stderr)
        return 2
    if overrides:
        if names != ['train_step']:
            print('bench.py: --key=value overrides are for train_step alone', file=sys.stderr)
            return 2
        from config import UsageError
        print('== train_step')
        try:
            BENCHES['train_step'](overrides=overrides)
        except UsageError as e:
            print(f'bench.py: {e}', file=sys.stderr)
            return 2
        return 0
    for n in names:
        print(f'== {n}')
        BENCHES[n]()
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
