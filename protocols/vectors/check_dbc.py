#!/usr/bin/env python3
"""Checks that protocols/stu.dbc loads in cantools and decodes every CAN frame of the golden
vectors (can.json, every step with a "dbc" entry) to the signal values listed there.

Needs `cantools` (pip install cantools). Exit status 0 when every frame matches.
Run: python3 protocols/vectors/check_dbc.py
"""

import json
import math
import os
import sys

import cantools

HERE = os.path.dirname(os.path.abspath(__file__))


def main():
    db = cantools.database.load_file(os.path.join(HERE, "..", "stu.dbc"))
    with open(os.path.join(HERE, "can.json"), encoding="utf-8") as f:
        vectors = json.load(f)
    checked = failed = 0
    for case in vectors["cases"]:
        for step in case["steps"]:
            want = step.get("dbc")
            if want is None:
                continue
            msg = db.get_message_by_frame_id(step["id"])
            assert msg.is_extended_frame, msg.name
            got = db.decode_message(step["id"], bytes.fromhex(step["data"]),
                                    decode_choices=False)
            checked += 1
            ok = msg.name == want["message"] and set(got) == set(want["signals"]) and all(
                math.isclose(float(got[k]), float(v), rel_tol=0, abs_tol=1e-12)
                for k, v in want["signals"].items())
            if not ok:
                failed += 1
                print(f"{case['name']}: {msg.name} {step['data']}: got {got}, want {want}")
    print(f"check_dbc: {checked} frames decoded by cantools {cantools.__version__}")
    print(f"{checked - failed} passed, {failed} failed")
    return 1 if failed or checked == 0 else 0


if __name__ == "__main__":
    sys.exit(main())
