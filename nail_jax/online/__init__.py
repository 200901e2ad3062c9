"""Online imitation: NAIL (Algorithm 1), AIRL (as NAIL's instance) and GAIL / f-GAN reverse KL, with
rollouts, ratio estimation and soft policy improvement in one compiled program."""
from nail_jax.online.observations import Observation, make_observation
from nail_jax.online.reward_models import RewardModel, Samples, make_reward_model
from nail_jax.online.train import (ExpertData, OnlineCarry, OnlineConfig, OnlineMetrics, OnlineProgram, make_program,
                                   make_train, make_transfer)

__all__ = [
    "ExpertData", "Observation", "OnlineCarry", "OnlineConfig", "OnlineMetrics", "OnlineProgram", "RewardModel",
    "Samples", "make_observation", "make_program", "make_reward_model", "make_train", "make_transfer",
]
