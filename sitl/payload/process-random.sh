#!/bin/sh
# A stand-in detector for SITL flights: takes a moment, then reports an event with probability
# $STAYGO_EVENT_PROB (default 0.3), decided from the point and mission so reruns are repeatable.
sleep "${STAYGO_PROCESS_S:-2}"
p="${STAYGO_EVENT_PROB:-0.3}"
h=$(printf '%s-%s' "$STAYGO_POINT" "$STAYGO_MISSION" | cksum | cut -d' ' -f1)
if awk -v h="$h" -v p="$p" 'BEGIN { exit !((h % 1000) / 1000 < p) }'; then
  echo '{"event": true}'
else
  echo '{"event": false}'
fi
