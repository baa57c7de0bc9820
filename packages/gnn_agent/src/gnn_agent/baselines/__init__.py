"""Baselines: PPO from stable-baselines3."""
