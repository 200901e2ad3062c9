"""Offline imitation: BC, O-NAIL and ValueDice."""
from nail_jax.offline.api import ALGORITHMS, make_algorithm, make_update_fn
from nail_jax.offline.bc import BCConfig
from nail_jax.offline.common import Algorithm, Batch, OfflineState
from nail_jax.offline.onail import ONAILConfig
from nail_jax.offline.valuedice import ValueDiceConfig

__all__ = ["ALGORITHMS", "Algorithm", "BCConfig", "Batch", "OfflineState", "ONAILConfig", "ValueDiceConfig",
           "make_algorithm", "make_update_fn"]
