"""Policies behind one small interface, used by ``run``, ``eval``, ``evolve`` and ``replay``."""

from eat_deploy.policy.base import Policy, PolicyError, load_policy, register_loader

__all__ = ["Policy", "PolicyError", "load_policy", "register_loader"]
