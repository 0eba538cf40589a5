"""Online training of data-collection agents: the QR-DQN sub-optimal agent (Monolith) and SAC (MuJoCo).

``online`` is the one env-step trainer (with ``replay``'s buffer and the band rule
that picks a snapshot); ``qrdqn_online`` and ``sac_online`` plug their learners
into it; ``qrdqn_agent`` and ``sac_agent`` load and act with the finished agents;
``prepare`` finds, reuses or trains the agent a collection asks for.
"""
