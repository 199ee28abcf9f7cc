#!/usr/bin/env python3
"""Write the Yamcs mission database (XTCE) of stu-hil from protocols/packets.json.

    python3 protocols/yamcs/generate_xtce.py            # writes protocols/yamcs/mdb/stu-hil.xml
    python3 protocols/yamcs/generate_xtce.py --check    # exit 1 if the committed file differs

Needs `yamcs-pymdb` (pinned in .ci/run). Every packet, field, unit, calibration, enumeration
and alarm comes from packets.json, which protocols/tests/packet_definition.rs checks against the
Rust encoders and decoders; nothing about the layout is written here by hand, so the XTCE and the
daemon cannot drift apart.

Structure of the generated database (space system /stu_hil):
- abstract container `ccsds_tm`: primary header and CUC secondary header of every TM packet;
  one container per TM packet, restricted on its APID, in a subsystem named after the packet
  (`/stu_hil/attitude/q_stu_w`, `/stu_hil/centroids/stars`, ...). Field positions are absolute
  bit positions from the start of the packet (Yamcs counts `containerStart` from the packet).
- abstract command `ccsds_tc`: the telecommand primary header (icd-output.md 5.1), with the
  sequence count and length left to the link's post-processor; one command per telecommand.
  Each command completes when the daemon's acknowledgement (APID 0x120) for its sequence count
  arrives: Completed when accepted, Failed with the reason when rejected.
"""

from __future__ import annotations

import argparse
import io
import json
import pathlib
import sys

from yamcs import pymdb as m

HERE = pathlib.Path(__file__).resolve().parent
DEFINITION = HERE.parent / "packets.json"
OUTPUT = HERE / "mdb" / "stu-hil.xml"

INT_ENCODINGS = {
    "u8": m.uint8_t,
    "u16": m.uint16_t,
    "u24": m.uint24_t,
    "u32": m.uint32_t,
    "u64": m.IntegerEncoding(bits=64, scheme=m.IntegerEncodingScheme.UNSIGNED),
}
INT_BITS = {"u8": 8, "u16": 16, "u24": 24, "u32": 32, "u64": 64}
LEVELS = {level.name: level for level in m.AlarmLevel}
# Seconds between attitude packets beyond which Yamcs marks their parameters expired (it
# waits 1.9 times this): an operator sees "link down" when the daemon stops sending. The
# housekeeping packet (once a second, whatever the input link does) expires the same way.
EXPECTED_RATE_S = 2.0
EXPECTED_RATE_PACKETS = ("attitude", "attitude_v2", "housekeeping")


def choices(definition: dict, name: str) -> list[tuple[int, str]]:
    return [(code, label) for code, label in definition["enumerations"][name]]


def threshold_alarm(spec: dict | None) -> m.ThresholdAlarm | None:
    if not spec:
        return None
    return m.ThresholdAlarm(**spec)


def enum_alarm(spec: dict | None) -> m.EnumerationAlarm | None:
    if not spec:
        return None
    return m.EnumerationAlarm({label: LEVELS[level] for label, level in spec.items()})


def parameter(system: m.System, definition: dict, field: dict) -> m.Parameter:
    """The Yamcs parameter of one scalar field of packets.json."""
    name, ty = field["name"], field["type"]
    common = dict(
        system=system,
        name=name,
        short_description=field["description"],
        units=field.get("unit"),
    )
    if "enum" in field:
        encoding = m.uint1_t if ty == "bit" else INT_ENCODINGS[ty]
        return m.EnumeratedParameter(
            choices=choices(definition, field["enum"]),
            alarm=enum_alarm(field.get("alarm")),
            encoding=encoding,
            **common,
        )
    if ty == "f64":
        return m.FloatParameter(
            bits=64,
            encoding=m.float64_t,
            minimum=field.get("minimum"),
            maximum=field.get("maximum"),
            alarm=threshold_alarm(field.get("alarm")),
            **common,
        )
    if "calibration" in field:
        # A raw integer turned into an engineering float (e.g. CUC fine time -> seconds).
        return m.FloatParameter(
            bits=64,
            encoding=INT_ENCODINGS[ty],
            calibrator=m.Polynomial(field["calibration"]["polynomial"]),
            **common,
        )
    return m.IntegerParameter(
        signed=False,
        bits=INT_BITS[ty],
        encoding=INT_ENCODINGS[ty],
        minimum=field.get("minimum"),
        maximum=field.get("maximum"),
        alarm=threshold_alarm(field.get("alarm")),
        **common,
    )


def bitpos(field: dict, base_bytes: int) -> int:
    """Absolute bit position of a field (bit 0 = least significant bit of its byte)."""
    position = (base_bytes + field["offset"]) * 8
    if field["type"] == "bit":
        position += 7 - field["bit"]
    return position


def member(definition: dict, field: dict) -> m.Member:
    ty = field["type"]
    common = dict(
        name=field["name"],
        short_description=field["description"],
        units=field.get("unit"),
    )
    if ty == "f64":
        return m.FloatMember(bits=64, encoding=m.float64_t, **common)
    return m.IntegerMember(signed=False, bits=INT_BITS[ty], encoding=INT_ENCODINGS[ty], **common)


def build(definition: dict) -> m.System:
    system = m.System(
        "stu_hil",
        short_description="stu-hil star tracker daemon: corrected attitude, centroids, telecommands",
    )
    header_len = definition["primary_header_len"]
    tm_header = header_len + definition["tm_secondary_header"]["len"]

    # Primary header of every TM packet (icd-output.md 2.1).
    version = m.IntegerParameter(system=system, name="ccsds_version", signed=False, bits=3,
                                 encoding=m.uint3_t, short_description="packet version number")
    ptype = m.IntegerParameter(system=system, name="ccsds_type", signed=False, bits=1,
                               encoding=m.uint1_t, short_description="0 telemetry, 1 telecommand")
    sec_flag = m.IntegerParameter(system=system, name="ccsds_secondary_header", signed=False,
                                  bits=1, encoding=m.uint1_t,
                                  short_description="secondary header flag")
    apid = m.IntegerParameter(system=system, name="ccsds_apid", signed=False, bits=11,
                              encoding=m.uint11_t, short_description="APID")
    seq_flags = m.IntegerParameter(system=system, name="ccsds_sequence_flags", signed=False,
                                   bits=2, encoding=m.uint2_t,
                                   short_description="sequence flags (3: unsegmented)")
    seq_count = m.IntegerParameter(system=system, name="ccsds_sequence_count", signed=False,
                                   bits=14, encoding=m.uint14_t,
                                   short_description="per-APID packet sequence count")
    length = m.IntegerParameter(system=system, name="ccsds_packet_length", signed=False,
                                bits=16, encoding=m.uint16_t, units="octets",
                                short_description="octets in the packet data field minus one")
    entries = [m.ParameterEntry(p) for p in
               (version, ptype, sec_flag, apid, seq_flags, seq_count, length)]
    for field in definition["tm_secondary_header"]["fields"]:
        p = parameter(system, definition, field)
        entries.append(m.ParameterEntry(p, bitpos=field["offset"] * 8))
    tm = m.Container(
        system=system,
        name="ccsds_tm",
        abstract=True,
        short_description="CCSDS Space Packet with CUC time (icd-output.md 2)",
        entries=entries,
    )

    ack_params: dict[str, m.Parameter] = {}
    for packet in definition["telemetry"]:
        sub = m.Subsystem(system, packet["name"], short_description=packet["description"])
        entries = []
        scalars: dict[str, m.Parameter] = {}
        for field in packet["fields"]:
            if field["type"] == "array":
                count = scalars[field["count_field"]]
                element = m.AggregateDataType(
                    members=[member(definition, f) for f in field["fields"]])
                p = m.ArrayParameter(
                    system=sub,
                    name=field["name"],
                    data_type=element,
                    length=m.ParameterValue(count),
                    short_description=field["description"],
                )
            else:
                p = parameter(sub, definition, field)
                scalars[field["name"]] = p
            entries.append(m.ParameterEntry(p, bitpos=bitpos(field, tm_header)))
        m.Container(
            system=sub,
            name=packet["name"],
            base=tm,
            condition=m.all_of(
                m.eq(apid, packet["apid"]),
                m.eq(ptype, 0),
            ),
            short_description=f"{packet['description']} ({packet['icd']}, APID "
                              f"{packet['apid']:#05x}, {packet['direction']})",
            entries=entries,
            rate=EXPECTED_RATE_S if packet["name"] in EXPECTED_RATE_PACKETS else None,
        )
        if packet["name"] == "tc_ack":
            ack_params = scalars

    # Telecommands (icd-output.md 5).
    tc = m.Command(
        system=system,
        name="ccsds_tc",
        abstract=True,
        short_description="telecommand to the daemon (icd-output.md 5.1)",
        entries=[
            m.FixedValueEntry("00", name="ccsds_version", bits=3),
            m.FixedValueEntry("01", name="ccsds_type", bits=1),
            # Set: the command code is the secondary header (icd-output.md 5.1), and Yamcs'
            # PusCommandPostprocessor appends the PEC only to packets with a secondary header.
            m.FixedValueEntry("01", name="ccsds_secondary_header", bits=1),
            m.FixedValueEntry(definition["telecommand_apid"].to_bytes(2, "big"),
                              name="ccsds_apid", bits=11),
            m.FixedValueEntry("03", name="ccsds_sequence_flags", bits=2),
            m.FixedValueEntry("0000", name="ccsds_sequence_count", bits=14,
                              short_description="set by the link's post-processor"),
            m.FixedValueEntry("0000", name="ccsds_packet_length", bits=16,
                              short_description="set by the link's post-processor"),
        ],
    )
    verifier_js = """
if (rcvdApid.value == {apid} && rcvdSeq.value == sentSeq.value) {{
    if (result.rawValue == 0) {{
        return true;
    }}
    return "rejected by the daemon: " + reason.value;
}}
""".strip()
    # The sequence count comes from the post-processor through the command history; an ack of
    # another command may arrive first, so the algorithm waits until every input is present.
    mandatory = m.AncillaryData()
    for name in ("sentSeq", "rcvdApid", "rcvdSeq", "result", "reason"):
        mandatory.append("Yamcs:AlgorithmMandatoryInput", name)
    for command in definition["telecommands"]:
        arguments, entries = [], [m.FixedValueEntry(
            command["code"].to_bytes(1, "big"), name="command_code", bits=8,
            short_description="the telecommand secondary header")]
        for a in command["arguments"]:
            ty = a["type"]
            if ty == "string":
                arg = m.StringArgument(
                    name=a["name"],
                    min_length=a["size"],
                    max_length=a["size"],
                    short_description=a["description"],
                    encoding=m.StringEncoding(bits=8 * a["size"], termination=None),
                )
            elif "enum" in a:
                arg = m.EnumeratedArgument(
                    name=a["name"],
                    choices=choices(definition, a["enum"]),
                    short_description=a["description"],
                    encoding=INT_ENCODINGS[ty],
                )
            else:
                arg = m.FloatArgument(
                    name=a["name"],
                    bits=64,
                    minimum=a.get("minimum"),
                    maximum=a.get("maximum"),
                    default=0.0,
                    units=a.get("unit"),
                    short_description=a["description"],
                    encoding=m.float64_t,
                )
            arguments.append(arg)
            entries.append(m.ArgumentEntry(arg))
        c = m.Command(
            system=system,
            name=command["name"],
            base=tc,
            short_description=command["description"],
            arguments=arguments,
            entries=entries,
            level=m.CommandLevel.CRITICAL if command["name"] == "RESET_MODEL"
            else m.CommandLevel.NORMAL,
        )
        c.complete_verifiers.append(m.CompleteVerifier(
            name="daemon_ack",
            timeout=10,
            check=m.AlgorithmCheck(m.UnnamedJavaScriptAlgorithm(
                verifier_js.format(apid=definition["telecommand_apid"]),
                extra=mandatory,
                inputs=[
                    m.InputParameter("/yamcs/cmdHist/ccsds-seqcount", name="sentSeq",
                                     required=True),
                    m.InputParameter(ack_params["tc_apid"], name="rcvdApid", required=True),
                    m.InputParameter(ack_params["tc_seq_count"], name="rcvdSeq", required=True),
                    m.InputParameter(ack_params["tc_result"], name="result", required=True),
                    m.InputParameter(ack_params["tc_reason"], name="reason", required=True),
                ],
            )),
            on_success=m.TerminationAction.SUCCESS,
            on_fail=m.TerminationAction.FAIL,
            on_timeout=m.TerminationAction.FAIL,
        ))
    return system


def render() -> str:
    definition = json.loads(DEFINITION.read_text())
    out = io.StringIO()
    build(definition).dump(
        out,
        top_comment="Generated by protocols/yamcs/generate_xtce.py from protocols/packets.json. "
                    "Do not edit.",
    )
    return out.getvalue()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--check", action="store_true",
                        help="compare with the committed file instead of writing it")
    args = parser.parse_args()
    xml = render()
    if args.check:
        if not OUTPUT.exists() or OUTPUT.read_text() != xml:
            print(f"{OUTPUT} is stale: run {pathlib.Path(__file__).name}", file=sys.stderr)
            return 1
        print(f"{OUTPUT} is up to date")
        return 0
    OUTPUT.parent.mkdir(parents=True, exist_ok=True)
    OUTPUT.write_text(xml)
    print(f"wrote {OUTPUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
