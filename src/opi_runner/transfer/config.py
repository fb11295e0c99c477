"""The settings of one transfer run (SPEC 5, Table 1), declared once.

:class:`TransferConfig` is the one declaration of every transfer setting: the pipeline's Hydra
schema (``transfer.*``) extends it, and :func:`~opi_runner.transfer.train.train_on_target` takes
it. This module imports neither torch nor SB3, so that validating a config stays cheap.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

METHODS = ("options", "baseline", "share_weights")


def _check_positive_int(name: str, value: int) -> None:
    if int(value) != value or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


def check_value_settings(alpha: float, epsilon: float, gamma: float, prefix: str = "") -> None:
    """Ranges of the option values' settings (:class:`~opi_runner.transfer.options.OptionValues`
    and :class:`TransferConfig` both check them here).

    :raises ValueError: ``<prefix>alpha must be in (0, 1], got ...`` and so on.
    """
    if not 0.0 < alpha <= 1.0:
        raise ValueError(f"{prefix}alpha must be in (0, 1], got {alpha!r}")
    if not 0.0 <= epsilon <= 1.0:
        raise ValueError(f"{prefix}epsilon must be in [0, 1], got {epsilon!r}")
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"{prefix}gamma must be in [0, 1], got {gamma!r}")


def check_max_length(max_length: int, name: str = "max_length") -> None:
    """An option's step cap is an integer >= 1 (:class:`~opi_runner.transfer.options.Option`)."""
    _check_positive_int(name, max_length)


# Not frozen: OmegaConf makes a frozen dataclass a read-only node, which Hydra's overrides
# could not set. __post_init__ validates every instance, Hydra's included (OmegaConf.to_object).
@dataclass
class TransferConfig:
    """Settings of one transfer run (SPEC 5).

    :param method: ``"options"``, ``"baseline"`` or ``"share_weights"``.
    :param steps: env steps to train for (reference 400 000). With ``stop_at_target`` a budget
        is only an upper bound: it must let the late trials finish (the paper's baselines need
        3 400-10 200 steps).
    :param exploration_steps: env steps over which the target task's DQN anneals epsilon from
        ``exploration_initial_eps`` to ``exploration_final_eps`` (the DQN's own settings). The
        reference anneals over a fraction 0.025 of its 400 000 steps: 10 000. The transfer's own
        schedule, not the source collection's: the 80% metric is met while epsilon still falls.
    :param option_alpha: constant Monte Carlo step size of the option values, in (0, 1]
        (reference 0.1).
    :param option_epsilon: probability of a uniformly random choice among the options and "no
        option" at an episode's start, in [0, 1] (reference 0.1).
    :param option_gamma: discount of the episode return the option values learn, in [0, 1]
        (reference 0.9).
    :param option_max_length: step cap of every option (>= 1); None: the target env's episode
        length (20), i.e. no cap beyond the episode (the paper's options end only at their
        target; ours also end where the source quotient cannot reach it,
        :meth:`~opi_runner.transfer.options.Option.terminated`).
    :param window: episodes per window of the success-rate metric (50).
    :param rate: success rate the metric waits for, in (0, 1] (0.8).
    :param stop_at_target: end training as soon as the metric is reached: Table 1 needs only
        the metric, and the rest of the budget cannot change it (the learning curve then ends
        there too).
    :raises ValueError: a value out of range; the message starts with the field's name.
    """

    method: str = "options"
    steps: int = 400_000
    exploration_steps: int = 10_000
    option_alpha: float = 0.1
    option_epsilon: float = 0.1
    option_gamma: float = 0.9
    # Optional[...], not "int | None": OmegaConf reads the annotation.
    option_max_length: Optional[int] = None
    window: int = 50
    rate: float = 0.8
    stop_at_target: bool = False

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        self.check_settings()

    def check_settings(self) -> None:
        """Range checks of every field but ``method``.

        :raises ValueError: starting with the field's name, ``<field> must be ..., got ...``.
        """
        _check_positive_int("steps", self.steps)
        _check_positive_int("exploration_steps", self.exploration_steps)
        check_value_settings(self.option_alpha, self.option_epsilon, self.option_gamma, prefix="option_")
        if self.option_max_length is not None:
            check_max_length(self.option_max_length, name="option_max_length")
        _check_positive_int("window", self.window)
        if not 0.0 < self.rate <= 1.0:
            raise ValueError(f"rate must be in (0, 1], got {self.rate!r}")
