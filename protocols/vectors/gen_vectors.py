#!/usr/bin/env python3
"""Golden vectors for the stu-hil wire protocols, from an implementation independent of the Rust
crate: Python 3.11 standard library only (struct, json, its own CRC code).

Writes uart.json, can.json, slcan.json and ccsds.json beside this file. Each case holds the wire
bytes as hex and what a conforming decoder must produce, as JSON. The specs are the markdown files
in protocols/ (ICD-TM, ICD-UART, ICD-CAN, ICD-OUT); section numbers below refer to them.

Run: python3 protocols/vectors/gen_vectors.py   (deterministic; rerun after any spec change)
"""

import json
import math
import os
import random
import struct

HERE = os.path.dirname(os.path.abspath(__file__))

# ---------------------------------------------------------------------------------------------
# CRCs (ICD-UART §3, ICD-OUT §2.3), written from the catalogue parameters.

def _crc32c_table():
    poly = 0x82F63B78  # 0x1EDC6F41 reflected
    table = []
    for i in range(256):
        c = i
        for _ in range(8):
            c = (c >> 1) ^ poly if c & 1 else c >> 1
        table.append(c)
    return table

_CRC32C = _crc32c_table()

def crc32c(data: bytes) -> int:
    """CRC-32/ISCSI: refin/refout, init 0xFFFFFFFF, xorout 0xFFFFFFFF."""
    c = 0xFFFFFFFF
    for b in data:
        c = _CRC32C[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF

def crc16_ibm3740(data: bytes) -> int:
    """CRC-16/IBM-3740 (CCITT-FALSE): poly 0x1021, init 0xFFFF, no reflection, xorout 0."""
    c = 0xFFFF
    for b in data:
        c ^= b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
    return c

assert crc32c(b"123456789") == 0xE3069283
assert crc16_ibm3740(b"123456789") == 0x29B1

# ---------------------------------------------------------------------------------------------
# ICD-TM: the exposure message, from raw (integer) field values.

MSG_EXPOSURE = 0x01
VERSION = 1
MAX_STARS = 64
HEADER_LEN = 35
STAR_LEN = 12
QUAT_ONE = 1 << 26
PX_SCALE = 8192

def be(value: int, n: int) -> bytes:
    """n-byte big-endian two's complement."""
    return (value & ((1 << (8 * n)) - 1)).to_bytes(n, "big")

def sbe(data: bytes) -> int:
    v = int.from_bytes(data, "big")
    bits = 8 * len(data)
    return v - (1 << bits) if v >> (bits - 1) else v

def raw_exposure(counter, time_us, ccd, optics, att_flags=0, quat=(0, 0, 0, 0), stars=()):
    return dict(counter=counter, time_us=time_us, ccd=ccd, optics=optics, att_flags=att_flags,
                quat=list(quat), stars=[list(s) for s in stars])

def build_message(r, version=VERSION, n_override=None):
    out = bytes([MSG_EXPOSURE, version]) + be(r["counter"], 4) + be(r["time_us"], 7)
    out += be(r["ccd"], 2) + be(r["optics"], 2) + bytes([r["att_flags"]])
    for q in r["quat"]:
        out += be(q, 4)
    n = len(r["stars"]) if n_override is None else n_override
    out += bytes([n])
    for hip, x, y, mag in r["stars"]:
        out += be(hip, 4) + be(x, 3) + be(y, 3) + be(mag, 2)
    assert n_override is not None or len(out) == HEADER_LEN + STAR_LEN * len(r["stars"])
    return out

def quat_raw(q):
    """Quantise a quaternion (ICD-TM §3: round half away from zero of value * 2^26)."""
    return [int(math.copysign(math.floor(abs(c) * QUAT_ONE + 0.5), c)) for c in q]

def unit_quat(rng):
    while True:
        q = [rng.gauss(0, 1) for _ in range(4)]
        n = math.sqrt(sum(c * c for c in q))
        if n > 1e-3:
            return [c / n for c in q]

def decode_message(body: bytes):
    """Reference decoder of ICD-TM §3.3: returns ("exposure", json) or ("bad", reason)."""
    if len(body) < 2:
        return ("bad", "too_short")
    if body[0] != MSG_EXPOSURE:
        return ("bad", "unknown_message")
    if body[1] != VERSION:
        return ("bad", "unsupported_version")
    if len(body) < HEADER_LEN:
        return ("bad", "too_short")
    counter = int.from_bytes(body[2:6], "big")
    time_us = int.from_bytes(body[6:13], "big")
    ccd = sbe(body[13:15])
    optics = sbe(body[15:17])
    flags = body[17]
    quat = [sbe(body[18 + 4 * i:22 + 4 * i]) for i in range(4)]
    n = body[34]
    if n > MAX_STARS:
        return ("bad", "invalid_field")
    if len(body) - HEADER_LEN != n * STAR_LEN:
        return ("bad", "length_mismatch")
    if flags & ~0x03:
        return ("bad", "invalid_field")
    present, valid = bool(flags & 1), bool(flags & 2)
    if valid and not present:
        return ("bad", "invalid_field")
    if present:
        if any(abs(q) > QUAT_ONE for q in quat):
            return ("bad", "invalid_field")
        attitude = {"q_stu_icrs": [q / QUAT_ONE for q in quat], "valid": valid}
    else:
        if any(quat):
            return ("bad", "invalid_field")
        attitude = None
    stars = []
    for i in range(n):
        s = body[HEADER_LEN + STAR_LEN * i:HEADER_LEN + STAR_LEN * (i + 1)]
        stars.append({"hip": int.from_bytes(s[0:4], "big"), "x_px": sbe(s[4:7]) / PX_SCALE,
                      "y_px": sbe(s[7:10]) / PX_SCALE, "mag": sbe(s[10:12]) / 1000})
    return ("exposure", {"counter": counter, "time_us": time_us, "ccd_temp_c": ccd / 100,
                         "optics_temp_c": optics / 100, "attitude": attitude, "stars": stars})

def exposure_json(r):
    kind, value = decode_message(build_message(r))
    assert kind == "exposure", value
    return value

def random_raw(rng, counter, n_stars, att_flags=3):
    q = quat_raw(unit_quat(rng)) if att_flags & 1 else [0, 0, 0, 0]
    stars = [(rng.randrange(1, 120000), rng.randrange(-256 * PX_SCALE, 256 * PX_SCALE),
              rng.randrange(-256 * PX_SCALE, 256 * PX_SCALE), rng.randrange(-1500, 7500))
             for _ in range(n_stars)]
    return raw_exposure(counter, 1_000_000 + 100_000 * counter + rng.randrange(1000),
                        rng.randrange(-2000, 4000), rng.randrange(-2000, 4000), att_flags, q, stars)

# ---------------------------------------------------------------------------------------------
# ICD-UART: SLIP framing with CRC-32C, and a reference stream decoder (§4).

FEND, FESC, TFEND, TFESC = 0xC0, 0xDB, 0xDC, 0xDD
MAX_FRAME_LEN = 1024

def stuff(data: bytes) -> bytes:
    out = bytearray()
    for b in data:
        if b == FEND:
            out += bytes([FESC, TFEND])
        elif b == FESC:
            out += bytes([FESC, TFESC])
        else:
            out.append(b)
    return bytes(out)

def frame(body: bytes) -> bytes:
    return bytes([FEND]) + stuff(body + crc32c(body).to_bytes(4, "big")) + bytes([FEND])

def uart_reference_decode(stream: bytes):
    """Events of ICD-UART §4 for a whole stream."""
    events = []
    buf = bytearray()
    wire = 0
    state = "collect"  # or "escape" or ("discard", reason)

    def bad(reason):
        events.append({"type": "bad_frame", "reason": reason, "len": wire})

    for b in stream:
        if isinstance(state, tuple):
            if b == FEND:
                bad(state[1])
                buf, wire, state = bytearray(), 0, "collect"
            else:
                wire += 1
            continue
        if state == "escape":
            if b == FEND:
                bad("bad_escape")
                buf, wire, state = bytearray(), 0, "collect"
                continue
            wire += 1
            if b in (TFEND, TFESC):
                buf.append(FEND if b == TFEND else FESC)
                state = "collect"
                if len(buf) > MAX_FRAME_LEN:
                    state = ("discard", "oversize")
            else:
                state = ("discard", "bad_escape")
            continue
        if b == FEND:
            if wire > 0:
                if len(buf) < 5:
                    bad("too_short")
                elif crc32c(bytes(buf[:-4])) != int.from_bytes(buf[-4:], "big"):
                    bad("bad_crc")
                elif buf[0] != MSG_EXPOSURE:
                    events.append({"type": "message", "msg_id": buf[0], "body": buf[:-4].hex()})
                else:
                    kind, value = decode_message(bytes(buf[:-4]))
                    if kind == "exposure":
                        events.append({"type": "exposure", "exposure": value})
                    else:
                        bad(value)
            buf, wire = bytearray(), 0
        elif b == FESC:
            wire += 1
            state = "escape"
        else:
            wire += 1
            buf.append(b)
            if len(buf) > MAX_FRAME_LEN:
                state = ("discard", "oversize")
    return events

def kinds(events):
    return [e["reason"] if e["type"] == "bad_frame" else e["type"] for e in events]

def uart_vectors():
    rng = random.Random(3)
    cases = []

    def add(name, description, stream, expect_kinds):
        events = uart_reference_decode(stream)
        assert kinds(events) == expect_kinds, (name, kinds(events), expect_kinds)
        cases.append({"name": name, "description": description, "hex": stream.hex(),
                      "events": events})

    def fr(r, **kw):
        return frame(build_message(r, **kw))

    e0 = raw_exposure(1, 1_000_000, 2150, 1875)
    add("zero_stars_no_attitude", "An exposure with no star and no attitude.", fr(e0),
        ["exposure"])
    q = quat_raw([0.5, -0.5, 0.5, 0.5])
    e1 = raw_exposure(2, 1_100_000, -512, 3, 3, q, [(32349, 1234 * 8192 // 10, -77777, 1460)])
    add("one_star_valid_attitude", "One star (Sirius) and a valid tracker attitude.", fr(e1),
        ["exposure"])
    emax = random_raw(rng, 3, MAX_STARS, att_flags=1)
    add("max_stars_invalid_attitude",
        "64 stars (the maximum) and an attitude present but flagged invalid.", fr(emax),
        ["exposure"])
    eneg = raw_exposure(4, 1_300_000, -4000, -1, 0, (0, 0, 0, 0),
                        [(11767, -255 * 8192 - 4096, -255 * 8192 - 1, -1),
                         (91262, -1, 300 * 8192, 0), (746, 300 * 8192, -300 * 8192, -1460)])
    add("negative_coordinates", "Negative and +-300 px coordinates, negative temperatures.",
        fr(eneg), ["exposure"])
    eext = raw_exposure(0xFFFFFFFF, (1 << 56) - 1, -32768, 32767, 3,
                        (QUAT_ONE, -QUAT_ONE, 0, QUAT_ONE - 1),
                        [(0xFFFFFFFF, -(1 << 23), (1 << 23) - 1, -32768),
                         (0, (1 << 23) - 1, -(1 << 23), 32767)])
    add("extreme_values", "Every field at the end of its range.", fr(eext), ["exposure"])
    seq = [random_raw(rng, 10 + i, i, att_flags=rng.choice([0, 1, 3])) for i in range(5)]
    add("stream_of_five", "Five exposures back to back.", b"".join(fr(r) for r in seq),
        ["exposure"] * 5)
    shared = fr(seq[0]) + fr(seq[1])[1:]
    add("shared_fend", "Two frames sharing one FEND between them (other encoders may do this).",
        shared, ["exposure"] * 2)
    add("leading_garbage", "Bytes before the first FEND (decoder started mid-frame).",
        bytes(range(1, 20)) + fr(e0), ["bad_crc", "exposure"])

    body = build_message(e1)
    crc = crc32c(body) ^ 0x00010000
    bad_crc = bytes([FEND]) + stuff(body + crc.to_bytes(4, "big")) + bytes([FEND])
    add("bad_crc", "A frame with one CRC bit flipped, then a good frame.", bad_crc + fr(e0),
        ["bad_crc", "exposure"])
    flipped = bytearray(build_message(e1))
    flipped[20] ^= 0x04
    add("bad_crc_payload_bit", "A payload bit flipped in transit, then a good frame.",
        bytes([FEND]) + stuff(bytes(flipped) + crc32c(body).to_bytes(4, "big")) + bytes([FEND])
        + fr(e0), ["bad_crc", "exposure"])
    full = fr(e1)
    add("truncated", "A frame cut off after 30 bytes (its end FEND lost), then a good frame.",
        full[:30] + fr(e0), ["bad_crc", "exposure"])
    add("truncated_short", "A frame cut off after 3 bytes, then a good frame.",
        full[:4] + fr(e0), ["too_short", "exposure"])
    add("garbage_between_frames", "Three garbage bytes, then 17, between good frames.",
        fr(e0) + bytes([1, 2, 3]) + fr(e1) + bytes(range(0x40, 0x51)) + fr(e0),
        ["exposure", "too_short", "exposure", "bad_crc", "exposure"])
    noise = bytes(rng.randrange(256) for _ in range(300))
    noise_events = kinds(uart_reference_decode(noise + fr(e1)))
    add("random_noise_then_frame", "300 random bytes (FENDs and FESCs among them), then a good "
        "frame: whatever the noise gives, the frame after it survives.", noise + fr(e1),
        noise_events)
    assert noise_events[-1] == "exposure"
    big = bytes([0x02, 1]) + bytes(rng.randrange(256) for _ in range(1100))
    add("oversize", "A well-formed 1106-byte frame (over the 1024-byte limit), then a good frame.",
        frame(big) + fr(e0), ["oversize", "exposure"])
    add("oversize_no_fend_long", "5000 bytes without a FEND, then a good frame.",
        bytes([FEND]) + bytes([0x55]) * 5000 + fr(e0), ["oversize", "exposure"])
    add("bad_escape", "FESC followed by 0x41 inside a frame, then a good frame.",
        bytes([FEND, 1, 2, FESC, 0x41, 3, 4, 5, 6, 7]) + fr(e0), ["bad_escape", "exposure"])
    add("escape_at_frame_end", "A frame ending in FESC FEND, then a good frame.",
        bytes([FEND, 1, 2, 3, 4, 5, 6, FESC, FEND]) + fr(e0)[1:], ["bad_escape", "exposure"])
    add("length_mismatch", "Good CRC but the star count says 2 and one star record follows.",
        frame(build_message(e1, n_override=2)), ["length_mismatch"])
    add("unsupported_version", "Version 2 exposure message.", frame(build_message(e1, version=2)),
        ["unsupported_version"])
    for name, desc, r in [
        ("invalid_valid_without_present", "Attitude flags 0x02: valid but not present.",
         dict(e0, att_flags=2)),
        ("invalid_reserved_flag", "A reserved attitude flag bit set.", dict(e1, att_flags=0x83)),
        ("invalid_quat_without_attitude", "Quaternion non-zero with no attitude present.",
         dict(e0, quat=[1, 0, 0, 0])),
        ("invalid_quat_range", "A quaternion component above 1.",
         dict(e1, quat=[QUAT_ONE + 1, 0, 0, 0])),
    ]:
        add(name, desc, frame(build_message(r)), ["invalid_field"])
    many = dict(e0, stars=[])
    add("invalid_star_count", "Star count 65 with 65 records.",
        frame(build_message(dict(many, stars=[(1, 0, 0, 0)] * 65))), ["invalid_field"])
    add("command_message", "A host -> tracker message id 0x81 passes through as a message.",
        frame(bytes([0x81, 1, 0xC0, 0xDB, 0x00])) + fr(e0), ["message", "exposure"])
    add("empty_frames", "Runs of FENDs (inter-frame fill) produce nothing.",
        bytes([FEND] * 5) + fr(e0) + bytes([FEND] * 3), ["exposure"])

    # Escape bytes at every position whose value the format leaves free (ICD-UART §2).
    base = raw_exposure(0x01020304, 0x05060708090A0B, 0x0C0D, 0x0E0F, 3,
                        (0x00111213, 0x00141516, -0x00171819, 0x001A1B1C),
                        [(0x1D1E1F20, 0x212223, 0x242526, 0x2728)])
    base_msg = build_message(base)
    covered = []
    for special in (FEND, FESC):
        for pos in range(len(base_msg) + 4):
            if pos < len(base_msg):
                m = bytearray(base_msg)
                m[pos] = special
                if decode_message(bytes(m))[0] != "exposure":
                    continue
                body = bytes(m)
            else:
                k = pos - len(base_msg)
                body = None
                for ctr in range(1 << 16):
                    m = bytearray(base_msg)
                    m[4:6] = ctr.to_bytes(2, "big")
                    if crc32c(bytes(m)).to_bytes(4, "big")[k] == special:
                        body = bytes(m)
                        break
                assert body is not None
            raw = body + crc32c(body).to_bytes(4, "big")
            assert raw[pos] == special
            covered.append(pos)
            add(f"escape_{special:02x}_at_{pos:02d}",
                f"Byte {pos} of body+CRC is 0x{special:02X} and must be stuffed.", frame(body),
                ["exposure"])
    return {"spec": "icd-uart.md", "max_frame_len": MAX_FRAME_LEN, "cases": cases,
            "escape_positions_covered": sorted(set(covered))}

# ---------------------------------------------------------------------------------------------
# ICD-CAN: frames of an exposure (§3) and the reassembly outcome by construction (§4).

ID_HEADER, ID_TIME, ID_TEMPS, ID_ATT_A, ID_ATT_B = 0x1B70010, 0x1B70011, 0x1B70012, 0x1B70013, 0x1B70014
ID_STAR_A, ID_STAR_B = 0x1B70020, 0x1B70021
TIMEOUT_US = 500_000

def i28_pair(a, b):
    return be(((a & 0xFFFFFFF) << 28) | (b & 0xFFFFFFF), 7)

def can_frames(r, version=VERSION, counter_byte=None):
    """[(id, data bytes, dbc message name, signals)] for one exposure (ICD-CAN §3)."""
    c8 = r["counter"] & 0xFF if counter_byte is None else counter_byte
    n = len(r["stars"])
    fl = r["att_flags"]
    out = [(ID_HEADER, bytes([c8, version, n, fl]) + be(r["counter"], 4), "STU_EXP_HEADER",
            {"ExpCtr8": c8, "Version": version, "StarCount": n, "AttPresent": fl & 1,
             "AttValid": (fl >> 1) & 1, "ExposureCounter": r["counter"]}),
           (ID_TIME, bytes([c8]) + be(r["time_us"], 7), "STU_EXP_TIME",
            {"ExpCtr8": c8, "TimeTag_us": r["time_us"]}),
           (ID_TEMPS, bytes([c8]) + be(r["ccd"], 2) + be(r["optics"], 2) + bytes(3),
            "STU_EXP_TEMPS", {"ExpCtr8": c8, "CcdTemp": r["ccd"] / 100,
                              "OpticsTemp": r["optics"] / 100})]
    if fl & 1:
        w, x, y, z = r["quat"]
        out.append((ID_ATT_A, bytes([c8]) + i28_pair(w, x), "STU_EXP_ATT_A",
                    {"ExpCtr8": c8, "QW": w / QUAT_ONE, "QX": x / QUAT_ONE}))
        out.append((ID_ATT_B, bytes([c8]) + i28_pair(y, z), "STU_EXP_ATT_B",
                    {"ExpCtr8": c8, "QY": y / QUAT_ONE, "QZ": z / QUAT_ONE}))
    for slot, (hip, x, y, mag) in enumerate(r["stars"]):
        out.append((ID_STAR_A, bytes([c8, slot]) + be(hip, 4) + be(mag, 2), "STU_STAR_A",
                    {"ExpCtr8": c8, "StarSlot": slot, f"Hip_{slot:02d}": hip,
                     f"Mag_{slot:02d}": mag / 1000}))
        out.append((ID_STAR_B, bytes([c8, slot]) + be(x, 3) + be(y, 3), "STU_STAR_B",
                    {"ExpCtr8": c8, "StarSlot": slot, f"X_{slot:02d}": x / PX_SCALE,
                     f"Y_{slot:02d}": y / PX_SCALE}))
    return out

def can_vectors():
    rng = random.Random(4)
    cases = []

    class Case:
        def __init__(self):
            self.steps, self.t = [], 0

        def frames(self, frames, dt=100):
            for fid, data, msg, sig in frames:
                self.t += dt
                step = {"t_us": self.t, "id": fid, "extended": True, "remote": False,
                        "data": data.hex()}
                if len(data) == 8:
                    step["dbc"] = {"message": msg, "signals": sig}
                self.steps.append(step)

        def raw_frame(self, fid, data, extended=True, dt=100):
            self.t += dt
            self.steps.append({"t_us": self.t, "id": fid, "extended": extended,
                               "remote": False, "data": data.hex()})

        def poll(self, t):
            self.t = t
            self.steps.append({"poll_us": t})

    def add(name, description, case, events):
        cases.append({"name": name, "description": description, "timeout_us": TIMEOUT_US,
                      "steps": case.steps, "events": events})

    def exp(r):
        return {"type": "exposure", "exposure": exposure_json(r)}

    def bad(reason, n, counter=None):
        return {"type": "bad_frame", "reason": reason, "len": n, "counter": counter}

    a = random_raw(rng, 20, 0, att_flags=0)
    b = random_raw(rng, 21, 3, att_flags=3)
    m = random_raw(rng, 22, MAX_STARS, att_flags=1)
    x = raw_exposure(0xFFFFFFFF, (1 << 56) - 1, -32768, 32767, 3,
                     (QUAT_ONE, -QUAT_ONE, -(1 << 25), QUAT_ONE - 1),
                     [(0xFFFFFFFF, -(1 << 23), (1 << 23) - 1, -32768),
                      (0, (1 << 23) - 1, -(1 << 23), 32767)])
    for name, desc, r in [("zero_stars_no_attitude", "HEADER, TIME, TEMPS only.", a),
                          ("three_stars_valid_attitude", "With ATT_A/ATT_B and three stars.", b),
                          ("max_stars", "64 stars, attitude present but invalid.", m),
                          ("extreme_values", "Every field at the end of its range.", x)]:
        c = Case()
        c.frames(can_frames(r))
        add(name, desc, c, [exp(r)])

    c = Case()
    c.frames(can_frames(a) + can_frames(b) + can_frames(dict(a, counter=255)) +
             can_frames(dict(a, counter=256)))
    add("sequence_with_wrap", "Four exposures; the counter byte wraps from 0xFF to 0x00.", c,
        [exp(a), exp(b), exp(dict(a, counter=255)), exp(dict(a, counter=256))])

    fb = can_frames(b)
    lost = 7  # STAR_A of slot 1
    c = Case()
    c.frames(fb[:lost] + fb[lost + 1:] + can_frames(a))
    add("lost_frame", "STAR_A of slot 1 lost: the exposure is dropped when STAR_B of slot 1 "
        "arrives, its remaining frames are ignored, the next exposure completes.", c,
        [bad("can_missing_frame", lost, b["counter"]), exp(a)])

    c = Case()
    c.frames(fb[:-1] + can_frames(a))
    add("lost_last_frame", "The last frame is lost; the next HEADER reports it.", c,
        [bad("can_missing_frame", len(fb) - 1, b["counter"]), exp(a)])

    c = Case()
    c.frames(fb[1:] + can_frames(a))
    add("lost_header", "The HEADER is lost: the first orphan frame is reported once, the rest "
        "are ignored, the next exposure completes.", c, [bad("can_counter_mismatch", 1), exp(a)])

    c = Case()
    swapped = fb[:5] + [fb[6], fb[5]] + fb[7:]
    c.frames(swapped + can_frames(a))
    add("reordered_frames", "Two frames of an exposure swapped.", c,
        [bad("can_missing_frame", 5, b["counter"]), exp(a)])

    stray = can_frames(a)[1]  # a TIME frame of exposure 20 inside exposure 21
    c = Case()
    c.frames(fb[:4] + [stray] + fb[4:])
    add("out_of_order_counter", "A frame with another exposure's counter inside an exposure in "
        "progress: reported, the exposure in progress still completes.", c,
        [bad("can_counter_mismatch", 1), exp(b)])

    c = Case()
    c.frames(fb[:4])
    c.poll(100 + TIMEOUT_US)
    c.poll(1000 + TIMEOUT_US)
    c.frames(fb[4:], dt=10)
    c.frames(can_frames(a))
    add("timeout", "Frames stop after four; a poll past the timeout reports it; late frames "
        "are ignored; the next exposure completes.", c,
        [bad("can_timeout", 4, b["counter"]), exp(a)])

    c = Case()
    c.frames(fb[:4])
    c.t += TIMEOUT_US
    c.frames(can_frames(a))
    add("timeout_seen_on_next_frame", "No poll: the timeout is found when the next frame "
        "arrives.", c, [bad("can_timeout", 4, b["counter"]), exp(a)])

    c = Case()
    fa = can_frames(a)
    c.frames(fa[:1])
    c.raw_frame(0x123, bytes([1, 2, 3]), extended=False)
    c.raw_frame(0x1B70099, bytes(8))
    c.raw_frame(ID_TIME & 0x7FF, bytes(8), extended=False)
    c.frames(fa[1:])
    add("foreign_frames", "Frames of other nodes (11-bit, other 29-bit ids) are ignored.", c,
        [exp(a)])

    c = Case()
    c.frames(fa[:1])
    c.raw_frame(ID_TIME, fa[1][1][:7])
    c.frames(fa[1:])
    add("bad_length", "A TIME frame with 7 data bytes is reported; the good TIME frame that "
        "follows still fits the sequence.", c, [bad("can_bad_length", 1), exp(a)])

    c = Case()
    c.frames(can_frames(a, version=2) + can_frames(b))
    add("unsupported_version", "HEADER with version 2: reported, its frames ignored.", c,
        [bad("unsupported_version", 1, a["counter"]), exp(b)])

    c = Case()
    hdr = list(can_frames(a)[0])
    hdr[1] = bytes([0x77]) + hdr[1][1:]
    hdr[3] = dict(hdr[3], ExpCtr8=0x77)
    c.frames([tuple(hdr)] + can_frames(b))
    add("header_counter_mismatch", "HEADER whose counter byte disagrees with its full "
        "counter.", c, [bad("invalid_field", 1, a["counter"]), exp(b)])

    bf = dict(b, att_flags=0x81)
    c = Case()
    c.frames(can_frames(bf) + can_frames(a))
    add("reserved_att_flag", "Reserved attitude flag bit: reported when complete.", c,
        [bad("invalid_field", len(can_frames(bf)), b["counter"]), exp(a)])

    c = Case()
    c.frames(fb[:6] + can_frames(a))
    add("new_header_before_complete", "A new HEADER arrives while an exposure is incomplete.",
        c, [bad("can_missing_frame", 6, b["counter"]), exp(a)])
    return {"spec": "icd-can.md", "cases": cases}

# ---------------------------------------------------------------------------------------------
# ICD-CAN §5: slcan lines.

def slcan_line(fid, data, extended=True, remote=False, dlc=None):
    kind = {(False, False): "t", (True, False): "T", (False, True): "r", (True, True): "R"}
    head = kind[(extended, remote)] + (f"{fid:08X}" if extended else f"{fid:03X}")
    n = len(data) if dlc is None else dlc
    return head + str(n) + ("" if remote else data.hex().upper()) + "\r"

def slcan_vectors():
    def fj(fid, data, extended=True, remote=False, dlc=None):
        return {"id": fid, "extended": extended, "remote": remote,
                "len": len(data) if dlc is None else dlc, "data": "" if remote else data.hex()}

    frame_lines = []
    for fid, data, ext, rem, dlc in [
        (0x1B70010, bytes([0x14, 1, 0, 0, 0, 0, 0, 0x14]), True, False, None),
        (0x123, bytes([0xDE, 0xAD]), False, False, None),
        (0x7FF, b"", False, False, None),
        (0x1FFFFFFF, bytes(range(8)), True, False, None),
        (0x000, b"", False, True, 4),
        (0x1B70011, b"", True, True, 8),
    ]:
        frame_lines.append({"line": slcan_line(fid, data, ext, rem, dlc),
                            "frame": fj(fid, data, ext, rem, dlc), "timestamp_ms": None})
    frame_lines.append({"line": "t1232abcd\r", "frame": fj(0x123, bytes([0xAB, 0xCD]), False),
                        "timestamp_ms": None})
    frame_lines.append({"line": "t1232ABCDEA5F\r", "frame": fj(0x123, bytes([0xAB, 0xCD]), False),
                        "timestamp_ms": 0xEA5F})
    bad_lines = ["t12\r", "T1B7001\r", "t1239\r", "t12X1AA\r", "t8000\r", "T200000000\r",
                 "t1232ABC\r", "t1232ABCDE\r", "T1B70010800\r", "x\r", "t1231GG\r"]
    host_lines = [
        {"bytes": "0d", "event": {"type": "ok"}},
        {"bytes": "7a0d", "event": {"type": "transmit_ok"}},
        {"bytes": "5a0d", "event": {"type": "transmit_ok"}},
        {"bytes": "07", "event": {"type": "error"}},
        {"bytes": b"V1013\r".hex(), "event": {"type": "version", "value": "1013"}},
        {"bytes": b"v1013\r".hex(), "event": {"type": "version", "value": "1013"}},
        {"bytes": b"NSTU1\r".hex(), "event": {"type": "serial_number", "value": "STU1"}},
    ]
    # Adapter dialogue (ICD-CAN §5.2): replies of an adapter that starts closed, no bit rate,
    # version "1013", serial "STU1".
    sessions = []
    def session(name, lines, replies, accepted):
        sessions.append({"name": name, "input": "".join(lines), "replies": replies.hex(),
                         "accepted": accepted})
    session("open_without_bitrate", ["O\r"], b"\x07", [])
    session("bring_up", ["S8\r", "O\r", "V\r", "v\r", "N\r", "C\r"],
            b"\r\rV1013\rv1013\rNSTU1\r\r",
            ["set_bitrate_8", "open", "version", "firmware_version", "serial_number", "close"])
    session("transmit", ["S6\r", "O\r", "t1230\r", "T01B700102AABB\r", "S4\r", "C\r", "t1230\r"],
            b"\r\rz\rZ\r\x07\r\x07", ["set_bitrate_6", "open", "transmit", "transmit", "close"])
    session("bad_commands", ["S9\r", "X\r", "\r", "O1\r", "C\r"], b"\x07\x07\r\x07\x07", [])
    session("crlf", ["S8\r\n", "O\r\n"], b"\r\r", ["set_bitrate_8", "open"])

    # A whole tracker stream through slcan: an exposure as T lines, a broken line, another.
    rng = random.Random(5)
    r1 = random_raw(rng, 40, 2, att_flags=3)
    r2 = random_raw(rng, 41, 0, att_flags=0)
    text = "\r" + "".join(slcan_line(fid, data) for fid, data, _, _ in can_frames(r1))
    text += "T1B7G010800\r" + "".join(slcan_line(fid, data) for fid, data, _, _ in can_frames(r2))
    text += "z\r\x07"
    stream = {"hex": text.encode().hex(), "events": [
        {"type": "exposure", "exposure": exposure_json(r1)},
        {"type": "bad_frame", "reason": "slcan_bad_line", "len": 1, "counter": None},
        {"type": "exposure", "exposure": exposure_json(r2)}]}
    return {"spec": "icd-can.md#5", "frame_lines": frame_lines, "bad_lines": bad_lines,
            "host_lines": host_lines, "adapter_sessions": sessions, "decoder_stream": stream}

# ---------------------------------------------------------------------------------------------
# ICD-OUT: CCSDS Space Packets.

APID_ATTITUDE, APID_ATTITUDE_V2, APID_CENTROIDS, APID_REFERENCE = 0x100, 0x102, 0x101, 0x110
APID_HOUSEKEEPING = 0x130
REASONS = {"valid": 0, "too_few_stars": 1, "residual_test_failed": 2,
           "inconsistent_identification": 3, "no_solution": 4, "poorly_conditioned": 5}

def cuc(time_us):
    coarse, frac = divmod(time_us, 1_000_000)
    fine = ((frac << 24) + 500_000) // 1_000_000
    return bytes([0x2F]) + coarse.to_bytes(4, "big") + fine.to_bytes(3, "big")

def space_packet(apid, seq, time_us, user, version=0, ptype=0, shf=1, flags=3, pfield=None):
    sec = cuc(time_us)
    if pfield is not None:
        sec = bytes([pfield]) + sec[1:]
    data_field = sec + user
    length = len(data_field) + 2 - 1
    first = (version << 13) | (ptype << 12) | (shf << 11) | apid
    pkt = struct.pack(">HHH", first, (flags << 14) | seq, length) + data_field
    return pkt + crc16_ibm3740(pkt).to_bytes(2, "big")

def ccsds_vectors():
    rng = random.Random(6)
    cases = []
    def add(name, description, pkt, expect):
        c = {"name": name, "description": description, "hex": pkt.hex()}
        c.update(expect)
        cases.append(c)

    q = unit_quat(rng)
    qb = unit_quat(rng)
    att = {"type": "attitude", "counter": 123456, "time_us": 3_600_000_123, "valid": True,
           "stars_used": 17, "q_stu_icrs": q, "q_body_icrs": qb, "residual_rms_arcsec": 1.875,
           "samples_learned": 9_876_543_210, "frozen": False, "mode": "external"}
    modes = {"off": 0, "external": 1, "self_solution": 2, "bootstrap": 3}
    def att_user(a):
        flags = int(a["valid"]) | (int(a["frozen"]) << 1)
        return (struct.pack(">IBBH", a["counter"], flags, modes[a["mode"]], a["stars_used"])
                + struct.pack(">4d", *a["q_stu_icrs"]) + struct.pack(">4d", *a["q_body_icrs"])
                + struct.pack(">dQ", a["residual_rms_arcsec"], a["samples_learned"]))
    add("attitude", "Corrected attitude, valid, learning from an external reference.",
        space_packet(APID_ATTITUDE, 0, att["time_us"], att_user(att)),
        {"apid": APID_ATTITUDE, "seq_count": 0, "packet": att})
    att2 = dict(att, valid=False, frozen=True, mode="bootstrap", stars_used=0, time_us=0,
                residual_rms_arcsec=0.0, samples_learned=0)
    add("attitude_frozen_wrapped_seq", "Invalid, frozen, bootstrap mode, sequence count 16383.",
        space_packet(APID_ATTITUDE, 16383, 0, att_user(att2)),
        {"apid": APID_ATTITUDE, "seq_count": 16383, "packet": att2})
    stars = [{"hip": rng.randrange(1, 120000), "x_meas_px": rng.uniform(-256, 256),
              "y_meas_px": rng.uniform(-256, 256), "x_corr_px": rng.uniform(-256, 256),
              "y_corr_px": rng.uniform(-256, 256)} for _ in range(3)]
    cen = {"type": "centroids", "counter": 77, "time_us": 12_345_678_901, "stars": stars}
    def cen_user(c):
        u = struct.pack(">IH", c["counter"], len(c["stars"]))
        for s in c["stars"]:
            u += struct.pack(">I4d", s["hip"], s["x_meas_px"], s["y_meas_px"], s["x_corr_px"],
                             s["y_corr_px"])
        return u
    add("centroids", "Three corrected centroids.", space_packet(APID_CENTROIDS, 5, cen["time_us"],
        cen_user(cen)), {"apid": APID_CENTROIDS, "seq_count": 5, "packet": cen})
    cen0 = dict(cen, stars=[])
    add("centroids_empty", "No stars.", space_packet(APID_CENTROIDS, 6, cen["time_us"],
        cen_user(cen0)), {"apid": APID_CENTROIDS, "seq_count": 6, "packet": cen0})
    ref = {"type": "reference", "counter": 123456, "time_us": 3_600_000_123, "valid": True,
           "q_stu_icrs": q}
    ref_user = struct.pack(">IB", ref["counter"], 1) + struct.pack(">4d", *q)
    add("reference", "Reference attitude for exposure 123456.",
        space_packet(APID_REFERENCE, 42, ref["time_us"], ref_user),
        {"apid": APID_REFERENCE, "seq_count": 42, "packet": ref})
    good = space_packet(APID_REFERENCE, 42, ref["time_us"], ref_user)
    bad = bytearray(good)
    bad[20] ^= 1
    add("bad_crc", "One bit flipped.", bytes(bad), {"error": "bad_crc"})
    add("truncated", "Last byte missing.", good[:-1], {"error": "too_short"})
    add("header_only", "Three bytes.", good[:3], {"error": "too_short"})
    add("trailing_bytes", "A byte after the packet.", good + b"\x00", {"error": "trailing_bytes"})
    add("unknown_apid", "APID 0x7FF.", space_packet(0x7FF, 0, 0, ref_user),
        {"error": "unknown_apid"})
    add("bad_time_code", "CUC P-field 0x1E (CCSDS epoch, 2 fine octets).",
        space_packet(APID_REFERENCE, 0, 0, ref_user, pfield=0x1E), {"error": "bad_time_code"})
    add("telecommand_type", "Packet type bit set (TC).",
        space_packet(APID_REFERENCE, 0, 0, ref_user, ptype=1), {"error": "bad_primary_header"})
    add("segmented", "Sequence flags 01 (first segment).",
        space_packet(APID_REFERENCE, 0, 0, ref_user, flags=1), {"error": "bad_primary_header"})
    add("length_mismatch", "Reference packet one byte short of its layout.",
        space_packet(APID_REFERENCE, 0, 0, ref_user[:-1]), {"error": "length_mismatch"})
    add("invalid_mode", "Learning mode 9.",
        space_packet(APID_ATTITUDE, 0, 0, att_user(att)[:5] + b"\x09" + att_user(att)[6:]),
        {"error": "invalid_field"})

    # ICD-OUT §3.4: APID 0x102, 148 bytes: §3.1's 88 bytes, then reason, reserved, stars
    # offered, three sigmas, three correlations, the statistic. Flags bit 0 = (reason == 0).
    def att2_user(a, flags=None, reason=None, reserved=0):
        f = (int(a["reason"] == "valid") | (int(a["frozen"]) << 1)) if flags is None else flags
        code = REASONS[a["reason"]] if reason is None else reason
        u = (struct.pack(">IBBH", a["counter"], f, modes[a["mode"]], a["stars_used"])
             + struct.pack(">4d", *a["q_stu_icrs"]) + struct.pack(">4d", *a["q_body_icrs"])
             + struct.pack(">dQ", a["residual_rms_arcsec"], a["samples_learned"])
             + struct.pack(">BBH", code, reserved, a["stars_offered"])
             + struct.pack(">3d", *a["sigma_arcsec"]) + struct.pack(">3d", *a["correlations"])
             + struct.pack(">d", a["statistic"]))
        assert len(u) == 148
        return u
    v2 = {"type": "attitude_v2", "counter": 654321, "time_us": 7_200_000_456, "frozen": False,
          "mode": "self_solution", "stars_used": 12, "q_stu_icrs": q, "q_body_icrs": qb,
          "residual_rms_arcsec": 3.25, "samples_learned": 123_456, "reason": "valid",
          "stars_offered": 14, "sigma_arcsec": [0.61, 0.58, 11.5],
          "correlations": [0.125, -0.03125, 0.5], "statistic": 0.96875}
    add("attitude_v2_valid", "Version-2 attitude, valid, with its covariance and statistic.",
        space_packet(APID_ATTITUDE_V2, 0, v2["time_us"], att2_user(v2)),
        {"apid": APID_ATTITUDE_V2, "seq_count": 0, "packet": v2})
    v2r = dict(v2, reason="inconsistent_identification", frozen=True, mode="external",
               stars_used=3, stars_offered=15, statistic=412.5, residual_rms_arcsec=1234.0)
    add("attitude_v2_rejected", "A computed solution that failed the identification check: "
        "carried with valid = 0, reason 3, frozen.",
        space_packet(APID_ATTITUDE_V2, 1, v2["time_us"], att2_user(v2r)),
        {"apid": APID_ATTITUDE_V2, "seq_count": 1, "packet": v2r})
    ident = [1.0, 0.0, 0.0, 0.0]
    v2n = dict(v2, reason="no_solution", mode="off", stars_used=0, stars_offered=1,
               q_stu_icrs=ident, q_body_icrs=ident, residual_rms_arcsec=0.0,
               sigma_arcsec=[0.0] * 3, correlations=[0.0] * 3, statistic=0.0, time_us=0)
    add("attitude_v2_no_solution", "No solution (one star): identity quaternions, zero "
        "statistics, reason 4, sequence count 16383.",
        space_packet(APID_ATTITUDE_V2, 16383, 0, att2_user(v2n)),
        {"apid": APID_ATTITUDE_V2, "seq_count": 16383, "packet": v2n})
    for code, name in [(1, "too_few_stars"), (2, "residual_test_failed"),
                       (5, "poorly_conditioned")]:
        c = dict(v2, reason=name, stars_used=2, stars_offered=2)
        add(f"attitude_v2_reason_{code}", f"Reason {code} ({name}) with valid = 0.",
            space_packet(APID_ATTITUDE_V2, 2 + code, v2["time_us"], att2_user(c)),
            {"apid": APID_ATTITUDE_V2, "seq_count": 2 + code, "packet": c})
    add("attitude_v2_reason_6", "Reason code 6 (above 5).",
        space_packet(APID_ATTITUDE_V2, 0, 0, att2_user(v2r, reason=6)),
        {"error": "invalid_field"})
    add("attitude_v2_reserved", "Reserved byte 89 nonzero.",
        space_packet(APID_ATTITUDE_V2, 0, 0, att2_user(v2, reserved=0x10)),
        {"error": "invalid_field"})
    add("attitude_v2_valid_with_reason", "Flags bit 0 set but reason 2.",
        space_packet(APID_ATTITUDE_V2, 0, 0, att2_user(v2, flags=1, reason=2)),
        {"error": "invalid_field"})
    add("attitude_v2_invalid_with_reason_0", "Flags bit 0 clear but reason 0.",
        space_packet(APID_ATTITUDE_V2, 0, 0, att2_user(v2, flags=0, reason=0)),
        {"error": "invalid_field"})
    add("attitude_v2_reserved_flag", "Flags bit 2 set.",
        space_packet(APID_ATTITUDE_V2, 0, 0, att2_user(v2, flags=0b101)),
        {"error": "invalid_field"})
    add("attitude_v2_v1_length", "APID 0x102 with the 88-byte version-1 user data.",
        space_packet(APID_ATTITUDE_V2, 0, 0, att_user(att)), {"error": "length_mismatch"})
    add("attitude_v1_v2_length", "APID 0x100 with 148 bytes of version-2 user data.",
        space_packet(APID_ATTITUDE, 0, 0, att2_user(v2)), {"error": "length_mismatch"})
    housekeeping_vectors(add, modes)
    return {"spec": "icd-output.md", "cases": cases}

def housekeeping_vectors(add, modes):
    """ICD-OUT §3.5: APID 0x130, 68 bytes: flags (bit 0 reference check active, bit 1 paused at
    the bound, only with bit 0), learning mode, reserved u16, rigid part x, y, roll (f64 arcsec),
    references received and rejected (u64), lattice age (f64 s), installs and jobs cancelled
    (u64)."""
    def hk_user(h, flags=None, mode=None, reserved=0):
        f = (int(h["reference_check"]) | (int(h["reference_paused"]) << 1)) if flags is None \
            else flags
        u = (struct.pack(">BBH", f, modes[h["mode"]] if mode is None else mode, reserved)
             + struct.pack(">3d", *h["rigid_arcsec"])
             + struct.pack(">QQ", h["references_received"], h["references_rejected"])
             + struct.pack(">dQQ", h["lattice_age_s"], h["lattice_installs"],
                           h["jobs_cancelled"]))
        assert len(u) == 68
        return u
    hk = {"type": "housekeeping", "time_us": 9_000_000_250, "reference_check": True,
          "reference_paused": False, "mode": "external", "rigid_arcsec": [12.25, -3.5, 57.125],
          "references_received": 1_500, "references_rejected": 7, "lattice_age_s": 0.375,
          "lattice_installs": 42, "jobs_cancelled": 1}
    add("housekeeping", "Housekeeping, external learning, reference check active, not paused.",
        space_packet(APID_HOUSEKEEPING, 0, hk["time_us"], hk_user(hk)),
        {"apid": APID_HOUSEKEEPING, "seq_count": 0, "packet": hk})
    paused = dict(hk, reference_paused=True, rigid_arcsec=[60.0, -0.5, 1.0],
                  references_rejected=2**40 + 3, jobs_cancelled=0)
    add("housekeeping_paused", "Learning from the reference paused at a 60 arcsec bound.",
        space_packet(APID_HOUSEKEEPING, 1, hk["time_us"], hk_user(paused)),
        {"apid": APID_HOUSEKEEPING, "seq_count": 1, "packet": paused})
    off = dict(hk, time_us=0, reference_check=False, mode="self_solution",
               rigid_arcsec=[0.0] * 3, references_received=0, references_rejected=0,
               lattice_age_s=3601.5, lattice_installs=0)
    add("housekeeping_inactive", "Self learning: no reference check, rigid part 0, before the "
        "first exposure (time 0), sequence count 16383.",
        space_packet(APID_HOUSEKEEPING, 16383, 0, hk_user(off)),
        {"apid": APID_HOUSEKEEPING, "seq_count": 16383, "packet": off})
    add("housekeeping_paused_inactive", "Flags bit 1 (paused) without bit 0 (active).",
        space_packet(APID_HOUSEKEEPING, 0, 0, hk_user(hk, flags=0b10)),
        {"error": "invalid_field"})
    add("housekeeping_reserved_flag", "Flags bit 2 set.",
        space_packet(APID_HOUSEKEEPING, 0, 0, hk_user(hk, flags=0b101)),
        {"error": "invalid_field"})
    add("housekeeping_reserved", "Reserved bytes 2-3 nonzero.",
        space_packet(APID_HOUSEKEEPING, 0, 0, hk_user(hk, reserved=0x0100)),
        {"error": "invalid_field"})
    add("housekeeping_invalid_mode", "Learning mode 4.",
        space_packet(APID_HOUSEKEEPING, 0, 0, hk_user(hk, mode=4)), {"error": "invalid_field"})
    add("housekeeping_length", "APID 0x130 one byte short of its layout.",
        space_packet(APID_HOUSEKEEPING, 0, 0, hk_user(hk)[:-1]), {"error": "length_mismatch"})

def main():
    for name, fn in [("uart", uart_vectors), ("can", can_vectors), ("slcan", slcan_vectors),
                     ("ccsds", ccsds_vectors)]:
        path = os.path.join(HERE, f"{name}.json")
        with open(path, "w", encoding="utf-8") as f:
            json.dump(fn(), f, indent=1)
            f.write("\n")
        print(f"wrote {path}")

if __name__ == "__main__":
    main()
