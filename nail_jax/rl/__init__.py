"""Reinforcement learning used by the experts and the online methods: a vectorised environment loop that
keeps true terminal observations, a device-resident replay buffer, a pure, vmappable soft actor-critic
(`sac`, sample-efficient: the CPU experts and the online policy step) and PPO (`ppo`, thousands of
on-device environments: the GPU experts)."""
