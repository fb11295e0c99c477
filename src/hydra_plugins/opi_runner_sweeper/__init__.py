"""Hydra discovers sweepers only under ``hydra_plugins``: this registers
:class:`opi_runner.pipeline.sweep.OpiSweeper` as ``hydra/sweeper=opi``."""

from dataclasses import dataclass

from hydra._internal.core_plugins.basic_sweeper import BasicSweeperConf
from hydra.core.config_store import ConfigStore

from opi_runner.pipeline import sweep as _sweep


class OpiSweeper(_sweep.OpiSweeper):
    """See :mod:`opi_runner.pipeline.sweep`."""


@dataclass
class OpiSweeperConf(BasicSweeperConf):
    _target_: str = _sweep.SWEEPER_TARGET


ConfigStore.instance().store(group="hydra/sweeper", name="opi", node=OpiSweeperConf, provider="opi-runner")
