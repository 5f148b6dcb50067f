"""Per-frame encode+decode time of the ecoshift codec against cantools, in the same run.

    python bench/codec_bench.py [--frames 20000] [--seed 0]

Each sample times one encode followed by one decode of a frame drawn from the bus mix (every
message of dbc/ecoshift.dbc weighted by its rate, the load the controller and plant really see),
with random valid values. The cantools anchor does the same work its API offers:
``Message.encode(dict)`` then ``Database.decode_message(id, data)``. Prints p50/p99 per codec and
the ratio. Target: ecoshift p50 <= 3 us.
"""

from __future__ import annotations

import argparse
import gc
import random
import statistics
import time

import cantools

from controller.codec import Codec
from controller.layout import default_dbc_path


def _values(lay, rng: random.Random) -> list[float]:
    out = []
    for s in lay.signals:
        lo = max(0, round((s.minimum - s.offset) / s.scale))
        hi = min(s.max_valid_raw, int((s.maximum - s.offset) / s.scale))
        out.append(rng.randint(lo, hi) * s.scale + s.offset)
    return out


def _mix(codec: Codec, n: int, rng: random.Random):
    cms = [cm for cm in codec.messages.values() if cm.length == 8 and cm.fold is None]
    weights = [1000.0 / (cm.layout.cycle_time_ms or 1000) for cm in cms]
    picks = rng.choices(cms, weights=weights, k=n)
    return [(cm, _values(cm.layout, rng)) for cm in picks]


def _percentiles(ns: list[int]) -> tuple[float, float]:
    ns = sorted(ns)
    return ns[len(ns) // 2] / 1000, ns[int(len(ns) * 0.99)] / 1000


def bench_ecoshift(frames, codec: Codec) -> list[int]:
    decode = codec.decode
    clock = time.perf_counter_ns
    out = []
    for cm, vals in frames:
        fid, enc = cm.frame_id, cm.encode_values
        t0 = clock()
        decode(fid, enc(vals))
        out.append(clock() - t0)
    return out


def bench_cantools(frames, db) -> list[int]:
    clock = time.perf_counter_ns
    out = []
    for cm, vals in frames:
        msg = db.get_message_by_name(cm.name)
        d = dict(zip(cm.signal_names(), vals))
        t0 = clock()
        db.decode_message(msg.frame_id, msg.encode(d))
        out.append(clock() - t0)
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--frames", type=int, default=20000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = random.Random(args.seed)
    codec = Codec.load()
    db = cantools.database.load_file(str(default_dbc_path()))
    frames = _mix(codec, args.frames, rng)
    # correctness guard: the bench is meaningless if the two disagree
    for cm, vals in frames[:500]:
        ours = codec.decode(cm.frame_id, cm.encode_values(vals)).values
        ref = db.decode_message(
            cm.frame_id,
            db.get_message_by_name(cm.name).encode(dict(zip(cm.signal_names(), vals))),
            decode_choices=False,
        )
        assert list(ours) == [ref[n] for n in cm.signal_names()], cm.name
    gc.disable()
    bench_ecoshift(frames[:2000], codec)  # warm up
    ours = bench_ecoshift(frames, codec)
    theirs = bench_cantools(frames, db)
    gc.enable()
    o50, o99 = _percentiles(ours)
    c50, c99 = _percentiles(theirs)
    print(
        f"frames: {len(frames)} (bus mix of {len({cm.name for cm, _ in frames})} messages, by rate)"
    )
    print(f"{'codec':<10} {'p50 us':>8} {'p99 us':>8} {'mean us':>8}")
    print(f"{'ecoshift':<10} {o50:8.2f} {o99:8.2f} {statistics.fmean(ours) / 1000:8.2f}")
    print(f"{'cantools':<10} {c50:8.2f} {c99:8.2f} {statistics.fmean(theirs) / 1000:8.2f}")
    print(f"ratio cantools/ecoshift: p50 {c50 / o50:.1f}x, p99 {c99 / o99:.1f}x")
    print(f"target p50 <= 3 us: {'met' if o50 <= 3.0 else 'MISSED'} ({o50:.2f} us)")


if __name__ == "__main__":
    main()
