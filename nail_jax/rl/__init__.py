"""Reinforcement learning used by the experts and the online methods: a vectorised environment loop that
keeps true terminal observations, a device-resident replay buffer, and a pure, vmappable soft actor-critic."""
