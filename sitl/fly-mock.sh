#!/usr/bin/env bash
# Flies the 3×3 demo against the mock autopilot, 10× faster than real time, in one terminal.
#   sitl/fly-mock.sh [px4|ardupilot] [missions]
set -euo pipefail
cd "$(dirname "$0")/.."
flavour="${1:-ardupilot}"
missions="${2:-2}"
cargo build --release --quiet
port=14560
./target/release/staygo-mock-autopilot --flavour "$flavour" --listen "udpin:127.0.0.1:$port" --speedup 10 \
    --track "mock-track-$flavour.jsonl" &
mock=$!
trap 'kill $mock 2>/dev/null || true' EXIT
STAYGO_PROCESS_S=0.3 ./target/release/staygo-agent --mission examples/demo3x3.json --autopilot mavlink \
    --connect "udpout:127.0.0.1:$port" --config sitl/sitl.toml --missions "$missions"
echo "track of the flight: mock-track-$flavour.jsonl"
