#!/usr/bin/env python3
"""Golden vectors for the rules of csv-formats.md §1.1 / §1.1a and icd-telemetry.md §3.3 that
decide a number: the gnomonic projection with f_px, proper-motion propagation from J1991.25,
and quantisation (rounding of the binary value, range on the raw integer). Written from the
documents alone: Python 3.11 standard library, independent of the Rust code.

Writes icd.json beside this file. Run: python3 protocols/vectors/gen_icd_vectors.py
"""

import json
import math
import os

HERE = os.path.dirname(os.path.abspath(__file__))
F_PX = 256 / math.tan(math.radians(4.0))  # default 512 px, 8 deg detector (csv-formats §1.1)
MAS = math.pi / (180 * 3_600_000)


def projection():
    cases = []
    for v in [(0.0, 0.0, 1.0), (0.01, 0.0, 1.0), (0.0, -0.02, 1.0), (-0.03, 0.04, 0.998),
              (0.06, 0.05, 0.99), (0.5, 0.0, 0.0), (0.0, 0.1, -1.0)]:
        n = math.sqrt(sum(c * c for c in v))
        u = [c / n for c in v]
        px = None if u[2] <= 0 else [F_PX * u[0] / u[2], F_PX * u[1] / u[2]]
        cases.append({"direction": u, "px": px})
    return {"f_px": F_PX, "pixels": 512, "fov_deg": 8.0, "cases": cases}


def propagate(ra_deg, dec_deg, pmra, pmdec, epoch):
    a, d = math.radians(ra_deg), math.radians(dec_deg)
    p = [math.cos(d) * math.cos(a), math.cos(d) * math.sin(a), math.sin(d)]
    e = [-math.sin(a), math.cos(a), 0.0]
    n = [-math.sin(d) * math.cos(a), -math.sin(d) * math.sin(a), math.cos(d)]
    dt = epoch - 1991.25
    v = [p[i] + (e[i] * pmra + n[i] * pmdec) * MAS * dt for i in range(3)]
    norm = math.sqrt(sum(c * c for c in v))
    return [c / norm for c in v]


def proper_motion():
    stars = [
        # (label, ra_deg, dec_deg, pmra* mas/yr (includes cos dec), pmdec mas/yr)
        ("fast_mover_high_dec", 269.45, 4.69, -798.58, 10328.12),
        ("equator_east", 10.0, 0.0, 5000.0, 0.0),
        ("north_70", 120.0, 70.0, 3000.0, -2000.0),
        ("south_pole_region", 300.0, -85.0, -1500.0, 800.0),
        ("still", 45.0, 30.0, 0.0, 0.0),
    ]
    cases = []
    for label, ra, dec, pmra, pmdec in stars:
        for epoch in (1991.25, 2026.0, 2026.95, 2126.0):
            cases.append({"star": label, "ra_deg": ra, "dec_deg": dec, "pmra_mas_yr": pmra,
                          "pmdec_mas_yr": pmdec, "epoch_jyear": epoch,
                          "unit_vector": propagate(ra, dec, pmra, pmdec, epoch)})
    return cases


def round_half_away(x):
    """Round half away from zero; `a - floor(a)` is exact for doubles, so no 0.5 is added."""
    a = abs(x)
    whole = math.floor(a)
    r = whole + (1 if a - whole >= 0.5 else 0)
    return r if x >= 0 else -r


def quantisation():
    cases = []
    # field, value, units per LSB, raw min, raw max
    for field, value, per, lo, hi in [
        ("ccd_temp_c", 0.285, 100, -32768, 32767),
        ("ccd_temp_c", 0.005, 100, -32768, 32767),
        ("ccd_temp_c", -0.005, 100, -32768, 32767),
        ("ccd_temp_c", 327.674, 100, -32768, 32767),
        ("ccd_temp_c", 327.675, 100, -32768, 32767),
        ("ccd_temp_c", -327.684, 100, -32768, 32767),
        ("ccd_temp_c", -327.685, 100, -32768, 32767),
        ("x_px", -1.5 / 8192, 8192, -2**23, 2**23 - 1),
        ("x_px", 1024 - 2**-13, 8192, -2**23, 2**23 - 1),
        ("x_px", 1024 - 2**-14, 8192, -2**23, 2**23 - 1),
        ("x_px", -1024.0, 8192, -2**23, 2**23 - 1),
        ("x_px", 1024.0, 8192, -2**23, 2**23 - 1),
    ]:
        raw = round_half_away(value * per)
        cases.append({"field": field, "value": value,
                      "raw": raw if lo <= raw <= hi else None})
    return cases


def main():
    out = {"spec": "csv-formats.md 1.1, 1.1a; icd-telemetry.md 3.3",
           "projection": projection(), "proper_motion": proper_motion(),
           "quantisation": quantisation()}
    path = os.path.join(HERE, "icd.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
