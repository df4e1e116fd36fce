# Sourced by scripts/pipeline.sh: how `--force` deletes a previous run
# without waiting for it. Deleting the paper profile's data and runs (about
# 94,000 files, 5.8 GB) took 117 s in session 9, before any stage started.
#
# trash_move PATH  renames PATH into <its folder>/.fusion-trash/ (a rename on
#                  the same filesystem: instant, and PATH is either whole or
#                  gone, never half-deleted), then deletes it in the
#                  background. Where it cannot be renamed (PATH is a mount
#                  point, or its folder is on another filesystem than
#                  PATH), PATH is deleted here, as before.
# trash_sweep DIR  deletes, in the background, whatever DIR/.fusion-trash
#                  still holds from a deletion that was interrupted.
#
# Nothing reads .fusion-trash: a half-deleted entry there (the machine
# stopped during a background deletion) is swept by the next run.
# The background deletions run niced, in their own session (setsid), so
# that the pipeline stopping (Ctrl-C) does not stop them, and are no jobs
# of the caller's shell; their process ids are in trash_pids.

trash_pids=()

trash_dir_of() { echo "$(dirname -- "$1")/.fusion-trash"; }

trash_delete_bg() {  # path
  # Started from a subshell, so that it is no job of the pipeline's shell
  # (whose `wait -n` waits for the fusion heads alone).
  trash_pids+=("$( (setsid nice -n 19 rm -rf -- "$1" </dev/null >/dev/null 2>&1 & echo $!) )")
}

trash_move() {  # path
  local path="$1" trash entry
  [ -e "$path" ] || [ -L "$path" ] || return 0
  trash=$(trash_dir_of "$path")
  if mkdir -p -- "$trash" 2>/dev/null \
    && [ "$(stat -c %d -- "$trash")" = "$(stat -c %d -- "$(dirname -- "$path")")" ] \
    && { [ -L "$path" ] || [ "$(stat -c %d -- "$path")" = "$(stat -c %d -- "$trash")" ]; }; then
    entry="$trash/$(basename -- "$path").$(date +%Y%m%dT%H%M%S).$$"
    if mv -T -- "$path" "$entry"; then
      echo "--force: moved $path to $entry; deleting it in the background"
      trash_delete_bg "$entry"
      return 0
    fi
  fi
  echo "--force: deleting $path (it cannot be renamed within its filesystem)"
  rm -rf -- "$path"
}

trash_sweep() {  # dir
  local trash="$1/.fusion-trash" entry
  [ -d "$trash" ] || return 0
  for entry in "$trash"/* "$trash"/.[!.]*; do
    [ -e "$entry" ] || [ -L "$entry" ] || continue
    echo "note: deleting $entry in the background (left by an interrupted --force)"
    trash_delete_bg "$entry"
  done
}

# Whether deletion `pid` still runs (a finished one may stay a zombie for a
# while when the init process is slow to reap it).
trash_running() {  # pid
  local state
  state=$(ps -o stat= -p "$1" 2>/dev/null) && [[ $state != Z* ]]
}

# Which background deletions are still running, for the pipeline's last line.
trash_still_running() {
  local pid running=()
  for pid in "${trash_pids[@]}"; do
    if trash_running "$pid"; then running+=("$pid"); fi
  done
  [ ${#running[@]} -eq 0 ] || echo "note: the previous run is still being deleted in the background (pids ${running[*]})"
}
