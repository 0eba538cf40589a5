"""Online training of data-collection agents (the sub-optimal agent of UGES)."""

from uges_cli.agents.qrdqn_online import (
    SOAAgent,
    SOAConfig,
    SOAResult,
    load_agent,
    resolve_optimal,
    train_soa,
)

__all__ = ["SOAAgent", "SOAConfig", "SOAResult", "load_agent", "resolve_optimal", "train_soa"]
