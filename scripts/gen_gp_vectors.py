#!/usr/bin/env python3
"""Golden vectors for the exact GP estimator (src/estimators/gp.rs), from scikit-learn.

Draws a few hundred samples of a smooth 0.1 px-class distortion with 0.02 px noise on a
512 px detector, then with scikit-learn's GaussianProcessRegressor (kernel
ConstantKernel * RBF + WhiteKernel, no extra diagonal jitter, zero mean on the centred
outputs: the model of gp.rs) records per output axis:

- at fixed hyperparameters: the log marginal likelihood, and the predicted mean and standard
  deviation at query points (sklearn's std includes the white-noise variance: it is the
  predictive std of a new observation);
- with hyperparameters fitted by sklearn (marginal likelihood, L-BFGS-B, restarts): the
  fitted values and their log marginal likelihood.

Writes tests/vectors/gp_sklearn.json, read by tests/calibrate_gp.rs. Run from the repository
root:  python3 scripts/gen_gp_vectors.py   (scikit-learn 1.9.1, numpy 2.4)
"""

import json
import sys

import numpy as np
import sklearn
from sklearn.gaussian_process import GaussianProcessRegressor
from sklearn.gaussian_process.kernels import RBF, ConstantKernel, WhiteKernel

N = 300
NOISE_PX = 0.02
HALF_PX = 256.0


def truth(x, y):
    """A smooth field of about 0.1 px, unlike any shipped shape."""
    u, v = x / HALF_PX, y / HALF_PX
    d1 = 0.06 * np.sin(2.1 * u + 0.4) * np.cos(1.3 * v) + 0.03 * u * v + 0.01
    d2 = 0.05 * np.cos(1.7 * u - 0.9 * v) - 0.04 * v * v
    return d1, d2


def kernel(signal, length, noise, bounds="fixed"):
    return ConstantKernel(signal, constant_value_bounds=bounds) * RBF(
        length, length_scale_bounds=bounds
    ) + WhiteKernel(noise, noise_level_bounds=bounds)


def main():
    rng = np.random.default_rng(20261215)
    xs = rng.uniform(-HALF_PX, HALF_PX, size=(N, 2))
    d1, d2 = truth(xs[:, 0], xs[:, 1])
    ys = np.stack([d1, d2], axis=1) + rng.normal(0.0, NOISE_PX, size=(N, 2))
    queries = np.concatenate(
        [
            rng.uniform(-HALF_PX, HALF_PX, size=(40, 2)),
            np.array([[-256.0, -256.0], [256.0, 256.0], [0.0, 0.0], [300.0, -310.0]]),
        ]
    )
    fixed = [
        {"signal_var_px2": 3.0e-3, "length_px": 140.0, "noise_var_px2": 4.0e-4},
        {"signal_var_px2": 2.0e-3, "length_px": 95.0, "noise_var_px2": 5.0e-4},
    ]
    axes = []
    for axis in range(2):
        y = ys[:, axis]
        mean = float(np.mean(y))
        h = fixed[axis]
        gpr = GaussianProcessRegressor(
            kernel=kernel(h["signal_var_px2"], h["length_px"], h["noise_var_px2"]),
            alpha=0.0,
            optimizer=None,
            normalize_y=False,
        ).fit(xs, y - mean)
        mu, sd = gpr.predict(queries, return_std=True)
        lml = float(gpr.log_marginal_likelihood_value_)
        fitted = GaussianProcessRegressor(
            kernel=kernel(1e-3, 100.0, 1e-3, bounds=(1e-10, 1e6)),
            alpha=0.0,
            normalize_y=False,
            n_restarts_optimizer=5,
            random_state=0,
        ).fit(xs, y - mean)
        k = fitted.kernel_
        axes.append(
            {
                "fixed": h,
                "mean_px": mean,
                "log_marginal_likelihood": lml,
                "predicted_mean_px": (mu + mean).tolist(),
                "predicted_sd_px": sd.tolist(),
                "fitted": {
                    "signal_var_px2": float(k.k1.k1.constant_value),
                    "length_px": float(k.k1.k2.length_scale),
                    "noise_var_px2": float(k.k2.noise_level),
                    "log_marginal_likelihood": float(fitted.log_marginal_likelihood_value_),
                },
            }
        )
    out = {
        "generator": "scripts/gen_gp_vectors.py",
        "sklearn_version": sklearn.__version__,
        "numpy_version": np.__version__,
        "noise_px": NOISE_PX,
        "inputs_px": xs.tolist(),
        "outputs_px": ys.tolist(),
        "queries_px": queries.tolist(),
        "axes": axes,
    }
    path = "tests/vectors/gp_sklearn.json"
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"wrote {path} (sklearn {sklearn.__version__})", file=sys.stderr)
    for axis, a in enumerate(axes):
        print(f"axis {axis}: fitted {a['fitted']}", file=sys.stderr)


if __name__ == "__main__":
    main()
