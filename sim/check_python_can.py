#!/usr/bin/env python3
"""Check stu-sim's slcan adapter emulation against a real slcan client: python-can's `slcan`
interface (pip install python-can). Starts stu-sim --slcan pty, opens the pty with
can.Bus(interface="slcan", bitrate=500000, sleep_after_open=0), asks for the version and serial
number, receives frames and checks them against ICD-CAN (29-bit ids 0x1B70010.., counters in
order), then shuts the bus down (python-can sends C). Exit status 0 on success.

Usage: sim/check_python_can.py [PATH-TO-stu-sim]
"""
import subprocess
import sys
import time

import can

HEADER = 0x1B70010


def main() -> int:
    exe = sys.argv[1] if len(sys.argv) > 1 else "target/release/stu-sim"
    sim = subprocess.Popen(
        [exe, "--slcan", "pty", "--rate", "20", "--exposures", "100", "--seed", "2"],
        stdout=subprocess.PIPE, text=True)
    try:
        path = None
        for line in sim.stdout:
            if line.startswith("stu-sim: slcan pty "):
                path = line.split()[-1]
                break
        if path is None:
            print("FAIL: stu-sim printed no slcan pty line")
            return 1
        bus = can.Bus(interface="slcan", channel=path, bitrate=500000, sleep_after_open=0)
        try:
            hw, sw = bus.get_version(timeout=2)
            serial = bus.get_serial_number(timeout=2)
            print(f"version hw={hw} sw={sw} serial={serial}")
            if (hw, sw) != (10, 13) or serial != "STU1":
                print("FAIL: version/serial")
                return 1
            headers = []
            frames = 0
            deadline = time.monotonic() + 15
            while len(headers) < 10 and time.monotonic() < deadline:
                msg = bus.recv(timeout=1)
                if msg is None:
                    continue
                frames += 1
                if not msg.is_extended_id:
                    print(f"FAIL: standard id {msg}")
                    return 1
                if msg.arbitration_id == HEADER:
                    headers.append(int.from_bytes(msg.data[4:8], "big"))  # ICD-CAN HEADER bytes 4-7
            print(f"{frames} frames, exposure counters {headers}")
            if len(headers) < 10 or any(b != a + 1 for a, b in zip(headers, headers[1:])):
                print("FAIL: headers missing or out of order")
                return 1
        finally:
            bus.shutdown()
        print("OK: python-can slcan talks to stu-sim")
        return 0
    finally:
        sim.terminate()
        sim.wait(timeout=10)


if __name__ == "__main__":
    sys.exit(main())
