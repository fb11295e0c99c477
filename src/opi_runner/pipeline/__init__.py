"""Orchestration: the only package that knows Hydra and MLflow; it composes the library."""

from opi_runner.pipeline.resolvers import register_resolvers
from opi_runner.pipeline.schema import register_configs

register_resolvers()
register_configs()
