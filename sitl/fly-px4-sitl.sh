#!/usr/bin/env bash
# Flies the 3×3 demo against a running PX4 SITL. Start PX4 first, at the demo's home:
#   PX4_HOME_LAT=39.366 PX4_HOME_LON=22.928 PX4_HOME_ALT=85 make px4_sitl gz_x500
# PX4 SITL streams its onboard MAVLink instance to UDP 14540, where the agent listens.
#   sitl/fly-px4-sitl.sh [connection] [missions]
set -euo pipefail
cd "$(dirname "$0")/.."
connect="${1:-udpin:127.0.0.1:14540}"
missions="${2:-1}"
cargo build --release --quiet
exec ./target/release/staygo-agent --mission examples/demo3x3.json --autopilot mavlink \
    --connect "$connect" --config sitl/sitl.toml --missions "$missions"
