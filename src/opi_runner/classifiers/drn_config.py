"""Settings of the DRN block classifier (SPEC 3): a plain dataclass, no torch.

Kept apart from :mod:`opi_runner.classifiers.drn` so that validating a config
(:mod:`opi_runner.pipeline.schema`, where it is the schema of ``classifier.drn``) never
imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from opi_runner.arguments import check_int


@dataclass(frozen=True)
class DRNConfig:
    """Training settings of :class:`~opi_runner.classifiers.drn.DRNBlockClassifier`.

    :param filters: filter cap of the network (paper 32; 16 is as accurate and faster).
    :param steps: training steps per ``fit`` (paper 1500).
    :param batch_size: training batch size (paper 64).
    :param learning_rate: initial learning rate (paper 0.1); divided by 10 at 1/3 and 2/3
        of ``steps``.
    :param momentum: SGD momentum (paper 0.9).
    :param weight_decay: L2 weight decay (paper 1e-4).
    :param val_fraction: stratified held-out fraction for model selection and temperature
        scaling (paper 0.2); 0 disables both.
    :param eval_every: evaluate balanced held-out accuracy every this many steps (and at
        the end) and keep the best weights.
    :param oversample: oversample minority blocks to the size of the largest.
    :param calibrate: fit a softmax temperature on the held-out split.
    :param train_eval_samples: size of the random training subset the reported training
        accuracy is measured on (``None``: all of it); a full pass over 16 000 images is
        minutes on a CPU at 112x112.
    """

    filters: int = 32
    steps: int = 1500
    batch_size: int = 64
    learning_rate: float = 0.1
    momentum: float = 0.9
    weight_decay: float = 1e-4
    val_fraction: float = 0.2
    eval_every: int = 100
    oversample: bool = True
    calibrate: bool = True
    train_eval_samples: Optional[int] = 2000

    def __post_init__(self) -> None:
        for name in ("filters", "steps", "batch_size", "eval_every"):
            check_int(name, getattr(self, name), 1)
        if self.train_eval_samples is not None:
            check_int("train_eval_samples", self.train_eval_samples, 1)
        if not self.learning_rate > 0:
            raise ValueError(f"learning_rate must be > 0, got {self.learning_rate}")
        if not 0 <= self.momentum < 1:
            raise ValueError(f"momentum must be in [0, 1), got {self.momentum}")
        if not self.weight_decay >= 0:
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
