#!/usr/bin/env python3
"""The statsmodels timing of docs/benchmarks.md, for scale against `stu-hil calibrate --sigma auto`.

Times statsmodels' KernelReg(reg_type="lc", bw="cv_ls") -- a Nadaraya-Watson (GRNN) estimator
whose per-axis bandwidths are chosen by least-squares cross-validation, searched by Nelder-Mead --
on the paper's section 5 samples: `stu-hil simulate-samples --count N --noise 0.02 --seed 1`
(uniform positions on the 512 x 512 px detector, the pinned 0.1 px pattern), regressing the x
offset on the measured position. Prints the bandwidths found and the time of the fit: wall clock,
and the process's CPU time (which a machine shared with other work inflates less).

Needs statsmodels 0.14 (the version docs/benchmarks.md quotes) and its numpy/scipy:
    python3 -m pip install statsmodels==0.14.6
Run from the repository root after `cargo build --release`:
    python3 scripts/statsmodels_bandwidth.py            # n = 1000 and 4500 (about 4 min)
    python3 scripts/statsmodels_bandwidth.py --n 1000   # about 12 s
"""

import argparse
import csv
import os
import subprocess
import sys
import tempfile
import time


def samples(stu_hil, n):
    """(x_meas, y_meas) and x offsets of `stu-hil simulate-samples`."""
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "samples.csv")
        subprocess.run(
            [stu_hil, "simulate-samples", "--count", str(n), "--noise", "0.02",
             "--seed", "1", "--out", path],
            check=True, stderr=subprocess.DEVNULL)
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    xy = [[float(r["x_meas_px"]), float(r["y_meas_px"])] for r in rows]
    dx = [float(r["x_meas_px"]) - float(r["x_ref_px"]) for r in rows]
    return xy, dx


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--stu-hil", default="target/release/stu-hil", help="stu-hil binary")
    ap.add_argument("--n", type=int, nargs="+", default=[1000, 4500], help="sample counts")
    args = ap.parse_args()
    try:
        import numpy as np
        import statsmodels
        from statsmodels.nonparametric.kernel_regression import KernelReg
    except ImportError as e:
        sys.exit(f"statsmodels_bandwidth: {e}; install with: python3 -m pip install statsmodels==0.14.6")
    if not statsmodels.__version__.startswith("0.14"):
        print(f"note: statsmodels {statsmodels.__version__}; the README quotes 0.14", file=sys.stderr)
    for n in args.n:
        xy, dx = samples(args.stu_hil, n)
        start, cpu_start = time.perf_counter(), time.process_time()
        fit = KernelReg(endog=np.array(dx), exog=np.array(xy), var_type="cc",
                        reg_type="lc", bw="cv_ls")
        seconds, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        bw = ", ".join(f"{b:.1f}" for b in fit.bw)
        print(f"statsmodels {statsmodels.__version__} KernelReg lc cv_ls, n = {n}: "
              f"{seconds:.1f} s wall, {cpu:.1f} s CPU, bandwidths {bw} px", flush=True)


if __name__ == "__main__":
    main()
