"""Policies behind one small interface, used by ``run``, ``eval``, ``evolve`` and ``replay``."""

from eat_deploy.policy.base import Policy, PolicyError, load_policy, register_loader
from eat_deploy.policy.stand import StandPolicy  # registers kind "stand" (weightless: costs nothing to import)

__all__ = ["Policy", "PolicyError", "StandPolicy", "load_policy", "register_loader"]
