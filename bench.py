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


#### Model (bevformer.py) ####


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
