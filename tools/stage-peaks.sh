#!/usr/bin/env bash
# Peak resident memory per stage of a pacl command (docs/models.md, "Memory at the paper's
# low-dim Square scale"). Usage: tools/stage-peaks.sh PACL_BINARY OUT_FILE run EXP --jobs 1 [...]
# pacl's log is read line by line; at each "started" line the process's peak (VmHWM) is reset
# through /proc/PID/clear_refs ("5", needs the process to be ours), and at each "finished" line
# VmHWM is read: with --jobs 1 that stage's own peak. OUT_FILE gets the peaks, OUT_FILE.log the
# log with times. Linux only.
set -u
bin="$1"; shift
out="$1"; shift
exec 3< <(exec "$bin" "$@" 2>&1)
pid=$!
echo "pid $pid" > "$out"
while IFS= read -r line <&3; do
  now=$(date +%T)
  echo "$now $line" >> "$out.log"
  case "$line" in
    *" started"*) echo 5 > "/proc/$pid/clear_refs" 2>/dev/null; echo "$now reset $line" >> "$out" ;;
    *" finished in "*)
      # The last stage can finish just before the process exits; its peak is then gone.
      hwm=$(grep VmHWM "/proc/$pid/status" 2>/dev/null || echo "VmHWM: unknown (the process had exited)")
      echo "$now $hwm | $line" >> "$out" ;;
  esac
done
wait "$pid"; rc=$?
echo "rc=$rc" >> "$out"
exit "$rc"
