"""nail_jax: non-adversarial imitation learning (Arenz & Neumann) and its relatives in JAX."""
from nail_jax import data, distributions, envs, losses, networks, plotting, precision, stats, tabular
from nail_jax.data import Dataset, Normalizer, Transitions, load_demos
from nail_jax.io import load_policy
from nail_jax.errors import ConfigError, DatasetError, NailError
from nail_jax.offline import (Algorithm, BCConfig, Batch, OfflineState, ONAILConfig, ValueDiceConfig,
                              make_algorithm, make_update_fn)
from nail_jax.offline.train import TrainConfig, make_program, make_train

__version__ = "0.1.0"
__all__ = [
    "Algorithm", "BCConfig", "Batch", "ConfigError", "Dataset", "DatasetError", "NailError", "Normalizer",
    "OfflineState", "ONAILConfig", "TrainConfig", "Transitions", "ValueDiceConfig", "data", "distributions",
    "envs", "load_demos", "load_policy", "losses", "make_algorithm", "make_program", "make_train", "make_update_fn",
    "networks", "plotting", "precision", "stats", "tabular",
]
