"""Small plumbing that several files share, kept in one place so that none of them holds a copy.

    PC_RANGE                      the BEV range (x0, y0, z0, x1, y1, z1) in metres, LIDAR_TOP frame
    write_atomic(path, data)      str or bytes -> a file no reader ever sees half-written; write_json alike
    read_losses, keep_losses      a run's losses.jsonl: its rows, and the rows up to a step kept
    Parser(prog=..., ...)         argparse.ArgumentParser whose errors are one line on stderr, exit 2
    config_value(key, value, old) a config override checked against the field's current value (the one checker)
    literal(text)                 the value of a --key=value text: a Python literal, or the bare word as a str
    peak_rss_mb()                 this process's peak resident memory in MiB (None where unknown: Windows)

No tensors here: the model files (bevformer.py, gt_bev.py, gt_qi.py) take PC_RANGE as a default, the scripts
(train.py, experiments.py, scenes.py, nuscenes_metrics.py) use the writer and the parser.
"""
import argparse
import ast
import json
import os
import sys
import tempfile

try:
    import resource  # POSIX only; Windows has no such module
except ImportError:
    resource = None

# BEVFormer's point_cloud_range: the BEV grid covers |x|, |y| < 51.2 m and z in [-5, 3] m around the lidar
# (DESIGN.md: BEV grid). The model's default (BEVFormerConfig.pc_range), GT-BEV / GT-QI's normalization
# and the synthetic world's GT range filter all read it from here.
PC_RANGE = (-51.2, -51.2, -5.0, 51.2, 51.2, 3.0)


def write_atomic(path, data):
    """Write data (str or bytes) to path through a temp file in the same directory + os.replace, so a reader
    never sees a partial file (checkpoints, results, metrics, reports, PNGs)."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=folder, prefix='.tmp-')
    umask = os.umask(0)
    os.umask(umask)
    try:
        with os.fdopen(fd, 'wb' if isinstance(data, bytes) else 'w') as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600; give the file the usual permissions
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_json(path, obj):
    """Atomic JSON write (NaN written as the literal NaN, as the devkit's json.dump does)."""
    write_atomic(path, json.dumps(obj, indent=2))


def keep_losses(path, step):
    """losses.jsonl keeps the rows up to `step` (the checkpoint a run continues; 0: a fresh start), so that rows
    logged after a run's last checkpoint are not there twice once it continues."""
    rows = [r for r in read_losses(path) if r['step'] <= step]
    if os.path.isfile(path):
        write_atomic(path, ''.join(json.dumps(r) + '\n' for r in rows))


def read_losses(path):
    """losses.jsonl -> list of dicts (an unfinished last line is ignored)."""
    out = []
    if os.path.isfile(path):
        with open(path) as f:
            for line in f:
                try:
                    out.append(json.loads(line))
                except json.JSONDecodeError:
                    pass
    return out


class Parser(argparse.ArgumentParser):
    """An ArgumentParser for the project's command lines: a bad flag prints ONE line, `PROG: error: MESSAGE`,
    on stderr and exits 2 (no usage dump). Pass prog (the script's file name) explicitly, so the message
    names the script also when main() is called from another program."""

    def error(self, message):
        print(f'{self.prog}: error: {message}', file=sys.stderr)
        sys.exit(2)


def literal(text):
    """'--key=value' text -> its value: a Python literal (3, 0.5, True, (1, 2), 'x'), or the text itself (a bare
    word is a str)."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def config_value(key, value, old):
    """An override of config field `key` whose current value is `old` -> the value to set: of old's type (an int
    for a float field becomes a float, a list for a tuple field a tuple); TypeError naming the key otherwise.
    bevformer.get_config, train.py's --key=value and bevformer.py's command line all check through it."""
    ok = isinstance(value, bool) == isinstance(old, bool) and (
        isinstance(value, type(old)) or (isinstance(old, float) and isinstance(value, int))
        or (isinstance(old, tuple) and isinstance(value, (list, tuple))))
    if not ok:
        raise TypeError(f'config key {key!r} must be {type(old).__name__}, got {value!r}')
    return float(value) if isinstance(old, float) else tuple(value) if isinstance(old, tuple) else value


def peak_rss_mb():
    """Peak resident set size of this process so far, MiB (getrusage ru_maxrss: kB on Linux, bytes on macOS);
    None where the resource module does not exist (Windows)."""
    if resource is None:
        return None
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return rss / 2 ** 20 if sys.platform == 'darwin' else rss / 1024
