#!/bin/sh
# Guest side of tools/hil-vcan: runs as root inside the virtme VM (Debian's kernel, the host's files).
#   sh tools/hil/inside.sh REPO SHARED RUN_ID SCENARIO [ARGS...]
# Brings up loopback (zenoh) and the real SocketCAN buses vcan0 and vcan1, logs what it did to
# SHARED/setup.log, then runs SCENARIO with the project's .venv python. The scenario writes the verdict
# (tools/hil/verdict.py) into SHARED; its first step checks the buses this script set up.
REPO=$1 SHARED=$2 RUN_ID=$3 SCENARIO=$4
shift 4
export HIL_SHARED="$SHARED" HIL_RUN_ID="$RUN_ID" HIL_CHANNELS="vcan0 vcan1" PYTHONUNBUFFERED=1
cd "$REPO" || exit 1
{
    echo "kernel $(uname -r), $(nproc) cpus"
    ip link set lo up && echo "lo up"
    modprobe vcan echo=1 && echo "modprobe vcan echo=1: ok"  # echo=1: see tools/hil/wire.py
    for ch in $HIL_CHANNELS; do
        ip link add dev "$ch" type vcan && ip link set up "$ch" && echo "$ch up"
    done
    ip -br link
} >"$SHARED/setup.log" 2>&1
# fmpy and tempfile unpack into $TMPDIR; fall back to the shared folder if the guest's /tmp is read-only
if ! touch /tmp/.hil-probe 2>/dev/null; then
    mkdir -p "$SHARED/tmp" && export TMPDIR="$SHARED/tmp"
    echo "guest /tmp read-only: TMPDIR=$TMPDIR" >>"$SHARED/setup.log"
fi
cat "$SHARED/setup.log"
echo "hil: guest ready at $(cut -d' ' -f1 /proc/uptime) s uptime"
"$REPO/.venv/bin/python" "$SCENARIO" "$@"
echo "hil: scenario exited with $?"
