# Sourced by the bench scripts: children tracked by pid and ended, with their own children,
# when the script exits (normally, on error, or on Ctrl-C).
PIDS=()
kill_tree() {
  local p=$1 c
  for c in $(pgrep -P "$p" 2>/dev/null || true); do kill_tree "$c"; done
  kill -TERM "$p" 2>/dev/null || true
}
forget() { local p=$1 q keep=(); for q in "${PIDS[@]}"; do [[ $q == "$p" ]] || keep+=("$q"); done; PIDS=("${keep[@]}"); }
cleanup() { local p; for p in "${PIDS[@]}"; do kill_tree "$p"; done; }
trap cleanup EXIT
trap 'exit 130' INT TERM
