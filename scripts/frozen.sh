#!/usr/bin/env bash
# Run a command in a frozen snapshot of a commit ($FROZEN_COMMIT, default HEAD): a git worktree
# under .cache/snapshots/<commit>
# with this checkout's .venv, so that edits to conf/ or src/ made while a long sweep runs
# never reach its jobs (each job reads both when it starts). The same commit reuses its
# snapshot, and with it the snapshot's stage cache: a rerun resumes (name the commit the run
# started on to resume it after new commits). Uncommitted changes are not in the snapshot: we
# say so and go on with the commit.
#   scripts/frozen.sh .venv/bin/python run.py -m +sweep=table1_small
#   FROZEN_COMMIT=6b117bc scripts/frozen.sh ...   # resume a run started at 6b117bc
# FROZEN_REUSE=<commit> starts the snapshot's stage cache with the entries of an earlier
# commit's snapshot (hard links; entries the snapshot has are kept). A cache key is the stage's
# config, inputs and package version, not its code: reuse entries only across commits whose
# stage code computes the same outputs (we list the src/ files that differ between the two).
#   FROZEN_REUSE=6b117bc scripts/frozen.sh ...    # a new commit's run, 6b117bc's sources
set -euo pipefail
root=$(git rev-parse --show-toplevel)
commit=$(git -C "$root" rev-parse --short=12 --verify "${FROZEN_COMMIT:-HEAD}^{commit}") || {
  echo "error: FROZEN_COMMIT=${FROZEN_COMMIT:-} is not a commit of this repository" >&2
  exit 2
}
snapshot="$root/.cache/snapshots/$commit"
if [ -z "${FROZEN_COMMIT:-}" ] && [ -n "$(git -C "$root" status --porcelain --untracked-files=no)" ]; then
  echo "warning: uncommitted changes are not in the snapshot; it runs commit $commit" >&2
fi
if [ ! -e "$snapshot/.git" ]; then
  git -C "$root" worktree prune
  git -C "$root" worktree add --quiet --detach "$snapshot" "$commit"
fi
ln -sfn "$root/.venv" "$snapshot/.venv"
if [ -n "${FROZEN_REUSE:-}" ]; then
  reuse=$(git -C "$root" rev-parse --short=12 --verify "${FROZEN_REUSE}^{commit}") || {
    echo "error: FROZEN_REUSE=$FROZEN_REUSE is not a commit of this repository" >&2
    exit 2
  }
  from="$root/.cache/snapshots/$reuse/.cache/stages"
  [ -d "$from" ] || { echo "error: FROZEN_REUSE=$FROZEN_REUSE: no stage cache at $from" >&2; exit 2; }
  mkdir -p "$snapshot/.cache/stages"
  linked=0
  for entry in "$from"/*/; do
    name=$(basename "$entry")
    # Published entries only (a writer's .tmp-* directory is not one), each with its manifest.
    [ -f "$entry/MANIFEST.json" ] && [ ! -e "$snapshot/.cache/stages/$name" ] || continue
    cp -al "$entry" "$snapshot/.cache/stages/$name" && linked=$((linked + 1))
  done
  changed=$(git -C "$root" diff --name-only "$reuse" "$commit" -- src | tr '\n' ' ')
  echo "stage cache: $linked entries of $reuse's snapshot reused; src/ files that differ: ${changed:-none}" >&2
fi
echo "frozen snapshot of $commit: $snapshot" >&2
cd "$snapshot"
# The snapshot's own package first (the venv's editable install points at the checkout).
export PYTHONPATH="$snapshot/src${PYTHONPATH:+:$PYTHONPATH}"
exec "$@"
