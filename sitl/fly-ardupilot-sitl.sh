#!/usr/bin/env bash
# Flies the 3×3 demo against a running ArduCopter SITL. Start SITL first, at the demo's home:
#   sim_vehicle.py -v ArduCopter --custom-location=39.366,22.928,85,0 -w
# SITL serves MAVLink on TCP 5760 (taken by MAVProxy) and 5762 (SERIAL1), which this script uses.
#   sitl/fly-ardupilot-sitl.sh [connection] [missions]
set -euo pipefail
cd "$(dirname "$0")/.."
connect="${1:-tcpout:127.0.0.1:5762}"
missions="${2:-1}"
cargo build --release --quiet
exec ./target/release/staygo-agent --mission examples/demo3x3.json --autopilot mavlink \
    --connect "$connect" --config sitl/sitl.toml --missions "$missions"
