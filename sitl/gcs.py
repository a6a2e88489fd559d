#!/usr/bin/env python3
"""A ground station for the SITL tests, written with pymavlink (not our MAVLink code): it checks the
agent against another implementation. It presses "start" (MAV_CMD_MISSION_START to the companion,
component 191) until the start is accepted, then prints, as JSON lines on stdout, every STATUSTEXT
the companion sends, until one says the mission is done or aborted, or the time is up.

    gcs.py --connect udpin:127.0.0.1:14660 [--key HEX] [--setup-signing] [--timeout 300]
    gcs.py --connect udpin:127.0.0.1:14660 --upload mission.waypoints

With --upload it only uploads the mission in a QGC WPL 110 file with pymavlink's mission protocol
(MISSION_COUNT, answering each MISSION_REQUEST_INT or MISSION_REQUEST, until MISSION_ACK), as QGC
does when the operator presses Upload, and exits. Row 0 (home) goes to ArduPilot as its item 0 and
is left out for PX4, as the ground stations do.

With --key, everything it sends is signed and only signed messages are read. With --setup-signing
it first gives the autopilot the key (SETUP_SIGNING, as MAVProxy's `signing setup` does).
"""

import argparse
import json
import sys
import time

from pymavlink import mavutil


def say(**fields):
    print(json.dumps(fields), flush=True)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--key")
    p.add_argument("--setup-signing", action="store_true")
    p.add_argument("--system", type=int, default=1, help="the vehicle's system id")
    p.add_argument("--timeout", type=float, default=300.0)
    p.add_argument("--upload", help="a .waypoints file to upload, then exit")
    p.add_argument("--source-port", type=int,
                   help="with udpout: send from this port (PX4 answers only the first port it heard from)")
    args = p.parse_args()

    gcs = mavutil.mavlink_connection(args.connect, source_system=255, source_component=190)
    if args.source_port:
        gcs.port.bind(("127.0.0.1", args.source_port))
    deadline = time.time() + args.timeout
    heartbeat_due = 0.0

    def heartbeat():
        nonlocal heartbeat_due
        if time.time() >= heartbeat_due:
            gcs.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            heartbeat_due = time.time() + 1.0

    # Until the autopilot is heard (a udpin link cannot send before).
    while True:
        hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
        if hb is not None and hb.get_srcComponent() == 1:
            break
        heartbeat()
        if time.time() > deadline:
            say(error="no heartbeat")
            return 1
    say(event="heard the vehicle")

    if args.key:
        key = bytes.fromhex(args.key)
        if args.setup_signing:
            gcs.mav.setup_signing_send(args.system, 1, key, int((time.time() - 1420070400) * 1e5))
            say(event="setup signing sent")
        gcs.setup_signing(key, sign_outgoing=True, allow_unsigned_callback=lambda *a: False)
        say(event="signing")

    if args.upload:
        return upload(gcs, args, hb.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4, deadline, heartbeat)

    # Press start only once the companion is heard through the autopilot: ArduPilot handles a
    # command for a component it knows no route to itself (MISSION_START would switch it to AUTO).
    companion = False
    accepted = False
    chunks = {}
    press_due = 0.0
    while time.time() < deadline:
        heartbeat()
        if companion and not accepted and time.time() >= press_due:
            gcs.mav.command_long_send(args.system, 191, mavutil.mavlink.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0)
            press_due = time.time() + 1.0
        msg = gcs.recv_match(blocking=True, timeout=0.2)
        if msg is None:
            continue
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 191 and not companion:
            companion = True
            say(event="heard the companion")
        elif kind == "COMMAND_ACK" and msg.command == mavutil.mavlink.MAV_CMD_MISSION_START:
            source = msg.get_srcComponent()
            say(event="mission start ack", result=int(msg.result), component=source,
                signed=bool(getattr(msg, "_signed", False)))
            accepted = accepted or (source == 191 and msg.result == mavutil.mavlink.MAV_RESULT_ACCEPTED)
        elif kind == "STATUSTEXT" and msg.get_srcComponent() == 191:
            text = msg.text
            # MAVLink 2 chunks (a nonzero id): the text is whole at the first chunk under 50 bytes.
            ident = getattr(msg, "id", 0)
            if ident:
                parts = chunks.setdefault(ident, {})
                parts[msg.chunk_seq] = text
                if len(text.encode()) >= 50:
                    continue
                text = "".join(parts[k] for k in sorted(parts))
                del chunks[ident]
            say(event="text", text=text, severity=int(msg.severity), signed=bool(getattr(msg, "_signed", False)))
            if " done:" in text or " aborted" in text:
                return 0
    say(error="timed out")
    return 1


def upload(gcs, args, px4, deadline, heartbeat):
    """Uploads the mission in args.upload; 0 once the vehicle accepts it."""
    from pymavlink import mavwp

    loader = mavwp.MAVWPLoader()
    loader.load(args.upload)
    items = [loader.wp(i) for i in range(loader.count())]
    if px4:
        items = items[1:]
    mission = mavutil.mavlink.MAV_MISSION_TYPE_MISSION
    count_due = 0.0
    started = False
    while time.time() < deadline:
        heartbeat()
        if not started and time.time() >= count_due:
            gcs.mav.mission_count_send(args.system, 1, len(items), mission)
            count_due = time.time() + 1.5
        msg = gcs.recv_match(type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], blocking=True, timeout=0.2)
        if msg is None or msg.get_srcSystem() != args.system:
            continue
        if msg.get_type() == "MISSION_ACK":
            if getattr(msg, "mission_type", mission) != mission:
                continue
            say(event="upload ack", result=int(msg.type), items=len(items))
            if msg.type == mavutil.mavlink.MAV_MISSION_ACCEPTED:
                return 0
            # ArduPilot says NO_SPACE while it is still starting (its mission store not yet
            # there), and DENIED while another upload runs: as QGC, try again.
            time.sleep(2.0)
            started = False
            count_due = 0.0
            continue
        started = True
        w = items[msg.seq]
        gcs.mav.mission_item_int_send(
            args.system, 1, msg.seq, w.frame, w.command, 0, w.autocontinue,
            w.param1, w.param2, w.param3, w.param4, int(round(w.x * 1e7)), int(round(w.y * 1e7)), w.z, mission)
    say(error="upload timed out")
    return 1


if __name__ == "__main__":
    sys.exit(main())
