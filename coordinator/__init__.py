"""The coordinator's non-networked half: delay calculator (α ↔ P_norm), DNN, reference signals,
offline load following and the telemetry store. The Zenoh-facing coordinator builds on these.

Command signing lives in :mod:`edge_agent.envelope` (shared with the agents; they verify with :mod:`edge_agent.verifier`).
"""
