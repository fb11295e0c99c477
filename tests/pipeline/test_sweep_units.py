"""Sweep bookkeeping without running a sweep: names, errors, identity, stale runs."""

from __future__ import annotations

import itertools
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from opi_runner.pipeline import liveness, sweep, tracking

TEMPLATES = Path(__file__).resolve().parents[2] / "multirun_templates" / "sweep"


def test_run_names_carry_only_what_varies() -> None:
    grid = [
        [
            "+sweep=thresholds_blocks_world",
            "resume=False",
            "cache_dir=/tmp/x",
            f"thresholds.ta={ta}",
            f"thresholds.tc={tc}",
        ]
        for ta in (0, 5)
        for tc in (0.0, 0.9)
    ]
    varying = sweep.varying_keys(grid)
    assert varying == ["thresholds.ta", "thresholds.tc"]
    assert sweep.child_names(grid) == ["ta=0 tc=0.0", "ta=0 tc=0.9", "ta=5 tc=0.0", "ta=5 tc=0.9"]
    # Two varying keys with the same last part keep their full names; paths never show.
    grid = [[f"seed={s}", f"env.kwargs.seed={s}"] for s in (1, 2)]
    assert sweep.child_names(grid) == ["s1 env.kwargs.seed=1", "s2 env.kwargs.seed=2"]
    assert sweep.run_name(grid[0], sweep.varying_keys(grid)) == "seed=1 env.kwargs.seed=1"
    # A single run is named by its overrides, less where it logs.
    assert sweep.run_name(["tracking.uri=sqlite:////a/b.db", "cache_dir=/a/c", "env=grid_pucks"]) == "env=grid_pucks"
    assert sweep.run_name(["tracking.uri=sqlite:////a/b.db"]) == "default"


def test_child_names_fit_the_runs_table_and_tell_siblings_apart() -> None:
    """Issue 32: Table 1's children were `table1_pair=co...` in the UI's runs table. Now a
    choice reads as its value (without the prefix its values share), a seed as `s0`."""
    pairs = ("stack2_to_stack3", "stairs3_to_two_stacks", "component3_to_stairs3")
    grid = [
        [f"+table1_pair={pair}", f"transfer.method={method}", f"seed={seed}", "cache_dir=/x"]
        for pair in pairs
        for method in ("options", "baseline", "share_weights")
        for seed in (0, 1)
    ]
    names = sweep.child_names(grid)
    assert names[:3] == ["stack2>stack3 options s0", "stack2>stack3 options s1", "stack2>stack3 baseline s0"]
    assert "stairs3>2stacks share s1" in names and "comp3>stairs3 baseline s0" in names
    envs = [[f"env={env}", "thresholds.ta=0,100"] for env in ("pucks_stack3", "pucks_stairs3")]
    assert sweep.child_names(envs) == ["stack3", "stairs3"]
    # A word two keys take keeps its key; short forms that would collide give way to run_name.
    assert sweep.child_names([["a.x=u", "b.y=v"], ["a.x=v", "b.y=u"]]) == ["x=u y=v", "x=v y=u"]
    assert sweep.child_names([["a.x=component3"], ["a.x=comp3"]]) == ["x=component3", "x=comp3"]


@pytest.mark.parametrize("template", sorted(TEMPLATES.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_template_grid_has_distinct_short_names(template: Path) -> None:
    params = yaml.safe_load(template.read_text())["hydra"]["sweeper"]["params"]
    axes = []
    for key, spec in params.items():
        count = re.fullmatch(r"range\((\d+)\)", str(spec))
        values = [str(i) for i in range(int(count[1]))] if count else str(spec).split(",")
        axes.append([f"{key}={v}" for v in values])
    grid = [list(job) for job in itertools.product(*axes)]
    names = sweep.child_names(grid)
    assert len(set(names)) == len(grid)
    # ~24 characters show in the runs table; a grid of four varying keys (Figure 5 at the
    # paper's scale: env, T_a, T_c, seed) takes a few more.
    assert max(map(len, names)) <= sweep.NAME_WIDTH + 3, max(names, key=len)


def test_compose_error_names_the_key_it_may_have_meant() -> None:
    exc = RuntimeError("Could not override 'tc'.\nTo append to your config use +tc=0.0")
    text = sweep.compose_error(["cache_dir=/x", "tc=0.0"], exc)
    # One wording for an unknown key, in sweeps and single runs alike (schema.unknown_key_error).
    assert text.startswith(
        "the grid point 'tc=0.0' does not compose: tc is not a setting; the top-level settings are: "
    )
    assert text.endswith("(did you mean thresholds.tc?)")


def test_identity_leaves_out_where_a_job_logs_and_caches() -> None:
    a = {"seed": 0, "cache_dir": "/a", "tracking": {"uri": "sqlite:////a/m.db"}, "pictures": True}
    b = {"seed": 0, "cache_dir": "/b", "tracking": {"uri": "sqlite:////b/m.db"}, "pictures": False}
    assert tracking.config_hash(tracking.job_identity(a)) == tracking.config_hash(tracking.job_identity(b))
    assert tracking.job_identity({**a, "seed": 1}) != tracking.job_identity(a)


def test_artifacts_live_beside_the_store() -> None:
    assert tracking.artifacts_beside("sqlite:////data/x/mlflow.db") == "/data/x/mlruns"
    assert tracking.artifacts_beside("http://server:5000") == ""


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_runs_are_marked_killed(tmp_path) -> None:
    import mlflow

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    exp = tracking.setup_experiment(uri, str(tmp_path / "mlruns"), "e")
    client = mlflow.MlflowClient(uri)
    here = socket.gethostname()
    old = str(int(time.time() - 2 * liveness.STALE_SECONDS))
    tags = {
        "dead": {liveness.PID_TAG: str(_dead_pid()), liveness.HOST_TAG: here},
        "alive": {liveness.PID_TAG: str(os.getpid()), liveness.HOST_TAG: here, liveness.HEARTBEAT_TAG: old},
        "silent": {liveness.PID_TAG: "1", liveness.HOST_TAG: "elsewhere", liveness.HEARTBEAT_TAG: old},
        "beating": {
            liveness.PID_TAG: "1",
            liveness.HOST_TAG: "elsewhere",
            liveness.HEARTBEAT_TAG: str(int(time.time())),
        },
    }
    ids = {name: client.create_run(exp, run_name=name, tags=t).info.run_id for name, t in tags.items()}
    reaped = tracking.reap_stale_runs(uri, exp)
    assert sorted(reaped) == sorted([ids["dead"], ids["silent"]])
    status = {name: client.get_run(i).info.status for name, i in ids.items()}
    assert status == {"dead": "KILLED", "alive": "RUNNING", "silent": "KILLED", "beating": "RUNNING"}
    assert "died" in client.get_run(ids["dead"]).data.tags[tracking.ERROR_TAG]


def _identity(*overrides: str) -> dict:
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    import opi_runner.pipeline  # noqa: F401  (schema and resolvers)

    with initialize_config_dir(config_dir=str(TEMPLATES.parents[1] / "conf"), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    return tracking.job_identity(OmegaConf.to_container(cfg, resolve=True))


def test_a_run_logs_as_params_only_the_settings_its_job_uses() -> None:
    """Issue 32: a decision-tree job logged 86 params, the DRN's and the DQN's among them, and
    they led MLflow's compare view. The composed config stays whole in config/config.yaml."""
    tree = tracking.used_params(_identity())
    assert not [k for k in tree if k.startswith(("classifier.drn.", "collect.dqn.", "transfer.", "online."))]
    assert not [k for k in tree if k.startswith(("env.collect_steps.", "collect.succeed_prob"))]
    assert {"thresholds.ta", "classifier.name", "collect.steps", "env.kwargs.num_blocks", "seed"} <= set(tree)
    assert len(tree) < len(tracking.flatten(_identity())) / 2
    table1 = tracking.used_params(
        _identity("env=pucks_stack2", "collect=dqn", "classifier=drn", "+table1_pair=stack2_to_stack3")
    )
    assert {"classifier.drn.steps", "collect.dqn.gamma", "transfer.method", "transfer.target_env.id"} <= set(table1)
    assert "online.rebuild_every" in tracking.used_params(_identity("stages=[online]"))
