#!/usr/bin/env python3
"""Writes protocols/stu.dbc, the CAN database of ICD-CAN §3 (the star slots are multiplexed
signals, 64 slots, so the file is generated rather than typed). Standard library only.

Run: python3 protocols/vectors/gen_dbc.py
"""

import os

HERE = os.path.dirname(os.path.abspath(__file__))
EXT = 0x80000000  # DBC marks 29-bit identifiers with bit 31
SLOTS = 64
QUAT = "1.490116119384765625e-08"  # 2^-26
PX = "0.0001220703125"  # 2^-13


def sig(name, start, length, signed, scale="1", lo="0", hi="0", unit="", mux=""):
    m = f" {mux}" if mux else ""
    sign = "-" if signed else "+"
    return f' SG_ {name}{m} : {start}|{length}@0{sign} ({scale},0) [{lo}|{hi}] "{unit}" HOST\n'


def msg(fid, name, signals, comment):
    return (f"BO_ {fid | EXT} {name}: 8 STU\n" + "".join(signals) + "\n",
            f'CM_ BO_ {fid | EXT} "{comment}";\n')


CTR = sig("ExpCtr8", 7, 8, False, hi="255")
messages = [
    msg(0x1B70010, "STU_EXP_HEADER", [
        CTR, sig("Version", 15, 8, False, hi="255"), sig("StarCount", 23, 8, False, hi="64"),
        sig("AttPresent", 24, 1, False, hi="1"), sig("AttValid", 25, 1, False, hi="1"),
        sig("ExposureCounter", 39, 32, False, hi="4294967295")],
        "ICD-CAN 3.1: first frame of an exposure; StarCount tells how many STAR_A/STAR_B pairs follow."),
    msg(0x1B70011, "STU_EXP_TIME", [
        CTR, sig("TimeTag_us", 15, 56, False, hi="72057594037927935", unit="us")],
        "ICD-CAN 3.2: time tag, microseconds on the tracker clock."),
    msg(0x1B70012, "STU_EXP_TEMPS", [
        CTR, sig("CcdTemp", 15, 16, True, "0.01", "-327.68", "327.67", "degC"),
        sig("OpticsTemp", 31, 16, True, "0.01", "-327.68", "327.67", "degC")],
        "ICD-CAN 3.3: detector and optics temperatures."),
    msg(0x1B70013, "STU_EXP_ATT_A", [
        CTR, sig("QW", 15, 28, True, QUAT, "-1", "1"), sig("QX", 35, 28, True, QUAT, "-1", "1")],
        "ICD-CAN 3.4: q_stu_icrs w and x (Hamilton, scalar first); sent only if AttPresent."),
    msg(0x1B70014, "STU_EXP_ATT_B", [
        CTR, sig("QY", 15, 28, True, QUAT, "-1", "1"), sig("QZ", 35, 28, True, QUAT, "-1", "1")],
        "ICD-CAN 3.4: q_stu_icrs y and z; sent only if AttPresent."),
    msg(0x1B70020, "STU_STAR_A", [CTR, sig("StarSlot", 15, 8, False, hi="63", mux="M")] +
        [s for k in range(SLOTS) for s in (
            sig(f"Hip_{k:02d}", 23, 32, False, hi="4294967295", mux=f"m{k}"),
            sig(f"Mag_{k:02d}", 55, 16, True, "0.001", "-32.768", "32.767", "mag", f"m{k}"))],
        "ICD-CAN 3.5: star slot StarSlot: Hipparcos number and magnitude."),
    msg(0x1B70021, "STU_STAR_B", [CTR, sig("StarSlot", 15, 8, False, hi="63", mux="M")] +
        [s for k in range(SLOTS) for s in (
            sig(f"X_{k:02d}", 23, 24, True, PX, "-1024", "1023.9998779296875", "px", f"m{k}"),
            sig(f"Y_{k:02d}", 47, 24, True, PX, "-1024", "1023.9998779296875", "px", f"m{k}"))],
        "ICD-CAN 3.5: star slot StarSlot: centroid x, y in the pixel frame of csv-formats.md 1."),
]

text = 'VERSION "stu-hil ICD-CAN 1"\n\nNS_ :\n\tCM_\n\nBS_:\n\nBU_: STU HOST\n\n'
text += "".join(m for m, _ in messages)
text += 'CM_ BU_ STU "Star tracker unit";\nCM_ BU_ HOST "Flight computer or stu-hil daemon";\n'
text += "".join(c for _, c in messages)
with open(os.path.join(HERE, "..", "stu.dbc"), "w", encoding="ascii") as f:
    f.write(text)
print("wrote stu.dbc")
