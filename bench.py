"""Benchmarks: `python bench.py [NAME ...]` runs the named benchmarks (all by default).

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


#### Metrics (nuscenes_metrics.py) ####


#### Synthetic scenes (scenes.py) ####


@bench
def scenes_sample():
    """ms per sample of scenes.SyntheticScenes at scale 0.2 (320x180 x 6 cameras), one thread:
    ds[i] (ray casting + shading + normalization), the uint8 render, the GT path (ray casting for num_pts,
    no shading), the GT path with num_pts cached, and the world generation per scene."""
    import torch
    import scenes
    torch.set_num_threads(1)
    ds = scenes.SyntheticScenes('train', num_scenes=10, frames_per_scene=20, seed=0)
    idx = list(range(0, len(ds), 5))  # 40 samples over the 10 scenes
    fresh = scenes.SyntheticScenes('train', num_scenes=10, frames_per_scene=20, seed=0, cache_scenes=0)
    world = median_time(lambda: [fresh.world(s) for s in range(10)], repeats=3, warmup=0) / 10
    for s in range(10):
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
        print(f'  {name:38s} {median_time(fn, repeats=3) / len(idx) * 1e3:7.2f} ms/sample')
    print(f'  {"world generation":38s} {world * 1e3:7.2f} ms/scene (20 keyframes)')


#### Model (bevformer.py) ####


#### Matcher and GT flow (matcher.py, gt_bev.py, gt_qi.py) ####


@bench
def matcher_gt_flow():
    """Tiny sizes: Q = 900 queries, K = 10, 6 decoder layers, B = 2 samples with 40 GT each, C = 256, 50×50 BEV."""
    import torch
    import matcher
    import gt_bev
    import gt_qi
    from bevformer import encode_boxes
    torch.manual_seed(0)
    L, B, Q, K, G, C = 6, 2, 900, 10, 40, 256
    cls, box = torch.randn(L, B, Q, K), torch.randn(L, B, Q, 10)
    labels = [torch.randint(0, K, (G,)) for _ in range(B)]
    raw = [torch.cat([torch.rand(G, 3) * 80 - 40, torch.rand(G, 3) * 4 + 0.5, torch.rand(G, 3)], 1) for _ in range(B)]
    codes = [encode_boxes(r) for r in raw]
    m = matcher.HungarianMatcher()
    t = median_time(lambda: m.match_batch(cls[-1], box[-1], labels, codes))
    print(f'match_batch, one layer (B={B}, Q={Q}, G={G}/sample): {t * 1e3:.2f} ms')
    t = median_time(lambda: matcher.detection_losses(cls, box, labels, codes, matcher=m))
    print(f'detection_losses, {L} layers incl. matching: {t * 1e3:.2f} ms')
    gtb = gt_bev.GTBEV(K, C)
    bev = torch.randn(B, C, 50, 50, requires_grad=True)
    beta, bidx, bcat, _ = gtb.encode(labels, raw)

    def gt_bev_step():
        gtb.loss(bev, bcat, bidx, beta).backward(retain_graph=True)
    t = median_time(gt_bev_step)
    print(f'GT-BEV loss forward+backward (N={B * G}, grid 4): {t * 1e3:.2f} ms')
    valid = gt_qi.GTQueries(C)(beta, bidx, bcat, B)['valid']
    t = median_time(lambda: gt_qi.build_self_attn_mask(Q, valid))
    print(f'GT-QI mask (B={B}, T={Q + G}): {t * 1e3:.2f} ms')


#### Training (train.py) ####


def main(argv):
    names = argv or list(BENCHES)
    unknown = [n for n in names if n not in BENCHES]
    if unknown:
        print(f'bench.py: unknown benchmark {unknown[0]!r}; choose from {", ".join(BENCHES)}', file=sys.stderr)
        return 2
    for n in names:
        print(f'== {n}')
        BENCHES[n]()
    return 0


if __name__ == '__main__':
    sys.exit(main(sys.argv[1:]))
