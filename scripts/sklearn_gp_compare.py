#!/usr/bin/env python3
"""scikit-learn's Gaussian process on the samples that `examples/gp_compare.rs` wrote, scored on
the same grids: the reference of docs/estimators.md, "Against scikit-learn".

Per shape and output axis: GaussianProcessRegressor with ConstantKernel * RBF + WhiteKernel on
the centred outputs (the model of src/estimators/gp.rs), hyperparameters by maximising the marginal
likelihood (sklearn's L-BFGS-B, from s = 1e-3 px^2, l = 100 px, w = 1e-3 px^2, no restarts),
fitted on all 4 500 samples. Prints CSV: shape, worst and RMS of the residual
`truth - prediction` on the 101 x 101 grid inset 6 px and edge to edge, fitted hyperparameters
and the fit time.

    cargo run --release --example gp_compare -- OUT_DIR
    python3 scripts/sklearn_gp_compare.py OUT_DIR [SHAPE ...]

(scikit-learn 1.9.1.) Waits for a shape's files if the example has not written them yet.
"""

import os
import sys
import time

import numpy as np
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

SHAPES = ["paper", "radial", "legendre:1", "legendre:2", "legendre:4242", "legendre:5077"]


def load(path):
    while not os.path.exists(path):
        time.sleep(5)
    time.sleep(2)
    return np.loadtxt(path, delimiter=",", skiprows=1)


def score(pred, truth):
    r = truth - pred
    return np.abs(r).max(), np.sqrt(np.mean(r * r))


def main():
    out = sys.argv[1]
    shapes = sys.argv[2:] or SHAPES
    print("shape,inset6_worst_px,inset6_rms_px,edge_worst_px,edge_rms_px,hyper,fit_s", flush=True)
    for name in shapes:
        tag = name.replace(":", "-")
        s = load(os.path.join(out, f"{tag}.samples.csv"))
        grids = {g: load(os.path.join(out, f"{tag}.{g}.query.csv")) for g in ["inset6", "edge"]}
        x = s[:, :2]
        preds = {g: np.zeros((len(q), 2)) for g, q in grids.items()}
        hyper = []
        start = time.time()
        for axis in range(2):
            y = s[:, 2 + axis]
            mean = y.mean()
            kernel = ConstantKernel(1e-3, (1e-10, 1e3)) * RBF(100.0, (1.0, 1e5)) + WhiteKernel(
                1e-3, (1e-10, 1.0)
            )
            gpr = GaussianProcessRegressor(kernel=kernel, alpha=0.0, normalize_y=False)
            gpr.fit(x, y - mean)
            k = gpr.kernel_
            hyper.append(
                f"l={k.k1.k2.length_scale:.2f};s_sd={np.sqrt(k.k1.k1.constant_value):.5f};"
                f"w_sd={np.sqrt(k.k2.noise_level):.5f}"
            )
            for g, q in grids.items():
                preds[g][:, axis] = gpr.predict(q[:, :2]) + mean
        fit_s = time.time() - start
        iw, ir = score(preds["inset6"], grids["inset6"][:, 2:])
        ew, er = score(preds["edge"], grids["edge"][:, 2:])
        print(f"{name},{iw:.5f},{ir:.5f},{ew:.5f},{er:.5f},{'|'.join(hyper)},{fit_s:.0f}", flush=True)


if __name__ == "__main__":
    main()
