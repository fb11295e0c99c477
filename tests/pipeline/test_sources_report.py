"""The sources report (``opi_runner.reports.sources``) on a fake store of known runs."""

from __future__ import annotations

from pathlib import Path

from fake_store import make_store

from opi_runner.reports import sources


def _run(env: str, seed: int, reward: float, converged: float, **extra: str) -> dict:
    params = {
        "env.name": env,
        "env.id": f"opi/Pucks{env}-v0",
        "seed": seed,
        "partition_from": extra.pop("partition_from", "opi"),
        "collect.dqn.explore_succeed_prob": extra.pop("explore", "0.5"),
        "thresholds.ta_counts": extra.pop("counts", "certain"),
        "thresholds.ta": 100,
        "thresholds.tc": 0.9,
        "plan.quotient": "state_block",
        "classifier.drn.steps": 1000,
    }
    metrics = {"plan/mean_episode_reward": reward, "partition/converged": converged, "partition/ari": 0.5}
    history = {"opi/num_blocks": [(0, 2), (1, 4)], "opi/diag_key_accuracy": [(0, 0.96), (1, 0.41)]}
    return {"params": params, "metrics": metrics, "history": history}


def test_sources_table_summary_and_ceilings(tmp_path: Path) -> None:
    runs = [
        _run("stack3", 0, 9.6, 1),
        _run("stack3", 1, 8.0, 0),
        _run("stack3", 0, 9.8, 1, partition_from="minimal"),
        _run("stack3", 0, 3.0, 0, counts="all"),
        _run("stairs3", 0, 1.0, 0, partition_from="minimal", explore="1.0"),  # a ceiling alone
        {
            "params": {"env.name": "blocks_world", "env.id": "opi/BlocksWorld-v0", "seed": 0},
            "metrics": {"plan/mean_episode_reward": 98.0},
        },
    ]
    uri = make_store(tmp_path, "sources-small", runs)
    assert sources.main(["--tracking-uri", uri, "--out", str(tmp_path), "--no-archive"]) == 0
    text = (tmp_path / "sources.md").read_text()
    # Summary: 2 seeds of stack3 with certain counting, 1 converged, mean 8.8, the seed-0 ceiling beside.
    assert (
        "| stack3 | 0.5 | certain | 100 | 0.9 | 1000 | state_block | 2 | 1 of 2 | 0 | 8.8 (8.0-9.6) | 9.8 (1 seeds) |"
        in text
    )
    assert (
        "| stack3 | 0.5 | all | 100 | 0.9 | 1000 | state_block | 1 | 0 of 1 | 0 | 3.0 (3.0-3.0) | 9.8 (1 seeds) |"
        in text
    )
    rows = (tmp_path / "sources.csv").read_text().splitlines()
    assert len(rows) == 1 + 4  # 3 OPI jobs + the lone ceiling; blocks world is not a pucks source
    assert rows[-1].startswith("stairs3,1.0,(minimal),,,1000,state_block,0") and rows[-1].endswith(",1.0")
    assert "blocks_world" not in text
    assert sources.stalled(sources.Source("x", 0, (), False, {"partition/diag_counted_share": 0.01}, {}))
    assert not sources.stalled(sources.Source("x", 0, (), False, {"partition/diag_counted_share": 0.9}, {}))
    # OPI's iterations, per OPI job (not per ceiling): blocks and the diagnosis as it went.
    assert text.count("#### stack3, seed 0") == 2 and "#### stairs3" not in text
    assert "| 1 | 4 |  |  | 0.41 |  |  |  |" in text
