"""Environments: the thesis's cart-pole and any Gymnasium id behind one vector interface."""

from optexp.envs.base import EnvError, StepResult, VecEnv
from optexp.envs.cartpole import ContinuousCartPole
from optexp.envs.make import ENV_ALIASES, make_env

__all__ = ["ENV_ALIASES", "ContinuousCartPole", "EnvError", "StepResult", "VecEnv", "make_env"]
