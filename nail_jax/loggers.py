"""Optional experiment loggers, written to at evaluation points only (never inside the fused loop, so
they add no host sync): TensorBoard through tensorboardX, and Weights & Biases when it is installed.
CSV (metrics.csv) is always written by the CLIs themselves."""
from __future__ import annotations

import os
from typing import Any

import numpy as np

from nail_jax.errors import ConfigError


class Loggers:
    """`log(metrics, step)` sends the seed-mean (and for returns the min/max) of every field of one
    evaluation's metrics NamedTuple (arrays [seeds]) to each enabled backend."""

    def __init__(self, out_dir: str, tensorboard: bool = False, wandb: bool = False, config: dict | None = None,
                 name: str | None = None):
        self.tb = self.wb = None
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError as e:
                raise ConfigError("--tensorboard needs tensorboardX, which is not installed. "
                                  "Fix: pip install tensorboardX (or drop --tensorboard)") from e
            self.tb = SummaryWriter(os.path.join(out_dir, "tensorboard"))
        if wandb:
            try:
                import wandb as wandb_lib
            except ImportError as e:
                raise ConfigError("--wandb needs the wandb package, which is not installed. "
                                  "Fix: pip install wandb (or drop --wandb)") from e
            self.wb = wandb_lib.init(project="nail_jax", name=name, config=config or {}, dir=out_dir)

    def log(self, metrics: Any, step: int, extra: dict | None = None) -> None:
        """Log one evaluation's metrics at `step`: each finite field's mean over seeds (returns also min and
        max), and `extra`."""
        if self.tb is None and self.wb is None:
            return
        scalars = {}
        for field in metrics._fields:
            v = np.asarray(getattr(metrics, field), np.float64)
            if np.isfinite(v).any():
                scalars[f"{field}/mean"] = float(np.nanmean(v))
                if field.endswith("return"):
                    scalars[f"{field}/min"], scalars[f"{field}/max"] = float(np.nanmin(v)), float(np.nanmax(v))
        scalars.update(extra or {})
        if self.tb is not None:
            for k, v in scalars.items():
                self.tb.add_scalar(k, v, step)
            self.tb.flush()
        if self.wb is not None:
            self.wb.log(scalars, step=step)

    def close(self) -> None:
        """Flush and close the TensorBoard writer and the W&B run, where open."""
        if self.tb is not None:
            self.tb.close()
        if self.wb is not None:
            self.wb.finish()
