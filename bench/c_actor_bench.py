"""The generated C actor alone, in C (no Python, no ctypes): what an ECU task would spend.

    python bench/c_actor_bench.py [--policy policies/rl_a.onnx] [--calls 20000]

Exports the policy as C (float32 and int8), links each with a small C timing loop
(``clock_gettime`` around every ``ecoshift_policy_step``) and prints p50 / p99 / min per call
for the portable build (``-std=c99 -O2``, what any toolchain gets) and, where the compiler takes
it, ``-O2 -march=native`` (AVX2/FMA on the project machine). The anchor in the same run is the
same network through onnxruntime's ``run`` (IOBinding, 1 thread), so the ratio survives a
loaded machine.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from controller import c_export
from controller.c_runtime import find_compiler
from controller.policy import OnnxPolicy

ROOT = Path(__file__).parents[1]

TIMING_MAIN = r"""
#define _POSIX_C_SOURCE 199309L
#include "ecoshift_policy.h"
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
static int cmp(const void *a, const void *b)
{
    double x = *(const double *)a, y = *(const double *)b;
    return x < y ? -1 : x > y;
}
int main(int argc, char **argv)
{
    int n = argc > 1 ? atoi(argv[1]) : 20000, k;
    double *us = malloc(sizeof(double) * (size_t)n);
    float obs[4] = {10.0f, 0.1f, 0.2f, 5.0f}, t;
    uint8_t m[3] = {1, 1, 1};
    int8_t g;
    ecoshift_policy_dist d;
    struct timespec a, b;
    for (k = 0; k < n; ++k) {
        obs[0] = (float)(k % 30);
        obs[3] = (float)(1 + k % 10);
        clock_gettime(CLOCK_MONOTONIC, &a);
        ecoshift_policy_step(obs, m, &t, &g, &d);
        clock_gettime(CLOCK_MONOTONIC, &b);
        us[k] = (double)(b.tv_sec - a.tv_sec) * 1e6 + (double)(b.tv_nsec - a.tv_nsec) / 1e3;
    }
    qsort(us, (size_t)n, sizeof(double), cmp);
    printf("%.3f %.3f %.3f\n", us[n / 2], us[(int)(n * 0.99)], us[0]);
    free(us);
    return 0;
}
"""


def _run_c(cc: str, src_dir: Path, flags: list[str], calls: int, tmp: Path) -> tuple[float, ...]:
    main_c = tmp / "timing_main.c"
    main_c.write_text(TIMING_MAIN)
    exe = tmp / f"t_{abs(hash((str(src_dir), tuple(flags))))}"
    subprocess.run(
        [cc, *flags, "-I", str(src_dir), "-o", str(exe), str(main_c),
         str(src_dir / c_export.SOURCE_NAME), "-lm"],
        check=True, capture_output=True, text=True,
    )  # fmt: skip
    out = subprocess.run([str(exe), str(calls)], check=True, capture_output=True, text=True)
    return tuple(float(x) for x in out.stdout.split())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default=str(ROOT / "policies" / "rl_a.onnx"))
    p.add_argument("--calls", type=int, default=20000)
    args = p.parse_args()
    cc = find_compiler()
    ort = OnnxPolicy(args.policy)
    obs, mask = np.array([[10.0, 0.1, 0.2, 5.0]], np.float32), np.ones((1, 3), np.float32)
    rows = []
    with tempfile.TemporaryDirectory() as t:
        tmp = Path(t)
        for variant, int8 in (("float32", False), ("int8", True)):
            d = tmp / variant
            rep = c_export.export_c(args.policy, d, int8=int8)
            for label, extra in (("-O2", []), ("-O2 -march=native", ["-march=native"])):
                flags = ["-std=c99", "-O2", *extra]
                try:
                    r = _run_c(cc, d, flags, args.calls, tmp)
                except subprocess.CalledProcessError:
                    continue
                rows.append((f"C {variant} {label}", *r, rep.weight_bytes))
        ts = []
        for _ in range(args.calls):
            t0 = time.perf_counter_ns()
            ort._run(obs, mask)
            ts.append(time.perf_counter_ns() - t0)
    ts = np.sort(ts) / 1000.0
    o50 = float(ts[len(ts) // 2])
    rows.append(("onnxruntime run (anchor)", o50, float(ts[int(len(ts) * 0.99)]), float(ts[0]), 0))
    print(f"policy {args.policy}, {args.calls} calls each, compiler {cc}")
    print(f"{'actor':<28} {'p50 us':>8} {'p99 us':>8} {'min us':>8} {'KiB':>7} {'ort/this':>9}")
    for label, p50, p99, mn, nbytes in rows:
        kib = f"{nbytes / 1024:7.1f}" if nbytes else "      -"
        print(f"{label:<28} {p50:8.2f} {p99:8.2f} {mn:8.2f} {kib} {o50 / p50:8.1f}x")


if __name__ == "__main__":
    main()
