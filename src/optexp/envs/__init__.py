"""Environments: the thesis's cart-pole and any Gymnasium id behind one vector interface."""

from optexp.envs.base import EnvError, StepResult, VecEnv
from optexp.envs.cartpole import ContinuousCartPole
from optexp.envs.locomotion import register_thesis_envs
from optexp.envs.make import ENV_ALIASES, make_env

register_thesis_envs()

__all__ = ["ENV_ALIASES", "ContinuousCartPole", "EnvError", "StepResult", "VecEnv", "make_env"]
