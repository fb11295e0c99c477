#!/usr/bin/env bash
# `make test-cluster`: the scheduler tests against real schedulers, and no daemon left after.
#   1. a one-node SLURM with accounting on localhost (slurm.sh up), the tests marked `slurm`, slurm.sh down;
#   2. the tests marked `ray` in $RAY_PY's venv (the `ray` extra; Ray starts and ends with each sweep);
#   3. fails if any scheduler daemon that was not running before is still alive.
# PY / RAY_PY: the interpreters (default .venv and .venv-ray); extra arguments go to pytest.
set -uo pipefail
cd "$(dirname "$0")/../.."
PY=${PY:-.venv/bin/python}
RAY_PY=${RAY_PY:-.venv-ray/bin/python}
SLURM_SH=scripts/cluster/slurm.sh
NAMES=(slurmctld slurmd slurmdbd slurmstepd munged mariadbd)
RAY_PATTERN='gcs_server|raylet|ray::|ray/_private/|ray/dashboard/|ray/autoscaler/'

daemons() { # "pid command" of every scheduler daemon alive
    local n
    for n in "${NAMES[@]}"; do pgrep -a -x "$n"; done
    pgrep -a -f "$RAY_PATTERN"
    return 0
}

before=$(daemons | sort)
trap 'bash $SLURM_SH down' EXIT
rc=0
if bash "$SLURM_SH" up; then
    eval "$(bash $SLURM_SH env)"
    export SLURM_CONF
    "$PY" -m pytest -p no:xdist -p no:cacheprovider -m slurm tests/cluster "$@" || rc=$?
else
    echo "test-cluster: the SLURM cluster did not come up" >&2
    rc=1
fi
bash "$SLURM_SH" down || rc=1
trap - EXIT
"$RAY_PY" -m pytest -p no:xdist -p no:cacheprovider -m ray tests/cluster "$@" || rc=$?

left=$(comm -13 <(echo "$before") <(daemons | sort))
if [[ -n $left ]]; then
    echo "test-cluster: daemons left running:" >&2
    echo "$left" >&2
    rc=1
else
    echo "test-cluster: no scheduler daemon left running"
fi
exit $rc
