"""swarmguard.agents: consensus (geometric median and friends), learners and policies."""
