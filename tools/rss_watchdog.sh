#!/usr/bin/env bash
# Runs a command under a memory watchdog: polls the resident memory of the command and all its
# descendants twice a second, and kills the whole group once it passes the limit, so that a
# driver's shader compiler that runs away (on a CPU Vulkan driver a JIT can take gigabytes on one
# shader) fails the run instead of waking the kernel's OOM killer, which may pick another process.
#
#   tools/rss_watchdog.sh LIMIT_MB command args...
#
# Exits with the command's status, or 137 after a kill; prints the peak resident memory of the
# group on stderr when ODGPU_WATCHDOG_REPORT=1.
set -u
limit_mb="$1"
shift
setsid "$@" &
pid=$!
peak=0
page_kb=$(($(getconf PAGESIZE) / 1024))
group_rss_kb() {
    # The session the command leads: every process it started, however deep.
    local total=0 stat f
    for path in /proc/[0-9]*/stat; do
        { stat=$(<"$path"); } 2>/dev/null || continue
        # After the command name (which may hold spaces): field 3 (state) onwards; field 6 is
        # the session id, field 24 the resident pages.
        read -r -a f <<<"${stat##*) }"
        if [ "${f[3]:-}" = "$pid" ]; then
            total=$((total + f[21] * page_kb))
        fi
    done
    echo "$total"
}
while kill -0 "$pid" 2>/dev/null; do
    kb=$(group_rss_kb)
    [ "$kb" -gt "$peak" ] && peak=$kb
    if [ "$kb" -gt $((limit_mb * 1024)) ]; then
        echo "rss_watchdog: '$*' passed ${limit_mb} MB resident ($((kb / 1024)) MB); killed" >&2
        kill -KILL -- -"$pid" 2>/dev/null
        wait "$pid" 2>/dev/null
        exit 137
    fi
    sleep 0.5
done
wait "$pid"
rc=$?
if [ "${ODGPU_WATCHDOG_REPORT:-0}" = 1 ]; then
    echo "rss_watchdog: peak ${peak} kB resident" >&2
fi
exit "$rc"
