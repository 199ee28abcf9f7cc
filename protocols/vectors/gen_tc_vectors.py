#!/usr/bin/env python3
"""Golden vectors for the telecommands of ICD-OUT §5 and their acknowledgements, written from
icd-output.md alone: Python 3.11 standard library only, its own CRC, independent of the Rust
crate and of gen_vectors.py.

Writes tc.json beside this file:
- "telecommands": bytes as hex and what a receiver decides (§5.3): the command and its
  header, or the rejection reason and the header it is acknowledged with (null: no ack).
- "acks": acknowledgement packets (§5.4) with their fields, and malformed ones a receiver
  rejects with the listed error.

Run: python3 protocols/vectors/gen_tc_vectors.py   (deterministic; rerun after any spec change)
"""

import json
import math
import os
import struct

HERE = os.path.dirname(os.path.abspath(__file__))

TC_APID = 0x180
ACK_APID = 0x120
CODES = {"freeze": 1, "unfreeze": 2, "checkpoint_now": 3, "reset_model": 4, "set_sigma": 5}
REASONS = ["too_short", "trailing_bytes", "bad_primary_header", "bad_crc", "unknown_apid",
           "unknown_command", "length_mismatch", "invalid_argument", "rate_limited",
           "execution_failed", "no_checkpoint"]


def crc16(data: bytes) -> int:
    """CRC-16/IBM-3740: poly 0x1021, init 0xFFFF, no reflection, no final XOR (§2.3)."""
    c = 0xFFFF
    for b in data:
        c ^= b << 8
        for _ in range(8):
            c = ((c << 1) ^ 0x1021) & 0xFFFF if c & 0x8000 else (c << 1) & 0xFFFF
    return c


assert crc16(b"123456789") == 0x29B1


def tc_packet(data_field: bytes, seq: int, *, apid=TC_APID, ptype=1, sec=1, flags=3,
              length=None, pec=True, corrupt_pec=False) -> bytes:
    """§5.1: primary header | command code (the secondary header) and arguments | PEC."""
    first = (0 << 13) | (ptype << 12) | (sec << 11) | apid
    psc = (flags << 14) | (seq % 16384)
    n = len(data_field) + (2 if pec else 0)
    if length is None:
        length = n - 1
    body = struct.pack(">HHH", first, psc, length) + data_field
    if not pec:
        return body
    c = crc16(body) ^ (0x0001 if corrupt_pec else 0)
    return body + struct.pack(">H", c)


def args(command, **kw) -> bytes:
    code = CODES[command]
    if command == "reset_model":
        return bytes([code]) + kw.get("confirm", b"RESET")
    if command == "set_sigma":
        return bytes([code, kw["mode"]]) + struct.pack(">d", kw["sigma_px"])
    return bytes([code])


def accepted(name, command, seq, description, expected_command):
    return {
        "name": name,
        "description": description,
        "hex": tc_packet(args(command, **expected_command.get("wire", {})), seq).hex(),
        "decision": "accept",
        "command": {k: v for k, v in expected_command.items() if k != "wire"},
        "header": {"apid": TC_APID, "seq_count": seq % 16384},
    }


def rejected(name, wire: bytes, reason, header, command_code, description):
    return {
        "name": name,
        "description": description,
        "hex": wire.hex(),
        "decision": "reject",
        "reason": reason,
        "header": header,
        "command_code": command_code,
    }


def telecommands():
    h = lambda seq, apid=TC_APID: {"apid": apid, "seq_count": seq}
    cases = [
        accepted("freeze", "freeze", 0, "FREEZE, the first of Yamcs' counts",
                 {"type": "freeze"}),
        accepted("unfreeze", "unfreeze", 1, "UNFREEZE", {"type": "unfreeze"}),
        accepted("checkpoint_now", "checkpoint_now", 2, "CHECKPOINT_NOW",
                 {"type": "checkpoint_now"}),
        accepted("reset_model", "reset_model", 3, "RESET_MODEL with its confirmation",
                 {"type": "reset_model"}),
        accepted("set_sigma_fixed", "set_sigma", 4, "SET_SIGMA fixed 12.5 px",
                 {"type": "set_sigma", "mode": "fixed", "sigma_px": 12.5,
                  "wire": {"mode": 1, "sigma_px": 12.5}}),
        accepted("set_sigma_auto", "set_sigma", 5, "SET_SIGMA back to auto (sigma 0)",
                 {"type": "set_sigma", "mode": "auto", "sigma_px": 0.0,
                  "wire": {"mode": 0, "sigma_px": 0.0}}),
        accepted("freeze_last_seq", "freeze", 16383, "the largest sequence count",
                 {"type": "freeze"}),
    ]
    good = tc_packet(args("freeze"), 9)
    cases += [
        rejected("header_only_5_bytes", good[:5], "too_short", None, 0,
                 "fewer than the 6 header bytes: counted, not acknowledged"),
        rejected("shorter_than_length_field", good[:-1], "too_short", h(9), 0,
                 "one byte less than the length field says"),
        rejected("no_pec", tc_packet(args("freeze"), 9, pec=False, length=0), "too_short",
                 h(9), 0, "a code and no PEC: below the 9-byte minimum"),
        rejected("trailing_bytes", good + b"\x00", "trailing_bytes", h(9), 0,
                 "one byte after the packet"),
        rejected("telemetry_type", tc_packet(args("freeze"), 9, ptype=0), "bad_primary_header",
                 h(9), 0, "type bit 0 (telemetry)"),
        rejected("no_secondary_header_flag", tc_packet(args("freeze"), 9, sec=0),
                 "bad_primary_header", h(9), 0, "secondary header flag 0"),
        rejected("segmented", tc_packet(args("freeze"), 9, flags=1), "bad_primary_header",
                 h(9), 0, "sequence flags 01 (first segment)"),
        rejected("bad_crc", tc_packet(args("freeze"), 9, corrupt_pec=True), "bad_crc", h(9), 0,
                 "PEC off by one bit"),
        rejected("unknown_apid", tc_packet(args("freeze"), 9, apid=0x181), "unknown_apid",
                 h(9, 0x181), 0, "APID 0x181"),
        rejected("unknown_command", tc_packet(bytes([9]), 9), "unknown_command", h(9), 9,
                 "command code 9"),
        rejected("command_code_zero", tc_packet(bytes([0]), 9), "unknown_command", h(9), 0,
                 "command code 0"),
        rejected("freeze_with_argument", tc_packet(bytes([1, 0]), 9), "length_mismatch", h(9), 1,
                 "FREEZE takes no argument"),
        rejected("set_sigma_short", tc_packet(bytes([5, 1]) + struct.pack(">f", 1.0), 9),
                 "length_mismatch", h(9), 5, "SET_SIGMA with a 4-byte value"),
        rejected("reset_lowercase", tc_packet(args("reset_model", confirm=b"reset"), 9),
                 "invalid_argument", h(9), 4, "the confirmation must be RESET exactly"),
        rejected("set_sigma_negative", tc_packet(args("set_sigma", mode=1, sigma_px=-1.0), 9),
                 "invalid_argument", h(9), 5, "fixed sigma must be > 0"),
        rejected("set_sigma_zero", tc_packet(args("set_sigma", mode=1, sigma_px=0.0), 9),
                 "invalid_argument", h(9), 5, "fixed sigma must be > 0"),
        rejected("set_sigma_nan", tc_packet(args("set_sigma", mode=1, sigma_px=math.nan), 9),
                 "invalid_argument", h(9), 5, "fixed sigma must be finite"),
        rejected("set_sigma_infinite", tc_packet(args("set_sigma", mode=1, sigma_px=math.inf),
                                                 9),
                 "invalid_argument", h(9), 5, "fixed sigma must be finite"),
        rejected("set_sigma_auto_with_value",
                 tc_packet(args("set_sigma", mode=0, sigma_px=3.0), 9), "invalid_argument",
                 h(9), 5, "AUTO carries sigma 0"),
        rejected("set_sigma_auto_negative_zero",
                 tc_packet(args("set_sigma", mode=0, sigma_px=-0.0), 9), "invalid_argument",
                 h(9), 5, "AUTO carries +0.0 exactly (all bits zero)"),
        rejected("set_sigma_mode_2", tc_packet(args("set_sigma", mode=2, sigma_px=3.0), 9),
                 "invalid_argument", h(9), 5, "mode 2 is not defined"),
    ]
    return cases


def cuc(time_us):
    coarse, frac = divmod(time_us, 10**6)
    return coarse, (frac * 2**24 + 500000) // 10**6


def ack_packet(time_us, seq, tc_apid, tc_seq, code, result, reason, reserved=0):
    """§5.4 on the telemetry framing of §2: header, CUC, 8 bytes, PEC."""
    coarse, fine = cuc(time_us)
    user = struct.pack(">HHBBBB", tc_apid, tc_seq, code, result, reason, reserved)
    data = bytes([0x2F]) + struct.pack(">I", coarse) + fine.to_bytes(3, "big") + user
    first = (0 << 12) | (1 << 11) | ACK_APID
    body = struct.pack(">HHH", first, (3 << 14) | seq, len(data) + 2 - 1) + data
    return body + struct.pack(">H", crc16(body))


def acks():
    cases = []
    for name, tc_seq, code, reason, time_us, seq in [
        ("accepted_freeze", 0, 1, None, 12_345_678, 0),
        ("accepted_set_sigma", 16383, 5, None, 4_294_967_295_999_999, 1),
        ("rejected_bad_crc", 9, 0, "bad_crc", 1_000_000, 2),
        ("rejected_rate_limited", 10, 2, "rate_limited", 1_000_001, 3),
        ("rejected_no_checkpoint", 11, 3, "no_checkpoint", 0, 16383),
        ("rejected_execution_failed", 12, 4, "execution_failed", 5, 4),
    ]:
        code_r = 0 if reason is None else REASONS.index(reason) + 1
        wire = ack_packet(time_us, seq, TC_APID, tc_seq, code, int(reason is not None), code_r)
        cases.append({
            "name": name,
            "hex": wire.hex(),
            "decision": "accept",
            "seq_count": seq,
            "ack": {"time_us": time_us, "tc_apid": TC_APID, "tc_seq_count": tc_seq,
                    "command_code": code, "rejected": reason},
        })
    for name, fields, why in [
        ("result_2", (1, 0, 1, 2, 0), "result other than 0 or 1"),
        ("accepted_with_reason", (1, 0, 1, 0, 4), "reason must be 0 when accepted"),
        ("rejected_without_reason", (1, 0, 1, 1, 0), "reason must be nonzero when rejected"),
        ("reason_12", (1, 0, 1, 1, 12), "reason codes end at 11"),
        ("reserved_set", (1, 0, 1, 0, 0, 1), "reserved byte nonzero"),
        ("apid_high_bits", (0x8180, 0, 1, 0, 0), "TC APID above 11 bits"),
    ]:
        tc_apid, tc_seq, code, result, reason, *rest = fields
        if tc_apid == 1:
            tc_apid = TC_APID
        wire = ack_packet(1_000_000, 0, tc_apid, tc_seq, code, result, reason, *rest)
        cases.append({"name": name, "hex": wire.hex(), "decision": "reject",
                      "error": "invalid_field", "description": why})
    return cases


def encode_errors():
    # §2.2: the CUC coarse field ends at 2^32 - 1 s; one microsecond more cannot be encoded.
    largest = (2**32 - 1) * 10**6 + 999_999
    return [{"name": "ack_time_beyond_cuc", "time_us": largest + 1,
             "error": "time_out_of_range", "largest_time_us": largest}]


def main():
    out = {
        "spec": "protocols/icd-output.md section 5 (telecommands, acknowledgements)",
        "telecommands": telecommands(),
        "acks": acks(),
        "encode_errors": encode_errors(),
    }
    path = os.path.join(HERE, "tc.json")
    with open(path, "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")
    print(f"wrote {path}: {len(out['telecommands'])} telecommands, {len(out['acks'])} acks")


if __name__ == "__main__":
    main()
