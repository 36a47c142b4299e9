# Helpers of the .ci scripts (sourced).
#
# timed NAME CMD...: run CMD; append its wall time, with the load average before and after, as
# one JSON line to $MG_ENVS_CI_TIMES (default .ci-times.jsonl in the repository's root), which
# benchmarks/ci_times.py turns into the README's table of CI times.
timed() {
  local name="$1"
  shift
  local t0 l0 rc t1 l1
  t0=$(date +%s.%N)
  l0=$(cut -d ' ' -f 1-3 /proc/loadavg 2>/dev/null || echo "nan nan nan")
  rc=0
  "$@" || rc=$?
  t1=$(date +%s.%N)
  l1=$(cut -d ' ' -f 1-3 /proc/loadavg 2>/dev/null || echo "nan nan nan")
  python3 - "$name" "$t0" "$t1" "$l0" "$l1" "$rc" >>"${MG_ENVS_CI_TIMES:-.ci-times.jsonl}" <<'PY'
import json, sys, datetime, os
name, t0, t1, l0, l1, rc = sys.argv[1:]
print(json.dumps({"part": name, "wall_s": round(float(t1) - float(t0), 1), "exit_status": int(rc),
                  "load_before": [float(x) for x in l0.split()], "load_after": [float(x) for x in l1.split()],
                  "finished": datetime.datetime.now().isoformat(timespec="seconds"), "n_cpus": os.cpu_count()}))
PY
  return "$rc"
}

# install VENV CONSTRAINTS ARGS...: pip install ARGS into VENV, every version pinned by CONSTRAINTS
# (written by .ci/refresh-constraints), so that pip resolves nothing and downloads only what is missing.
install() {
  local venv="$1" constraints="$2"
  shift 2
  [[ -x "$venv/bin/python" ]] || python3 -m venv "$venv"
  "$venv/bin/python" -m pip install --quiet --constraint "$constraints" --upgrade pip
  "$venv/bin/python" -m pip install --quiet --constraint "$constraints" "$@"
}
