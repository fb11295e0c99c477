"""Every bad input a user can give: one clean ``error:`` naming the key and what is allowed,
before any compute and with nothing in the MLflow store (issue 10, item 3).

Most cases run in-process (the CLI's own compose and check, then the job's preflight); a
handful go through ``run.py`` as a subprocess. Runs that finish but mean little are at the end.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import opi_runner.pipeline  # noqa: F401  (schema and resolvers)
from opi_runner.pipeline import checks, cli
from opi_runner.pipeline.schema import ConfigError

ROOT = Path(__file__).resolve().parents[2]

# (overrides, a fragment the error must hold). {tmp} is the test's temporary directory, which
# holds a file "afile".
CASES = [
    # keys outside the schema: refused, listing the valid keys of the group
    (["thresholds.tx=1"], "thresholds.tx is not a setting; thresholds has: ta, tc, max_blocks"),
    (["+thresholds.tx=1"], "thresholds.tx is not a setting; thresholds has: ta, tc, max_blocks"),
    (["+foo=1"], "foo is not a setting; the top-level settings are: env, collect"),
    (["tc=0.5"], "did you mean thresholds.tc?"),
    (["collect.dqn.gama=0.5"], "collect.dqn has: total_steps"),
    (["classifier.drn.width=16"], "classifier.drn has: filters"),
    (["env.kwargs.num_pucks=3", "env=pucks_stack2", "+env.nope=1"], "env.nope is not a setting; env has"),
    # what Hydra's parser and composition refuse
    (["thresholds.ta=abc"], "thresholds.ta=abc is not allowed: Value 'abc'"),
    (["thresholds.tc=high"], "thresholds.tc=high is not allowed"),
    (["env=no_such_env"], "Available options in 'env': blocks_world"),
    (["classifier=svm"], "Available options in 'classifier'"),
    (["thresholds.ta=[1"], "cannot parse 'thresholds.ta=[1'"),
    (["thresholds.ta=0,5"], "lists several values: sweep them with -m"),
    # (sweeps: the opi sweeper's checks, tests/pipeline/test_sweeps.py)
    # ranges, each named by its full key (the dataclass's own check)
    (["thresholds.tc=1.5"], "thresholds.tc=1.5 is not allowed; it must be in [0, 1]"),
    (["thresholds.tc=-0.1"], "thresholds.tc=-0.1"),
    (["thresholds.ta=-1"], "thresholds.ta=-1 is not allowed; it must be an integer >= 0"),
    (["thresholds.max_blocks=1"], "thresholds.max_blocks=1"),
    (["thresholds.max_iterations=0"], "thresholds.max_iterations=0"),
    (
        ["thresholds.ta_counts=some"],
        "thresholds.ta_counts='some' is not allowed; it must be 'all', 'confident' or 'certain'",
    ),
    (["thresholds.projection_batch_size=0"], "thresholds.projection_batch_size=0"),
    (["thresholds.certain_below=2"], "thresholds.certain_below=2"),
    (["partition_from=truth"], "partition_from='truth' is not allowed; it must be one of opi, minimal"),
    (
        ["env=pucks_component3", "env.kwargs.num_pucks=4", "partition_from=minimal"],
        "partition_from=minimal fits the classifier on the minimal homomorphism, which env=pucks_component3 lacks",
    ),
    (["env.goal_height=5"], "env.goal_height=5 is not allowed; it must be in [0, 2]"),
    (["env.goal_position=4"], "env.goal_position=4 is not allowed; it must be in [0, 3]"),
    (["env.max_blocks=1"], "env.max_blocks=1"),
    (["plan.episodes=0"], "plan.episodes=0"),
    (["plan.gamma=1.5"], "plan.gamma=1.5"),
    (["plan.quotient=exact"], "plan.quotient='exact' is not allowed; it must be one of block, state_block"),
    (["device=tpu"], "device='tpu' is not allowed; it must be one of auto, cpu, cuda"),
    (["threads=0"], "threads=0"),
    (["seed=-1"], "seed=-1 is not allowed; it must be in [0, 4294967295]"),
    (["seed=4294967296"], "seed=4294967296"),
    (["stages=[]"], "stages=[] is not allowed; it must list at least one of collect, partition, plan, transfer"),
    (
        ["stages=[collect,bogus]"],
        "stages=['collect', 'bogus'] is not allowed; it must be one of collect, partition, plan, transfer, online (got 'bogus')",
    ),
    (["scale.pucks_cells=0"], "scale.pucks_cells=0"),
    (["online.bin_steps=7"], "online.bin_steps=7 is not allowed; it must divide total_steps=15000"),
    (["online.rebuild_every=0"], "online.rebuild_every=0"),
    (["collect.steps=0"], "collect.steps=0"),
    (["collect.last_n=0"], "collect.last_n=0"),
    (["collect=mixed", "collect.succeed_prob=2"], "collect.succeed_prob=2.0"),
    (["collect.dqn.gamma=1.5"], "collect.dqn.gamma=1.5 is not allowed; it must be in [0, 1]"),
    (["collect.dqn.optimizer=rmsprop"], "collect.dqn.optimizer='rmsprop'"),
    (
        ["collect.dqn.precision=float16"],
        "collect.dqn.precision='float16' is not allowed; it must be one of ('float32', 'bfloat16')",
    ),
    (["collect.dqn.buffer_size=0"], "collect.dqn.buffer_size=0"),
    (["collect.dqn.second_stride=3"], "collect.dqn.second_stride=3 is not allowed; it must be 1 or 2"),
    (["collect.dqn.learning_starts=-1"], "collect.dqn.learning_starts=-1"),
    (["collect.dqn.n_envs=0"], "collect.dqn.n_envs=0"),
    (["collect.dqn.exploration_final_eps=2.0"], "collect.dqn.exploration_final_eps=2.0"),
    (["collect.dqn.learning_rate=0"], "collect.dqn.learning_rate=0.0"),
    (["collect.dqn.conv_layers=[[16,8,4],[3,1,1]]"], "collect.dqn.conv_layers=[[16, 8, 4], [3, 1, 1]]"),
    (["collect.dqn.conv_layers=[[16,8,0],[2,1,1]]"], "collect.dqn.conv_layers="),
    (["classifier=drn", "classifier.drn.filters=0"], "classifier.drn.filters=0"),
    (["classifier.drn.steps=0"], "classifier.drn.steps=0"),
    (["classifier.drn.val_fraction=1.0"], "classifier.drn.val_fraction=1.0"),
    (["classifier.drn.learning_rate=-1"], "classifier.drn.learning_rate=-1.0"),
    (["classifier.projection_batch_size=0"], "classifier.projection_batch_size=0"),
    (["tracking.experiment="], "tracking.experiment='' is not allowed"),
    # the experiment names a directory under the artifact root: never a path out of it (issue 32)
    (
        ["tracking.experiment=../../etc"],
        "tracking.experiment='../../etc' is not allowed; it must be a name, not a path",
    ),
    (["tracking.experiment=/tmp/x"], "tracking.experiment='/tmp/x' is not allowed; it must be a name, not a path"),
    (["tracking.experiment=.."], "tracking.experiment='..' is not allowed"),
    (["transfer.method=bogus"], "transfer.method='bogus' is not allowed; it must be one of none, options"),
    # the world: store, cache, device
    (["tracking.uri=garbage://x"], "garbage:// is not an MLflow tracking store; use sqlite:////"),
    (["tracking.uri=sqlite:///:memory:"], "is not an sqlite file"),
    (["tracking.uri=sqlite:////proc/mlflow.db"], "cannot write in /proc"),
    (["tracking.uri=sqlite:////proc/version"], "/proc/version is not an sqlite database"),
    (["tracking.uri=sqlite:///{tmp}/afile/mlflow.db"], "afile is a file, not a directory"),
    (["tracking.uri=sqlite:///{tmp}"], "is a directory; name an sqlite file"),
    (
        ["tracking.uri=sqlite:///{tmp}/no_such_dir/x.db"],
        "tracking.uri='sqlite:///{tmp}/no_such_dir/x.db': the directory {tmp}/no_such_dir does not exist; create it",
    ),
    (["tracking.artifact_root=/proc/nope/mlruns"], "tracking.artifact_root='/proc/nope/mlruns': cannot write"),
    (["cache_dir=/proc/nope/cache"], "cache_dir='/proc/nope/cache': cannot write in /proc"),
    (["cache_dir={tmp}/afile"], "afile is a file, not a directory"),
    (["cache_dir={tmp}/afile/cache"], "afile is a file, not a directory"),
    # choices that do not fit together
    (["transfer.method=options"], "needs a transfer pair, but transfer=none; pick one, e.g. env=pucks_stack2 transfer"),
    (["env=pucks_stack2", "transfer.method=baseline"], "pick one, e.g. env=pucks_stack2 transfer=stack2_to_stack3"),
    (["transfer=stack2_to_stack3"], "run it with env=pucks_stack2"),
    (["env=pucks_stack2", "transfer=stack2_to_stack3", "transfer.method=share_weights"], "use collect=dqn"),
    (["classifier=drn"], "classifier=drn needs the pucks world's image observations"),
    (
        ["env=pucks_stack2", "stages=[online]"],
        "stages=[online] (Figure 3's online abstraction) needs array observations",
    ),
    (["env=frozen_lake", "stages=[online]"], "env=frozen_lake has Discrete(16)"),
    (["collect=dqn"], "collect=dqn is the pucks world's fully convolutional DQN"),
    (["env=gym", "collect=mixed"], "collect=mixed needs an env with successful_action_mask()"),
    (["env=gym", "env.id=Pendulum-v1", "~env.kwargs.is_slippery"], "Discrete action space"),
    (["env=gym", "env.id=NoSuchEnv-v0"], "env.id='NoSuchEnv-v0' is not a registered Gymnasium id"),
    (["env=pucks_stack2", "env.kwargs.num_pucks=40"], "env.kwargs.num_pucks"),
    (["env=gym", "env.kwargs.nope=1"], "env.kwargs"),
    # what Gymnasium refuses, by any exception: the key, and what the env has or takes (issue 32)
    (
        ["env=frozen_lake", "env.kwargs.map_name=9x9"],
        "env.kwargs.map_name='9x9' is not allowed: FrozenLake-v1 has no '9x9'; it has 4x4, 8x8; "
        "or draw the map with +env.kwargs.desc=",
    ),
    (
        ["env=frozen_lake", "+env.kwargs.nope=1"],
        "env.kwargs.nope=1 is not allowed: FrozenLake-v1 has no setting nope; it takes render_mode=None, desc=None, "
        "map_name='4x4'",
    ),
    (["env=frozen_lake", "+env.kwargs.desc=5"], "is not allowed: ValueError: not enough values to unpack"),
    (
        ["env=pucks_stack2", "env.kwargs.task=bogus"],
        "env.kwargs.task='bogus' is not allowed: task must be one of ('stack', 'two_stacks', 'component', 'stairs')",
    ),
    (
        ["stages=[transfer]"],
        "stages=[transfer] with transfer.method=none (transfer=none) does nothing; pick a transfer",
    ),
    (["scale=smoke", "stages=[partition]"], "add collect to stages"),
    (["scale=smoke", "stages=[plan]"], "add collect to stages"),
    # options read the source's partition: with stages=[transfer] it must be cached
    (
        [
            "scale=smoke",
            "env=pucks_stack2",
            "transfer=stack2_to_stack3",
            "transfer.method=options",
            "stages=[transfer]",
        ],
        "add collect to stages",
    ),
    # two keys in one argument: the hint spells the sweep out, keeping the other arguments
    (["thresholds.ta=0,50,tc=0.9,0.99"], "thresholds.ta=0,50 thresholds.tc=0.9,0.99"),
    (
        ["scale=smoke", "thresholds.ta=0,5,thresholds.tc=0.0,0.9"],
        "-m {base} scale=smoke thresholds.ta=0,5 thresholds.tc=0.0,0.9",
    ),
]


def _base(tmp: Path) -> list[str]:
    return [f"tracking.uri=sqlite:///{tmp}/mlflow.db", f"tracking.artifact_root={tmp}/mlruns", f"cache_dir={tmp}/cache"]


def job_error(tmp: Path, overrides: list[str]) -> str:
    """What the command ``run.py OVERRIDES`` refuses with, checked as run.py and the job do."""
    (tmp / "afile").write_text("not a directory")
    flags = [o for o in overrides if o.startswith("-")]
    argv = [*flags, *_base(tmp), *(o.format(tmp=tmp) for o in overrides if not o.startswith("-"))]
    hint = cli.joined_sweep_hint(argv)
    if hint:
        return hint
    with pytest.raises(ConfigError) as info:
        configs = cli.check_overrides(argv)
        if not flags:
            checks.preflight(configs[0])
    return str(info.value)


@pytest.mark.parametrize(("overrides", "expected"), CASES, ids=[" ".join(o) for o, _ in CASES])
def test_bad_input_is_refused_before_compute(tmp_path: Path, overrides: list[str], expected: str) -> None:
    message = job_error(tmp_path, overrides)
    assert expected.format(tmp=tmp_path, base=" ".join(_base(tmp_path))) in message, message
    assert "\n" not in message.strip() or message.startswith("error: '"), message  # one line (the hint: three)
    assert not (tmp_path / "cache").exists() and not (tmp_path / "mlflow.db").exists()


def test_device_cuda_without_a_gpu_is_refused(tmp_path: Path) -> None:
    torch = pytest.importorskip("torch")
    if torch.cuda.is_available():
        pytest.skip("a GPU is visible")
    assert "device=cuda, but torch sees no CUDA GPU" in job_error(tmp_path, ["device=cuda"])


def test_a_dataset_without_reward_is_a_clean_error_after_collection(tmp_path: Path) -> None:
    """The one error that needs compute: 200 random steps never stack two pucks."""
    from opi_runner.pipeline.cache import StageCache
    from opi_runner.pipeline.stages import collect_stage

    (cfg,) = cli.check_overrides([*_base(tmp_path), "env=pucks_stack2", "classifier=drn", "scale=smoke"])
    collected = collect_stage(cfg, StageCache(cfg.cache_dir))
    assert collected.metrics["collect/rewarded_transitions"] == 0
    with pytest.raises(ConfigError, match="no rewarded or terminating transition.*collect=mixed"):
        checks.check_collected(cfg, collected.metrics)


# ----------------------------------------------------------------------------- the real CLI
def run_py(tmp: Path, *overrides: str) -> subprocess.CompletedProcess:
    flags = [o for o in overrides if o.startswith("-")]  # argparse wants the overrides together
    overrides = tuple(o for o in overrides if not o.startswith("-"))
    return subprocess.run(
        [sys.executable, str(ROOT / "run.py"), *flags, *_base(tmp), f"hydra.run.dir={tmp}/outputs", *overrides],
        cwd=tmp,
        capture_output=True,
        text=True,
        timeout=60,
        env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT / "src"), "OPI_PROJECT_ROOT": str(ROOT)},
    )


@pytest.mark.parametrize(
    ("overrides", "expected"),
    [
        (["tracking.uri=garbage://x"], "tracking.uri='garbage://x'"),
        (["+foo=1"], "foo is not a setting"),
        (["seed=-1"], "seed=-1"),
        (["stages=[]"], "stages=[]"),
        (["cache_dir=/proc/nope/cache"], "cache_dir="),
        (["collect.dqn.gamma=1.5"], "collect.dqn.gamma=1.5"),
    ],
    ids=lambda v: v if isinstance(v, str) else " ".join(v),
)
def test_run_py_exits_2_with_one_error_line(tmp_path: Path, overrides: list[str], expected: str) -> None:
    proc = run_py(tmp_path, *overrides)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and expected in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "cache").exists()


WHERE_CASES = [
    (["tracking.experiment=../../etc"], "tracking.experiment='../../etc' is not allowed"),
    (["tracking.uri=sqlite:///{tmp}/no_such_dir/x.db"], "the directory {tmp}/no_such_dir does not exist"),
]
JOB_CASES = [
    (["env=frozen_lake", "env.kwargs.map_name=9x9"], "env.kwargs.map_name='9x9' is not allowed"),
    (["stages=[transfer]"], "stages=[transfer] with transfer.method=none"),
]


@pytest.mark.parametrize(
    ("overrides", "expected", "multirun"),
    [(o, e, False) for o, e in WHERE_CASES + JOB_CASES] + [(o, e, True) for o, e in WHERE_CASES],
    ids=[
        "run-experiment",
        "run-store-dir",
        "run-env-kwarg",
        "run-nothing-to-do",
        "sweep-experiment",
        "sweep-store-dir",
    ],
)
def test_refused_before_anything_is_written(
    tmp_path: Path, overrides: list[str], expected: str, multirun: bool
) -> None:
    """A path-like experiment name wrote artifacts two levels above the store, a store in a
    missing directory made it, a bad env kwarg was a traceback, `stages=[transfer]` without a
    transfer ran and did nothing (issue 32). A single run refuses before Hydra makes its output
    directory; a sweep refuses where it logs before its parent run (a bad value of a grid point
    is that point's FAILED run: tests/pipeline/test_sweeps.py)."""
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    args = [o.format(tmp=work) for o in overrides] + [f"hydra.sweep.dir={work}/multirun"]
    if multirun:
        args = ["-m", *args, "seed=0,1"]
    proc = run_py(work, *args)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("error: ") and expected.format(tmp=work) in proc.stderr, proc.stderr
    assert "Traceback" not in proc.stdout + proc.stderr
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["a", "b"], "something was written"


def test_run_py_outside_the_environment_says_which_python_to_use(tmp_path: Path) -> None:
    """The design card's `python run.py` with a Python that has no Hydra (here: the project's
    own, without its site-packages) gets one line naming the fixes, not ModuleNotFoundError."""
    proc = subprocess.run(
        [sys.executable, "-I", "-S", str(ROOT / "run.py"), "seed=1"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    (line,) = proc.stderr.strip().splitlines()
    assert line.startswith(f"error: {sys.executable} has no module 'hydra'; run.py needs the project's environment")
    assert "/bin/activate, or run " in line and "python " in line


def test_a_read_only_store_is_refused_at_once(tmp_path: Path) -> None:
    """A read-only filesystem (a bind mount in a private mount namespace; root ignores chmod)."""
    if shutil.which("unshare") is None:
        pytest.skip("no unshare")
    store = tmp_path / "ro"
    store.mkdir()
    (store / "mlflow.db").write_bytes(b"SQLite format 3\x00")
    script = (
        f"mount --bind {store} {store} && mount -o remount,bind,ro {store} || exit 77; "
        f"{sys.executable} {ROOT / 'run.py'} " + " ".join(_base(tmp_path)[1:]) + " tracking.uri=sqlite:///{uri}"
    )
    for uri, expected in ((store / "mlflow.db", "Read-only file system"), (store / "new.db", "cannot write in")):
        proc = subprocess.run(
            ["unshare", "-m", "sh", "-c", script.format(uri=uri)],
            capture_output=True,
            text=True,
            timeout=60,
            env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(ROOT / "src"), "OPI_PROJECT_ROOT": str(ROOT)},
        )
        if proc.returncode == 77 or "unshare failed" in proc.stderr:
            pytest.skip(f"cannot mount here: {proc.stderr.strip()}")
        assert proc.returncode == 2 and expected in proc.stderr, proc.stderr


# ----------------------------------------------------------------------------- runs that mean little
def test_continuous_observations_warn(tmp_path: Path) -> None:
    (cfg,) = cli.check_overrides([*_base(tmp_path), "env=gym", "env.id=CartPole-v1", "~env.kwargs.is_slippery"])
    (warning,) = checks.preflight(cfg)
    assert "CartPole-v1 has continuous observations" in warning and "finite observation space" in warning
    # Blocks world observations are real-valued too, but its exact model scores the partition.
    (cfg,) = cli.check_overrides(_base(tmp_path))
    assert checks.preflight(cfg) == []


def test_a_collection_without_an_episode_end_warns(tmp_path: Path) -> None:
    from opi_runner.pipeline.cache import StageCache
    from opi_runner.pipeline.stages import collect_stage

    (cfg,) = cli.check_overrides(
        [*_base(tmp_path), "env=gym", "env.id=CliffWalking-v1", "~env.kwargs.is_slippery", "scale=smoke"]
    )
    metrics = collect_stage(cfg, StageCache(cfg.cache_dir)).metrics
    assert metrics["collect/episodes"] == 0
    (warning,) = checks.result_warnings(cfg, metrics)
    assert "no episode ended in the 500 collected steps" in warning


@pytest.mark.parametrize(
    ("summary", "expected"),
    [
        ({"partition/converged": 0.0, "partition/num_blocks": 100.0, "partition/minimal_blocks": 930.0}, "block cap"),
        ({"partition/converged": 0.0, "partition/num_blocks": 12.0}, "max_iterations=50"),
        ({"partition/converged": 1.0, "partition/num_blocks": 15.0, "collect/episodes": 3.0}, None),
    ],
)
def test_an_unconverged_partition_warns(tmp_path: Path, summary: dict, expected: str | None) -> None:
    (cfg,) = cli.check_overrides(_base(tmp_path))
    warnings = checks.result_warnings(cfg, summary)
    if expected is None:
        assert warnings == []
    else:
        (warning,) = warnings
        assert "OPI did not converge" in warning and expected in warning
