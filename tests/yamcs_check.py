#!/usr/bin/env python3
"""Talks to a running Yamcs (the instance of protocols/yamcs/) through yamcs-client for
tests/yamcs.rs, which starts Yamcs, stu-sim and the daemon and judges what this prints.

    yamcs_check.py URL wait                 exit 0 once instance `stu` has its realtime processor
    yamcs_check.py URL session OUT.json     record decoded packets, send FREEZE / UNFREEZE / a
                                            RESET_MODEL without its confirmation, record outcomes
    yamcs_check.py URL links OUT.json       the TM link's counters and the instance's events

Values are what Yamcs decoded with the generated XTCE: nothing here parses a packet.
"""

import json
import sys
import threading
import time

from yamcs.client import YamcsClient

INSTANCE, PROCESSOR = "stu", "realtime"
ATTITUDE = ["exposure_counter", "solution_valid", "learning_frozen", "learning_mode",
            "stars_used", "q_stu_w", "q_stu_x", "q_stu_y", "q_stu_z", "q_body_w", "q_body_x",
            "q_body_y", "q_body_z", "residual_rms", "samples_learned"]
CENTROIDS = ["exposure_counter", "star_count", "stars"]
ACK = ["tc_apid", "tc_seq_count", "tc_command_code", "tc_result", "tc_reason"]
HOUSEKEEPING = ["reference_check", "reference_learning", "learning_mode", "rigid_x", "rigid_y",
                "rigid_roll", "references_received", "references_rejected", "lattice_age",
                "lattice_installs", "jobs_cancelled"]
HEADER = ["ccsds_apid", "tracker_time_coarse", "tracker_time_fine"]


def client(url):
    return YamcsClient(url)


def wait(url):
    deadline = time.time() + 60
    while time.time() < deadline:
        try:
            c = client(url)
            c.get_processor(INSTANCE, PROCESSOR).get_parameter_value("/stu_hil/ccsds_apid")
            links = {link.name: link.status for link in c.list_links(INSTANCE)}
            if links.get("tm") == "OK" and links.get("tc") == "OK":
                return 0
        except Exception:  # not up yet
            pass
        time.sleep(0.2)
    print("Yamcs did not come up within 60 s", file=sys.stderr)
    return 1


class Recorder:
    """Collects every attitude, centroids, acknowledgement and housekeeping packet Yamcs decodes
    (one delivery per packet), each with its CUC time (the header parameters of /stu_hil)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.attitude, self.attitude_v2, self.centroids, self.acks = [], [], [], []
        self.housekeeping = []

    def on_data(self, data):
        header, packets = {}, {}
        for pv in data.parameters:
            rest = pv.name.removeprefix("/stu_hil/")
            packet, _, field = rest.partition("/")
            if field:
                packets.setdefault(packet, {})[field] = pv.eng_value
            else:
                header[packet] = pv.eng_value
        with self.lock:
            for packet, fields in packets.items():
                fields.update(header)
                fields["received"] = time.time()
                {"attitude": self.attitude, "attitude_v2": self.attitude_v2,
                 "centroids": self.centroids, "tc_ack": self.acks,
                 "housekeeping": self.housekeeping}.get(packet, []).append(fields)

    def packets(self):
        """The attitude packets: version 2 (APID 0x102) where the daemon sends them, else v1."""
        return self.attitude_v2 or self.attitude

    def count(self):
        with self.lock:
            return len(self.packets())

    def ack(self, seq):
        with self.lock:
            return next((a for a in self.acks if a.get("tc_seq_count") == seq), None)

    def after(self, ack):
        """Attitude packets of exposures after the acknowledgement's time."""
        t = (ack["tracker_time_coarse"], ack["tracker_time_fine"])
        with self.lock:
            return sum(1 for a in self.packets()
                       if (a["tracker_time_coarse"], a["tracker_time_fine"]) > t)

    def wait(self, condition, timeout=30):
        deadline = time.time() + timeout
        while not condition() and time.time() < deadline:
            time.sleep(0.01)
        return condition()


def command(conn, rec, name, args=None):
    cmd = conn.issue("/stu_hil/" + name, args=args or {})
    try:
        cmd.await_complete(timeout=15)
    except Exception as e:  # a timeout shows as not complete below
        print(f"{name}: {e}", file=sys.stderr)
    seq = cmd.attributes.get("ccsds-seqcount") if cmd.attributes else None
    rec.wait(lambda: rec.ack(seq) is not None, timeout=10)
    return {
        "name": name,
        "complete": cmd.is_complete(),
        "success": cmd.is_success(),
        "error": cmd.error,
        "seq_count": seq,
        "ack": rec.ack(seq),
    }


def session(url, out):
    c = client(url)
    processor = c.get_processor(INSTANCE, PROCESSOR)
    rec = Recorder()
    names = [f"/stu_hil/{n}" for n in HEADER] + \
        [f"/stu_hil/attitude/{n}" for n in ATTITUDE] + \
        [f"/stu_hil/attitude_v2/{n}" for n in ATTITUDE] + \
        [f"/stu_hil/centroids/{n}" for n in CENTROIDS] + \
        [f"/stu_hil/tc_ack/{n}" for n in ACK] + \
        [f"/stu_hil/housekeeping/{n}" for n in HOUSEKEEPING]
    sub = processor.create_parameter_subscription(names, on_data=rec.on_data,
                                                  send_from_cache=False)
    conn = processor.create_command_connection()
    ok = rec.wait(lambda: rec.count() >= 100, timeout=40)
    commands = []
    for name, args, packets_after in [("FREEZE", None, 15), ("UNFREEZE", None, 15),
                                      ("RESET_MODEL", {"confirm": "reset"}, 3)]:
        cmd = command(conn, rec, name, args)
        commands.append(cmd)
        ok = ok and cmd["ack"] is not None and \
            rec.wait(lambda: rec.after(cmd["ack"]) >= packets_after)
    sub.cancel()
    conn.cancel()
    with rec.lock:
        result = {"enough_packets": ok, "attitude": rec.attitude,
                  "attitude_v2": rec.attitude_v2, "centroids": rec.centroids,
                  "acks": rec.acks, "housekeeping": rec.housekeeping, "commands": commands}
    with open(out, "w") as f:
        json.dump(result, f)
    return 0


def links(url, out):
    c = client(url)
    tm = next(link for link in c.list_links(INSTANCE) if link.name == "tm")
    events = [{"type": e.event_type, "severity": e.severity, "message": e.message}
              for e in c.get_archive(INSTANCE).list_events()]
    with open(out, "w") as f:
        json.dump({"in_count": tm.in_count, "extra": tm.extra, "events": events}, f)
    return 0


def main():
    url, action = sys.argv[1], sys.argv[2]
    if action == "wait":
        return wait(url)
    if action == "session":
        return session(url, sys.argv[3])
    if action == "links":
        return links(url, sys.argv[3])
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())
