"""Online training of data-collection agents: the QR-DQN sub-optimal agent (Monolith) and SAC (MuJoCo)."""

from uges_cli.agents.qrdqn_online import (
    SOAAgent,
    SOAConfig,
    SOAResult,
    load_agent,
    resolve_optimal,
    train_soa,
)
from uges_cli.agents.sac_online import SACAgent, SACAgentConfig, load_sac_agent, select_soa, train_sac

__all__ = ["SOAAgent", "SOAConfig", "SOAResult", "load_agent", "resolve_optimal", "train_soa",
           "SACAgent", "SACAgentConfig", "load_sac_agent", "select_soa", "train_sac"]
