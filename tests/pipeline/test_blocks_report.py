"""The blocks report: learned blocks against the ground-truth action types, from the stage cache."""

from __future__ import annotations

import re

import numpy as np
import pytest
from mlflow.entities import Metric, Param

from opi_runner.classifiers import StateActionClassifier
from opi_runner.envs.pucks_world import label_names
from opi_runner.quotient import QuotientMDP
from opi_runner.reports import blocks
from opi_runner.reports.store import finished_runs, open_client


def test_contingency_counts_each_type_per_block_and_keeps_empty_blocks() -> None:
    table = blocks.contingency(np.array([0, 0, 2, 2, 2]), np.array([1, 0, 1, 1, 0]), num_types=3)
    assert table.tolist() == [[1, 0, 1], [1, 0, 2], [0, 0, 0]]
    with pytest.raises(ValueError, match="2 block labels but 3"):
        blocks.contingency(np.array([0, 1]), np.array([0, 1, 1]), num_types=2)
    with pytest.raises(ValueError, match=r"in \[0, 2\)"):
        blocks.contingency(np.array([0, 1]), np.array([0, 2]), num_types=2)


def test_a_block_mixes_types_when_its_second_type_holds_a_tenth_of_it() -> None:
    table = np.array([[60, 5, 0], [40, 95, 0], [0, 0, 7]])
    assert blocks.mixed_blocks(table) == [(0, [0, 1])]
    assert blocks.mixed_blocks(table, share=0.05) == [(0, [0, 1]), (1, [1, 0])]


def test_next_states_are_named_by_the_blocks_of_their_keys_most_common_first() -> None:
    keys = np.array([[False, False, False], [True, False, True], [False, True, False]])
    text = blocks.next_states_text(keys, goal_key=0, next_keys=np.array([2, 1, 1, 0, 1, 2, 2, 2]), top=2)
    assert text == "{1} 4, {0, 2} 3"


class _SameEverywhere(StateActionClassifier):
    """Predicts blocks (1, 1, 0) with confidences (0.6, 0.4, 0.99) for every state."""

    num_actions = 3

    def fit(self, states, actions, labels, num_blocks, *, seed):
        return {}

    def predict_proba(self, states, actions):
        raise NotImplementedError

    def predict_all_actions(self, states):
        n = len(np.asarray(states))
        return np.tile([1, 1, 0], (n, 1)), np.tile(np.float32([0.6, 0.4, 0.99]), (n, 1))


@pytest.mark.parametrize("most_confident", [False, True])
def test_the_replays_rules_sample_the_best_block_or_take_its_most_confident_action(most_confident) -> None:
    """Block 1 leads to the goal: the paper's rule samples its actions 0 and 1 by confidence
    (0.6 : 0.4), most-confident takes action 0 every time; both record block 1 each step."""
    keys = np.array([[True, True], [False, False]])
    quotient = QuotientMDP(keys, np.array([0, 1]), np.array([0.0, 10.0]), goal_state=1, start_states=np.array([0]))
    policy = blocks._RecordingPolicy(quotient, _SameEverywhere(), rng=0)
    policy.most_confident = most_confident
    actions = [policy.act(np.zeros(2)) for _ in range(200)]
    assert policy.steps == [(0, 1)] * 200
    if most_confident:
        assert set(actions) == {0}
    else:
        assert set(actions) == {0, 1} and 0.5 < actions.count(0) / 200 < 0.7


@pytest.mark.slow
def test_report_reads_a_runs_partition_and_dataset_from_the_stage_cache(runner, tmp_path) -> None:
    """A smoke 2-puck stacking job, then the report from its store and cache: one table whose
    counts are the dataset's transitions per action type; without the cache, the run is skipped."""
    runner("+sweep=fig5_smoke", "tracking.experiment=fig5-smoke")
    (run,) = [r for r in finished_runs(runner.uri, "fig5-smoke") if "plan/mean_episode_reward" in r.metrics]
    # A later run of the same task, cell and seed that built no partition (as Table 1's baselines
    # after their source): the report keeps the run that did.
    client = open_client(runner.uri)
    later = client.create_run(client.get_experiment_by_name("fig5-smoke").experiment_id).info.run_id
    client.log_batch(later, params=[Param(k, v) for k, v in run.params.items()], metrics=[Metric("x", 1.0, 0, 0)])
    client.set_terminated(later, "FINISHED")
    out = tmp_path / "results"
    args = ["--scale", "smoke", "--tracking-uri", runner.uri, "--no-archive", "--out", str(out)]
    assert blocks.main([*args, "--cache-dir", str(tmp_path / "cache"), "--plan"]) == 0
    text = (out / "blocks.md").read_text()
    assert text.count("#### pucks_stack2, seed 0, T_a = ") == 1 and "Skipped" not in text
    names = label_names("stack", 2)
    rows = [
        line.split(" | ") for line in text.splitlines() if line.startswith("| ") and line[2:].split(" |")[0] in names
    ]
    assert rows and sum(int(c.strip(" |")) for row in rows for c in row[1:]) == run.metrics["collect/dataset_size"]
    assert "(r = 10)" in text  # the goal block is marked by its reward
    # The replayed planning is the plan stage's: the same successes, and every step counted once.
    episodes = int(run.params["plan.episodes"])
    replayed = re.search(r"Planning replayed \((\d+) episodes, seed 0\): (\d+) reached the goal .*, (\d+) steps", text)
    assert replayed and int(replayed[1]) == episodes
    assert int(replayed[2]) == round(run.metrics["plan/success_rate"] * episodes)
    assert int(replayed[3]) == round(run.metrics["plan/mean_episode_length"] * episodes)
    plan_rows = [
        line
        for line in text.split("Planning replayed", 1)[1].splitlines()
        if line.startswith("| ") and not line.startswith("| abstract state")
    ]
    assert sum(int(line.rsplit("|", 2)[1]) for line in plan_rows) == int(replayed[3])
    # Another rule's replay goes to a file of its own; the paper's stays as it was.
    assert blocks.main([*args, "--cache-dir", str(tmp_path / "cache"), "--plan", "most-confident"]) == 0
    assert (
        "Planning replayed with the chosen block's most confident action ("
        in (out / "blocks_most-confident.md").read_text()
    )
    assert (out / "blocks.md").read_text() == text

    skipped, tables = blocks.report([run], lambda r: [tmp_path / "elsewhere"])
    assert tables == 0 and "its stage cache entries are not in" in skipped
