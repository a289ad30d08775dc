#!/usr/bin/env bash
# Round trip controller -> rig -> controller per bus kind, with `rths ping` against `rig-sim run`
# (two OS processes). Prints one markdown row per run.
#   tools/bench_rtt.sh [COUNT] [REPEAT]        (default 5000 frames at 1 kHz, 3 runs per bus)
# The host bus (the embedded default without vcan0) and the loopback hub alternate, run by run, so that
# both see the same machine load; the load average is printed with every row.
# RTHS_BENCH_PREFIX runs every process under a prefix, e.g. RTHS_BENCH_PREFIX="chrt -f 20".
# udp_multicast runs only inside a private network namespace that this script creates (root needed);
# vcan0 only if the kernel has it.
set -euo pipefail
count="${1:-5000}"; repeat="${2:-3}"
py="${PYTHON:-python3}"
export RTHS_HUB_PORT="${RTHS_HUB_PORT:-54777}"
prefix="${RTHS_BENCH_PREFIX:-}"
hostbus_dir="$(mktemp -d /tmp/rths-bench-XXXXXX)/bus"
row() {  # $1 = bus label, rest = bus args
  local label="$1"; shift
  $prefix "$py" -m rig_sim run --quiet "$@" > /tmp/bench_rtt_rig.out 2>&1 &
  local rig=$!
  sleep 1.5
  $prefix "$py" -m controller ping --count "$count" --rate 1000 --json "$@" > /tmp/bench_rtt.json || true
  kill -TERM "$rig"; wait "$rig" || true
  "$py" - "$label" "$(cut -d' ' -f1-3 /proc/loadavg)" <<'PY'
import json, sys
r = json.load(open("/tmp/bench_rtt.json"))
t = r["rtt_us"]
print(f"| {sys.argv[1]} | {r['sent']} | {r['lost']} | {t['p50']:.0f} | {t['p90']:.0f} | {t['p99']:.0f} | {t['max']:.0f} | {sys.argv[2]} |")
PY
  sleep 2
}
"$py" "$(dirname "$0")/machine_speed.py" --repeat 1 | sed -n 1p   # which machine (issue 11, item 8)
echo "| bus | frames | lost | p50 µs | p90 µs | p99 µs | max µs | load average after |"
echo "|---|---|---|---|---|---|---|---|"
for i in $(seq "$repeat"); do
  row "host bus (hostbus)" --interface hostbus --channel "$hostbus_dir"
  row "loopback hub (python-can-remote)" --interface hub
done
if [ "$(id -u)" = 0 ] && command -v unshare >/dev/null; then
  for i in $(seq "$repeat"); do
    unshare -n bash -c "ip link set lo up; ip link set lo multicast on; ip route add 224.0.0.0/4 dev lo;
      $(declare -f row); py='$py'; count='$count'; prefix='$prefix'; row 'udp_multicast (private netns)' -i udp_multicast -c 239.74.163.2"
  done
fi
if ip link show vcan0 >/dev/null 2>&1; then
  for i in $(seq "$repeat"); do row "SocketCAN vcan0" -i socketcan -c vcan0; done
fi
