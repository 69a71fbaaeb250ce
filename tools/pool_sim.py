"""Replays a pool trace (`ODGPU_POOL_TRACE=trace.txt odgpu bench infer ...`, see
src/gpu/pool_trace.rs) under other pool policies, so that a policy's saving is known before it
is built. Standard library only.

    ODGPU_POOL_TRACE=/tmp/trace.txt odgpu bench infer --preset vits --precision f16 --reps 1
    python3 tools/pool_sim.py /tmp/trace.txt [--until "pass 1 encoder"]

Every request up to the mark --until (by default the second pass's start, or the trace's end:
odgpu's peak is its first pass) is replayed in order. Figures are MiB held at that point,
buffers and textures alike created before it (the weights' among them) counted as they are.

First the replay of odgpu's own policies (buffers: size classes, a free buffer of up to twice
the class serves; textures: exact size) must take the same new-or-reused decision as every line
of the trace, or the script stops: a simulator that drifted from the pool would mislead.

Buffer policies:
  odgpu        the pool as it is (gpu/pool.rs)
  arena        best fit in one address space with neighbours merged: the floor for sub-allocating
               tensors at offsets (odgpu cannot: a dispatch that reads one range of a buffer and
               writes another is a usage conflict in WebGPU)
  planned      whole buffers assigned before the pass from its known lifetimes (greedy, largest
               first, a buffer serving tensors of up to 4x less): what a pass planned ahead holds
Texture policies:
  odgpu        the pool as it is (gpu/texture.rs: exact width and height)
  larger       any free texture at least as wide and as tall (smallest area first)
  linear       any free texture of at least as many texels (needs linear texel addressing)
"""
import argparse
import collections
import sys

MIB = float(1 << 20)


def size_class(b):
    """gpu/pool.rs size_class."""
    b = max(b, 16)
    if b <= 65536:
        return -(-b // 256) * 256
    top = b.bit_length() - 1
    step = 1 << (top - 3)
    return -(-b // step) * step


def read(path, until):
    events, texel, marks = [], None, []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            w = line.split()
            if not w:
                continue
            if w[0] == "texel_bytes":
                texel = int(w[1])
            elif w[0] == "mark":
                text = " ".join(w[1:])
                marks.append(text)
                if text == until:
                    break
            elif w[0] in ("buffer", "texture") and len(w) >= 3:
                kind, ident, what = w[0], int(w[1]), w[2]
                if what == "take" and len(w) == 6:
                    events.append((kind, "take", ident, int(w[3]), int(w[4]), w[5] == "new", n))
                elif what in ("free", "destroy") and len(w) == 3:
                    events.append((kind, what, ident, 0, 0, False, n))
                else:
                    sys.exit(f"{path}:{n}: not a pool trace line: {line.strip()!r}")
            else:
                sys.exit(f"{path}:{n}: not a pool trace line: {line.strip()!r}")
    if texel is None:
        sys.exit(f"{path}: no texel_bytes line: not a pool trace")
    return events, texel, marks


def buffers_odgpu(events):
    free = collections.defaultdict(int)
    live, held, cur, peak = {}, 0, 0, 0
    for kind, what, ident, a, b, new, n in events:
        if kind != "buffer":
            continue
        if what == "take":
            c = size_class(a)
            if c != b and new:
                sys.exit(f"line {n}: class {b} where size_class gives {c}: the pool's classes changed")
            found = next((k for k in sorted(free) if free[k] and c <= k <= 2 * c), None)
            if (found is None) != new:
                sys.exit(f"line {n}: the replay {'creates' if found is None else 'reuses'} where odgpu did not")
            if found is None:
                found = c
                held += c
            else:
                free[found] -= 1
            live[ident] = (found, a)
            cur += a
            peak = max(peak, cur)
        elif ident in live:
            k, a = live.pop(ident)
            cur -= a
            if what == "free":
                free[k] += 1
            else:
                held -= k
    return held, peak


def buffers_arena(events, align=256):
    free = [(0, 1 << 62)]
    live, top = {}, 0
    for kind, what, ident, a, b, new, n in events:
        if kind != "buffer":
            continue
        if what == "take":
            size = -(-a // align) * align
            i = min((i for i, (o, s) in enumerate(free) if s >= size), key=lambda i: free[i][1])
            o, s = free[i]
            free[i] = (o + size, s - size)
            live[ident] = (o, size)
            top = max(top, o + size)
        elif ident in live:
            free.append(live.pop(ident))
            free.sort()
            merged = []
            for o, s in free:
                if s == 0:
                    continue
                if merged and merged[-1][0] + merged[-1][1] == o:
                    merged[-1] = (merged[-1][0], merged[-1][1] + s)
                else:
                    merged.append((o, s))
            free = merged
    return top


def buffers_planned(events):
    start, spans, t = {}, [], 0
    for kind, what, ident, a, b, new, n in events:
        if kind != "buffer":
            continue
        t += 1
        if what == "take":
            start[ident] = (t, size_class(a))
        elif ident in start:
            s, c = start.pop(ident)
            spans.append((s, t, c))
    spans += [(s, float("inf"), c) for s, c in start.values()]
    slots = []  # [class, [(begin, end)]]
    for s, e, c in sorted(spans, key=lambda x: -x[2]):
        fits = [sl for sl in slots if c <= sl[0] <= 4 * c and all(e <= b0 or s >= e0 for b0, e0 in sl[1])]
        slot = min(fits, key=lambda sl: sl[0]) if fits else None
        if slot is None:
            slot = [c, []]
            slots.append(slot)
        slot[1].append((s, e))
    return sum(sl[0] for sl in slots)


def textures(events, texel, choose, check=False):
    free = collections.Counter()
    live, held, cur, peak = {}, 0, 0, 0
    for kind, what, ident, w, h, new, n in events:
        if kind != "texture":
            continue
        if what == "take":
            got = choose(free, w, h)
            if check and (got is None) != new:
                sys.exit(f"line {n}: the replay {'creates' if got is None else 'reuses'} where odgpu did not")
            if got is None:
                got = (w, h)
                held += w * h * texel
            else:
                free[got] -= 1
            live[ident] = (got, w * h * texel)
            cur += w * h * texel
            peak = max(peak, cur)
        elif ident in live:
            got, bytes_ = live.pop(ident)
            free[got] += 1
            cur -= bytes_
    return held, peak


def exact(free, w, h):
    return (w, h) if free[(w, h)] else None


def larger(free, w, h):
    fits = [k for k, v in free.items() if v and k[0] >= w and k[1] >= h]
    return min(fits, key=lambda k: k[0] * k[1]) if fits else None


def linear(free, w, h):
    fits = [k for k, v in free.items() if v and k[0] * k[1] >= w * h]
    return min(fits, key=lambda k: k[0] * k[1]) if fits else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("trace")
    ap.add_argument("--until", default="pass 1 encoder", help="replay up to this mark (default: %(default)s)")
    args = ap.parse_args()
    events, texel, marks = read(args.trace, args.until)
    held, peak = buffers_odgpu(events)
    t_held, t_peak = textures(events, texel, exact, check=True)
    end = args.until if args.until in marks else "the end of the trace"
    print(f"{args.trace}: {len(events)} pool events up to {end}; the replay of odgpu's pools matches the trace")
    print(f"buffers (MiB held)   odgpu {held / MIB:7.1f}   arena {buffers_arena(events) / MIB:7.1f}"
          f"   planned {buffers_planned(events) / MIB:7.1f}   (peak live {peak / MIB:.1f})")
    print(f"textures (MiB held)  odgpu {t_held / MIB:7.1f}   larger {textures(events, texel, larger)[0] / MIB:7.1f}"
          f"   linear {textures(events, texel, linear)[0] / MIB:7.1f}   (peak live {t_peak / MIB:.1f})")


if __name__ == "__main__":
    main()
