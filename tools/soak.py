"""Soak runs: does odgpu stay flat over a long run? Each samples the process's resident memory
(VmRSS) and open file descriptors from /proc while it works, and prints them at the points the
issue asks about. Not a test (a timed or memory-bound test on a shared machine would flake):
run it by hand and quote what it prints. Standard library only (and the odgpu module for
`python`).

    python3 tools/soak.py infer --odgpu target/release/odgpu --images 1000 [--broken-every 10]
    python3 tools/soak.py train --odgpu target/release/odgpu --steps 2000 [--pool-trace FILE]
    python3 tools/soak.py python --calls 1000          # the installed odgpu module

infer: a folder of N copies of a fixture image (every k-th file broken with --broken-every),
odgpu infer over it with the tiny fixture model; memory when output 100 and output N appear,
and for --broken-every, that every good file was written, every broken one named once in the
summary, and the exit code 1.
train: odgpu train --model tiny on small synthetic data for about --steps optimiser steps;
memory and descriptors at the end of each epoch (by metrics.jsonl's lines), first epoch against last;
with --pool-trace, also the bytes the buffer and texture pools hold on the device at each epoch's
end, read back from the pools' trace (ODGPU_POOL_TRACE) at the length it had then.
python: Model.infer called N times in this process; memory at call 100 and call N.
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FIX = ROOT / "kernels_tests" / "fixtures" / "dav2_tiny"


def status(pid):
    """(resident kB, open descriptors) of a live process."""
    rss = 0
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1])
    if not rss:
        raise ProcessLookupError(pid)  # exiting: a zombie has no resident set
    return rss, len(os.listdir(f"/proc/{pid}/fd"))


def infer(a):
    work = Path(tempfile.mkdtemp(prefix="odgpu-soak-"))
    src, out = work / "in", work / "out"
    src.mkdir()
    broken = set()
    for i in range(a.images):
        p = src / f"{i:05d}.png"
        if a.broken_every and i % a.broken_every == a.broken_every - 1:
            p.write_bytes(b"\x89PNG\r\n\x1a\n broken on purpose")
            broken.add(p.name)
        else:
            shutil.copy(FIX / "square.png", p)
    cmd = [a.odgpu, "infer", "--model", str(FIX / "hf"), "--input", str(src), "--output", str(out),
           "--format", "npy", "--input-size", "70"]
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    marks, good, last = {}, a.images - len(broken), None
    while proc.poll() is None:
        try:
            n = len(os.listdir(out)) if out.is_dir() else 0
            s = status(proc.pid)
        except (FileNotFoundError, ProcessLookupError):
            break
        for m in (10, 100, good // 2, good - 10):
            if n >= m and m not in marks:
                marks[m] = s
        last = (n, s)
        time.sleep(0.02)
    stdout, stderr = proc.communicate()
    print(f"odgpu infer over {a.images} images: {time.time() - t0:.1f} s, exit {proc.returncode}")
    if last:
        marks[last[0]] = last[1]
    for m in sorted(marks):
        print(f"  at output {m:5d}: {marks[m][0] / 1024:7.1f} MB resident, {marks[m][1]} descriptors")
    # (The last sample may fall in the process's teardown, which frees as it goes.)
    if 100 in marks and good - 10 in marks:
        print(f"  output {good - 10} against output 100: {100 * (marks[good - 10][0] / marks[100][0] - 1):+.2f} % resident")
    written = {p.stem for p in out.glob("*.npy")}
    want = {Path(n).stem for n in os.listdir(src)} - {Path(n).stem for n in broken}
    ok = written == want
    if broken:
        named = [n for n in broken if stderr.count(n) >= 1]
        summary = f"{len(broken)} of {a.images} images failed" in stderr
        ok = ok and len(named) == len(broken) and summary and proc.returncode == 1
        print(f"  broken: {len(broken)}, named in stderr: {len(named)}, summary line: {summary}")
    print(f"  good outputs written: {len(written)} of {len(want)}; {'OK' if ok else 'FAILED'}")
    if not ok:
        print(stderr[-3000:], file=sys.stderr)
    shutil.rmtree(work)
    return 0 if ok else 1


def train(a):
    work = Path(tempfile.mkdtemp(prefix="odgpu-soak-train-"))
    run = work / "run"
    # 2 sequences of 8 frames a domain: 32 samples, batch 2, 16 steps an epoch.
    per_epoch = 16
    epochs = max(2, -(-a.steps // per_epoch))
    cmd = [a.odgpu, "train", "--out", str(run), "--model", "tiny", "--sequences", "2", "--frames", "8",
           "--val-sequences", "1", "--val-frames", "2", "--batch", "2", "--crop", "84x112", "--epochs", str(epochs)]
    env = dict(os.environ)
    if a.pool_trace:
        env["ODGPU_POOL_TRACE"] = a.pool_trace
    trace_len = lambda: os.path.getsize(a.pool_trace) if a.pool_trace and os.path.exists(a.pool_trace) else 0
    t0 = time.time()
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=env)
    seen, rows, cuts = 0, [], []
    while proc.poll() is None:
        try:
            lines = (run / "metrics.jsonl").read_text().splitlines() if (run / "metrics.jsonl").is_file() else []
            s = status(proc.pid)
        except (FileNotFoundError, ProcessLookupError):
            break
        if len(lines) > seen:
            seen = len(lines)
            step = json.loads(lines[-1])["step"]
            rows.append((json.loads(lines[-1])["epoch"], step, s[0], s[1]))
            cuts.append(trace_len())
        time.sleep(0.1)
    _, stderr = proc.communicate()
    print(f"odgpu train --model tiny, {epochs} epochs: {time.time() - t0:.1f} s, exit {proc.returncode}")
    held = pools_held(a.pool_trace, cuts) if a.pool_trace else [None] * len(rows)
    for (e, step, rss, fds), h in zip(rows, held):
        if e <= 2 or e % 10 == 0 or e == rows[-1][0]:
            pools = "" if h is None else f", pools hold {h[0] / 2**20:.2f} MiB of buffers and {h[1] / 2**20:.2f} MiB of textures"
            print(f"  epoch {e:4d} step {step:5d}: {rss / 1024:7.1f} MB resident, {fds} descriptors{pools}")
    first = next((r for r in rows if r[0] == 1), None)
    last = rows[-1] if rows else None
    if first and last:
        print(f"  step {last[1]} against the end of epoch 1 (step {first[1]}): "
              f"{100 * (last[2] / first[2] - 1):+.2f} % resident, descriptors {first[3]} -> {last[3]}")
    if proc.returncode != 0:
        print(stderr[-3000:], file=sys.stderr)
    shutil.rmtree(work)
    return proc.returncode


def pools_held(path, cuts):
    """(buffer bytes, texture bytes) the pools hold at each byte offset of their trace in `cuts`:
    buffers by the class of each one made (`take ... new`) less those destroyed, textures by the
    size of each one made (they are kept for reuse, never released)."""
    out, classes, buf, tex, texel = [], {}, 0, 0, 4 * 4
    with open(path, "rb") as f:
        data = f.read()
    pos, at = 0, 0
    for cut in sorted(cuts) + [len(data)]:
        cut = max(pos, data.rfind(b"\n", 0, cut) + 1)  # a whole line: the size was read mid-write
        for line in data[pos:cut].decode().splitlines():
            w = line.split()
            if w[0] == "texel_bytes":
                texel = int(w[1])
            elif w[0] == "buffer" and w[2] == "take" and w[5] == "new":
                classes[w[1]] = int(w[4])
                buf += int(w[4])
            elif w[0] == "buffer" and w[2] == "destroy":
                buf -= classes.pop(w[1], 0)
            elif w[0] == "texture" and w[2] == "take" and w[5] == "new":
                tex += int(w[3]) * int(w[4]) * texel
        pos = cut
        out.append((buf, tex))
    return out[: len(cuts)]


def python(a):
    import numpy as np
    import odgpu
    model = odgpu.Model(str(FIX / "hf"), input_size=70)
    img = odgpu.read_image(FIX / "square.png")
    marks = {}
    t0 = time.time()
    for i in range(1, a.calls + 1):
        d = model.infer(img)
        assert d.shape == img.shape[:2] and np.isfinite(d).all()
        if i in (10, 100, a.calls // 2, a.calls):
            marks[i] = status(os.getpid())
    print(f"odgpu.Model.infer x {a.calls}: {time.time() - t0:.1f} s")
    for m in sorted(marks):
        print(f"  at call {m:5d}: {marks[m][0] / 1024:7.1f} MB resident, {marks[m][1]} descriptors")
    print(f"  call {a.calls} against call 100: {100 * (marks[a.calls][0] / marks[100][0] - 1):+.2f} % resident")
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    i = sub.add_parser("infer")
    i.add_argument("--odgpu", default=str(ROOT / "target/release/odgpu"))
    i.add_argument("--images", type=int, default=1000)
    i.add_argument("--broken-every", type=int, default=0)
    t = sub.add_parser("train")
    t.add_argument("--odgpu", default=str(ROOT / "target/release/odgpu"))
    t.add_argument("--steps", type=int, default=2000)
    t.add_argument("--pool-trace", help="write the pools' trace here and report what they hold at each epoch")
    y = sub.add_parser("python")
    y.add_argument("--calls", type=int, default=1000)
    a = p.parse_args()
    return {"infer": infer, "train": train, "python": python}[a.what](a)


if __name__ == "__main__":
    sys.exit(main())
