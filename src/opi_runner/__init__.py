"""opi-runner: Online Partition Iteration (Biza & Platt, AAMAS 2019).

Importing the package registers the paper's environments with Gymnasium under ``opi/``.
"""

from opi_runner import envs as _envs  # noqa: F401  (registers the opi/ ids)

__version__ = "0.1.0"
