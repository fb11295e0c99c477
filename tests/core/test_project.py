"""The project root that the pipeline and the reports share (``opi_runner.project``)."""

from __future__ import annotations

from pathlib import Path

import pytest

from opi_runner.project import ROOT_ENV, project_root, stage_cache

CHECKOUT = Path(__file__).resolve().parents[2]


def test_the_checkout_without_the_variable(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ROOT_ENV, raising=False)
    assert project_root() == CHECKOUT
    assert (project_root() / "conf" / "config.yaml").is_file()


def test_the_variable_wins_and_an_empty_one_is_unset(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv(ROOT_ENV, str(tmp_path))
    assert project_root() == tmp_path
    monkeypatch.setenv(ROOT_ENV, "")
    assert project_root() == CHECKOUT


def test_pipeline_and_reports_use_it() -> None:
    """One definition: the config resolver and the reports' default paths come from it."""
    from omegaconf import OmegaConf

    from opi_runner.pipeline.resolvers import register_resolvers
    from opi_runner.reports.store import parsed_out, report_parser

    register_resolvers()
    assert OmegaConf.create({"r": "${project_root:}"}).r == str(project_root())
    args = report_parser(None).parse_args([])
    assert parsed_out(args, "table1-small") == project_root() / "results" / "table1-small"


def test_the_stage_cache_is_the_configs_cache_dir() -> None:
    """The reports find a run's stage cache entries where the pipeline wrote them."""
    from opi_runner.pipeline.cli import compose_checked

    assert Path(compose_checked([]).cache_dir) == stage_cache(project_root())
