"""Actor and critic builders (MultiAgentMLP based)."""

from .actor_critic import CentralCriticInput, LocalCriticInput, make_actor, make_critic

__all__ = ["CentralCriticInput", "LocalCriticInput", "make_actor", "make_critic"]
