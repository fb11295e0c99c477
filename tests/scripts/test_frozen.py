"""scripts/frozen.sh: long multiruns run from a snapshot of HEAD that later edits cannot reach."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

from opi_runner.project import snapshot_dir

FROZEN = Path(__file__).resolve().parents[2] / "scripts" / "frozen.sh"


def _git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True, text=True).stdout.strip()


def test_the_command_sees_the_commit_not_the_edited_tree(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    (repo / "conf.yaml").write_text("ta: 100\n")
    _git(repo, "add", "conf.yaml")
    _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "c1")
    (repo / "conf.yaml").write_text("ta: 5\n")  # an edit made while the sweep runs

    def frozen(*command: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["bash", str(FROZEN), *command], cwd=repo, capture_output=True, text=True, check=True)

    first = frozen("cat", "conf.yaml")
    assert first.stdout == "ta: 100\n"
    assert "uncommitted changes are not in the snapshot" in first.stderr
    commit = _git(repo, "rev-parse", "--short=12", "HEAD")
    snapshot = repo / ".cache" / "snapshots" / commit
    assert frozen("pwd").stdout.strip() == str(snapshot) == str(snapshot_dir(repo, commit))  # the reports look there
    # The snapshot's own src/ comes first on the path, and the same commit reuses the snapshot.
    assert frozen("printenv", "PYTHONPATH").stdout.startswith(f"{snapshot}/src")
    (snapshot / "marker").write_text("kept")
    assert frozen("cat", "marker").stdout == "kept"


def test_a_named_commit_resumes_its_own_snapshot(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    repo.mkdir()
    _git(repo, "init", "-q")
    for text in ("ta: 100\n", "ta: 5\n"):
        (repo / "conf.yaml").write_text(text)
        _git(repo, "add", "conf.yaml")
        _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", text)
    first = _git(repo, "rev-parse", "HEAD~1")

    def frozen(commit: str, *command: str) -> subprocess.CompletedProcess[str]:
        env = {**os.environ, "FROZEN_COMMIT": commit}
        return subprocess.run(["bash", str(FROZEN), *command], cwd=repo, capture_output=True, text=True, env=env)

    assert frozen(first[:7], "cat", "conf.yaml").stdout == "ta: 100\n"
    assert frozen("HEAD", "cat", "conf.yaml").stdout == "ta: 5\n"
    bad = frozen("nosuchcommit", "true")
    assert bad.returncode == 2 and "FROZEN_COMMIT=nosuchcommit is not a commit" in bad.stderr


def test_a_new_snapshot_reuses_an_earlier_snapshots_stage_cache(tmp_path: Path) -> None:
    repo = tmp_path / "repo"
    (repo / "src").mkdir(parents=True)
    _git(repo, "init", "-q")
    for text in ("v1\n", "v2\n"):
        (repo / "src" / "stage.py").write_text(text)
        _git(repo, "add", "src")
        _git(repo, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", text)
    old, new = _git(repo, "rev-parse", "--short=12", "HEAD~1"), _git(repo, "rev-parse", "--short=12", "HEAD")

    def frozen(*command: str, **env: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run(
            ["bash", str(FROZEN), *command], cwd=repo, capture_output=True, text=True, env={**os.environ, **env}
        )

    assert frozen("true", FROZEN_COMMIT=old).returncode == 0
    stages = repo / ".cache" / "snapshots" / old / ".cache" / "stages"
    for name in ("collect-aa", "partition-bb"):
        (stages / name).mkdir(parents=True)
        (stages / name / "MANIFEST.json").write_text("{}")
        (stages / name / "data").write_text(name)
    (stages / ".tmp-fit-cc.123@host").mkdir()  # a writer's unpublished output: not reused
    (stages / "fit-dd").mkdir()  # no manifest: not a published entry

    done = frozen("ls", ".cache/stages", FROZEN_REUSE=old[:7])
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["collect-aa", "partition-bb"]
    assert f"2 entries of {old}'s snapshot reused; src/ files that differ: src/stage.py" in done.stderr
    linked = repo / ".cache" / "snapshots" / new / ".cache" / "stages" / "collect-aa" / "data"
    assert linked.read_text() == "collect-aa" and linked.stat().st_nlink == 2  # a hard link, no copy
    again = frozen("true", FROZEN_REUSE=old)
    assert "0 entries" in again.stderr  # what the snapshot has is kept
    bad = frozen("true", FROZEN_REUSE="nosuchcommit")
    assert bad.returncode == 2 and "FROZEN_REUSE=nosuchcommit is not a commit" in bad.stderr
